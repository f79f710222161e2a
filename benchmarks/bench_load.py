"""Load: ``ccd/status`` latency, node liveness and rerouting while readings flood the CCD.

Two phases on ``configs/paper_dynamic.toml``, each with fresh processes on loopback:
``ccd-server run`` (map + navigation), ``sensor-nodes run --nodes 2`` and one ``robot-client``
cycling through goals far apart (``bench_e2e``'s observer and geometry):

- **idle**: the nodes at the scenario's 20 Hz;
- **flood**: the nodes at ``--rate 0`` (as fast as they can publish; the CCD sheds and counts).

In each phase a prober peer asks ``wsn/ccd/status`` every ``PROBE_S`` (a query that gets no reply
within ``PROBE_TIMEOUT_S`` counts as that long), the CCD's log is searched for nodes it declared
gone (none is killed here, so every one is a healthy node lost), and ``EVENTS`` reroutes are
timed as in ``bench_e2e``: a box on the robot's plan ahead of it, delay = the node's world event
stamp to the first plan that keeps clear of it. Targets (issue 12): status p99 <= 50 ms under the
flood, no node declared dead, reroute p95 under the flood <= 2x idle. Every run is bounded in
time; logs go to ``out/bench_load/``.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench_e2e import BOX_M, AHEAD_M, EDGE_M, GOALS, ARRIVE_M, START_XY, TAIL_M, ROBOT, Observer, \
    _seeing_nodes, path_clearance, point_ahead
from common import Processes, ROOT, free_endpoint, median, percentile, say, table, target, wait_until

NAME = "bench_load"
CONFIG = ROOT / "configs" / "paper_dynamic.toml"
OUT = ROOT / "out" / "bench_load"
N_NODES = 2
PROBE_S = 0.05
PROBE_TIMEOUT_S = 2.0
EVENT_TIMEOUT_S = 3.0
RECOVER_S = 1.5
WARMUP_TIMEOUT_S = 90.0


class StatusProber:
    """Its own peer asking ``ccd/status`` every ``PROBE_S`` on a thread: latencies (s) and the
    ``nodes_alive`` seen in each reply."""

    def __init__(self, cfg, endpoint: str) -> None:
        from wsn_common.io.zenoh_bus import Bus
        from wsn_common.protocol import Keys

        self.key = Keys(cfg.network.prefix).ccd_status
        self.bus = Bus.open(cfg.network, connect=[endpoint])
        self.latencies: list[float] = []
        self.timeouts = 0
        self.nodes_alive: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status-prober", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        import json

        while not self._stop.is_set():
            t = time.perf_counter()
            replies = self.bus.get(self.key, PROBE_TIMEOUT_S)
            dt = time.perf_counter() - t
            if replies:
                self.latencies.append(dt)
                self.nodes_alive.append(int(json.loads(replies[0][1])["nodes_alive"]))
            else:
                self.latencies.append(PROBE_TIMEOUT_S)
                self.timeouts += 1
            self._stop.wait(PROBE_S)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=PROBE_TIMEOUT_S + 2)
        self.bus.close()


def reroutes(cfg, obs: Observer, n_events: int, budget_s: float, tag: str) -> tuple[list[float], int]:
    """``bench_e2e``'s measurement, compacted: the reroute delays (s) and the events without an
    avoiding plan within ``EVENT_TIMEOUT_S``."""
    clear_m = cfg.robot.radius_m - cfg.area.resolution_m
    delays, timeouts, gi, k = [], 0, 0, 0
    last_goal_t = time.time()
    t_end = time.time() + budget_s
    while len(delays) < n_events and time.time() < t_end:
        x, y, _ = obs.pose
        pos = np.array([x, y])
        _t, plan = obs.latest_plan()
        wps = np.asarray(plan["waypoints"], dtype=float).reshape(-1, 2)
        if np.hypot(*(pos - np.array(GOALS[gi]))) < ARRIVE_M or (
                plan["reason"] == "no_path" and time.time() - last_goal_t > 2):
            gi = (gi + 1) % len(GOALS)
            obs.goal(GOALS[gi])
            last_goal_t = time.time()
            time.sleep(0.3)
            continue
        p, left = (None, 0.0) if len(wps) < 2 or plan["reason"] == "no_path" else point_ahead(wps, pos, AHEAD_M)
        if p is None or left < AHEAD_M + TAIL_M or not (
                EDGE_M <= p[0] <= cfg.area.width_m - EDGE_M and EDGE_M <= p[1] <= cfg.area.height_m - EDGE_M):
            time.sleep(0.05)
            continue
        lo, hi = p - BOX_M / 2, p + BOX_M / 2
        oid = f"load{k}"
        k += 1
        seeing = _seeing_nodes(cfg, lo, hi)
        t_cmd = time.time()
        obs.command("add", oid, {"type": "rect", "min": lo.tolist(), "max": hi.tolist()})
        found = None
        while found is None and time.time() < t_cmd + EVENT_TIMEOUT_S:
            for t_recv, msg in obs.plans_since(t_cmd):
                w = np.asarray(msg["waypoints"], dtype=float).reshape(-1, 2)
                if len(w) >= 2 and path_clearance(w, lo, hi) >= clear_m:
                    found = t_recv
                    break
            time.sleep(0.005)
        evs = obs.events_of(oid, "added")
        obs.command("remove", oid)
        if found is None or not evs:
            timeouts += 1
            say(NAME, f"{tag} {oid}: no avoiding plan within {EVENT_TIMEOUT_S:g} s")
        else:
            by_node = {e["node_id"]: e["stamp"] for e in evs}
            t_ev = min([by_node[n] for n in seeing if n in by_node] or list(by_node.values()))
            delays.append(found - t_ev)
        time.sleep(RECOVER_S)
    return delays, timeouts


def phase(cfg, tag: str, rate: str | None, n_events: int, budget_s: float) -> dict:
    """One phase with fresh processes; ``rate``: the nodes' ``--rate`` (None: the scenario's)."""
    OUT.mkdir(parents=True, exist_ok=True)
    ep = free_endpoint()
    n_sensors = 4 * round(cfg.area.width_m / cfg.area.cell_m) * round(cfg.area.height_m / cfg.area.cell_m)
    with Processes() as procs:
        ccd_log = OUT / f"{tag}_ccd.log"
        procs.start(["ccd_server.cli", "run", "--config", str(CONFIG), "--listen", ep, "--no-baselines",
                     "--report-s", "30"], ccd_log)
        nodes = ["sensor_nodes.cli", "run", "--config", str(CONFIG), "--nodes", str(N_NODES), "--connect", ep]
        procs.start(nodes + (["--rate", rate] if rate is not None else []), OUT / f"{tag}_nodes.log")
        obs = Observer(cfg, ep)
        prober = None
        try:
            need = 2 * cfg.aggregation.window_readings * n_sensors
            st = wait_until(lambda: (lambda s: s if s and s["sensors_alive"] == n_sensors
                                     and s["readings_applied"] >= need else None)(obs.status()),
                            WARMUP_TIMEOUT_S, 0.3)
            if st is None:
                raise RuntimeError(f"{tag}: the map did not warm up within {WARMUP_TIMEOUT_S:g} s; see {ccd_log}")
            procs.start(["robot_client.cli", "run", "--config", str(CONFIG), "--robot-id", ROBOT, "--connect", ep,
                         "--start", f"{START_XY[0]},{START_XY[1]}", "--goal", f"{GOALS[0][0]},{GOALS[0][1]}",
                         "--stay", "--duration", str(budget_s + 60)], OUT / f"{tag}_robot.log")
            if not wait_until(lambda: obs.latest_plan() and obs.pose, 30, 0.1):
                raise RuntimeError(f"{tag}: the robot got no plan within 30 s")
            prober = StatusProber(cfg, ep)
            prober.start()
            t0 = time.time()
            delays, timeouts = reroutes(cfg, obs, n_events, budget_s, tag)
            seconds = time.time() - t0
            final = obs.status()
            # before the processes stop (their stop makes the CCD log every node as gone)
            gone = ccd_log.read_text(errors="replace").count(" is gone")
        finally:
            if prober is not None:
                prober.close()
            obs.close()
    lat = [x * 1e3 for x in prober.latencies]
    say(NAME, f"{tag}: status p50 {percentile(lat, 50):.1f} ms p99 {percentile(lat, 99):.1f} ms max {max(lat):.0f} ms; "
              f"nodes declared gone {gone}; reroute p95 {percentile([d * 1e3 for d in delays], 95):.0f} ms "
              f"({len(delays)} events, {timeouts} without a plan)")
    return {"tag": tag, "rate": rate, "seconds": seconds, "status_ms": lat, "status_timeouts": prober.timeouts,
            "nodes_alive_min": min(prober.nodes_alive) if prober.nodes_alive else None, "nodes_gone": gone,
            "reroute_ms": [d * 1e3 for d in delays], "reroute_timeouts": timeouts, "final_status": final}


def run(quick: bool) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    n_events, budget_s = (4, 40.0) if quick else (12, 90.0)
    say(NAME, f"idle phase: nodes at the scenario's rate, {n_events} reroutes")
    idle = phase(cfg, "idle", None, n_events, budget_s)
    say(NAME, f"flood phase: nodes at --rate 0, {n_events} reroutes")
    flood = phase(cfg, "flood", "0", n_events, budget_s)
    rows = []
    for r in (idle, flood):
        s, d = r["status_ms"], r["reroute_ms"]
        st = r["final_status"] or {}
        rows.append([r["tag"], len(s), percentile(s, 50), percentile(s, 99), max(s), r["status_timeouts"],
                     r["nodes_gone"], r["nodes_alive_min"], len(d), percentile(d, 50), percentile(d, 95),
                     r["reroute_timeouts"], st.get("readings_applied"), st.get("readings_dropped")])
    p95 = lambda r: percentile(r["reroute_ms"], 95)  # noqa: E731
    targets = [
        target("status p99 under a reading flood", percentile(flood["status_ms"], 99), "<=", 50.0, "ms"),
        target("healthy nodes declared dead (both phases)", idle["nodes_gone"] + flood["nodes_gone"], "==", 0),
        target("reroute p95, flood / idle", p95(flood) / p95(idle) if p95(idle) > 0 else float("nan"), "<=", 2.0, "x"),
    ]
    notes = [f"{CONFIG.name}: 1600 sensors on {N_NODES} node processes, one robot, all on this machine's cores; "
             f"status asked every {PROBE_S * 1e3:.0f} ms by its own peer (no reply within {PROBE_TIMEOUT_S:g} s "
             "counts as that long)",
             "nodes gone: 'node ... is gone' lines in the CCD's log (no node is killed: each one is a healthy "
             "node lost); nodes alive min: the lowest nodes_alive in a status reply",
             "reroute: the node's world event stamp -> the first plan received that keeps clear of a "
             f"{BOX_M} m box put {AHEAD_M} m ahead on the robot's plan (bench_e2e)"]
    tables = [table("ccd/status, liveness and rerouting, idle vs a reading flood (--rate 0)",
                    ["phase", "status queries", "status p50 ms", "status p99 ms", "status max ms", "no reply",
                     "nodes gone", "nodes alive min", "reroutes", "reroute p50 ms", "reroute p95 ms",
                     "no plan", "readings applied", "readings dropped"], rows, notes)]
    return {"name": NAME, "title": "Load (status, liveness, rerouting under a reading flood)", "tables": tables,
            "targets": targets, "data": {"idle": idle, "flood": flood}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
