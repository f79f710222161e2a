"""Load: ``ccd/status`` latency, node liveness and rerouting while readings flood the CCD.

Blocks on ``configs/paper_dynamic.toml``, each with fresh processes on loopback:
``ccd-server run`` (map + navigation), ``sensor-nodes run --nodes 2`` and one ``robot-client``
cycling through goals far apart (``bench_e2e``'s observer and geometry), in two conditions:

- **idle**: the nodes at the scenario's 20 Hz;
- **flood**: the nodes at ``--rate 0`` (as fast as they can publish; the CCD sheds and counts).

The conditions alternate (idle, flood, idle, flood, ...: ``BLOCKS``), so a machine that gets
busier or quieter during the run weighs on both alike, and each condition's reroutes are pooled
over its blocks (``EVENTS_PER_BLOCK`` each: at least 30 a condition in full mode). The ratio of
the two p95 is computed in the same run.

In each block a prober peer asks ``wsn/ccd/status`` every ``PROBE_S`` (a query that gets no
reply within ``PROBE_TIMEOUT_S`` counts as that long), the CCD's log is searched for nodes it
declared gone (none is killed here, so every one is a healthy node lost), and reroutes are timed
as in ``bench_e2e``: a box on the robot's plan ahead of it, delay = the node's world event stamp
to the first plan that keeps clear of it. Targets (issue 12): status p99 <= 50 ms under the
flood, no node declared dead, reroute p95 under the flood <= 2x idle. Every run is bounded in
time; logs and the per-event records go to ``out/bench_load/``.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import numpy as np

from bench_e2e import (BOX_M, AHEAD_M, EDGE_M, GOALS, ARRIVE_M, START_XY, TAIL_M, ROBOT, Observer, _attach_latency,
                       _avoiding_plan)
from common import Processes, ROOT, free_endpoint, percentile, say, table, target, wait_until, wait_warm
from sensor_nodes.routing import nodes_seeing_box
from wsn_common.polylines import point_ahead

NAME = "bench_load"
CONFIG = ROOT / "configs" / "paper_dynamic.toml"
OUT = ROOT / "out" / "bench_load"
N_NODES = 2
PROBE_S = 0.05
PROBE_TIMEOUT_S = 2.0
EVENT_TIMEOUT_S = 3.0
RECOVER_S = 1.2       # after a box is removed, before the next one (its evidence fades)
WARMUP_TIMEOUT_S = 90.0
RATES = {"idle": None, "flood": "0"}  # the nodes' --rate per condition (None: the scenario's)
# The flooding nodes stand for sensor devices elsewhere on the network: on a machine with two or
# more cores they (and the robot and this observer) run on the last core and the CCD on the others,
# so the flood reaches the CCD as network load, not as stolen CPU. BENCH_LOAD_PIN=0: no pinning.
_CORES = sorted(os.sched_getaffinity(0))
_PIN = len(_CORES) >= 2 and os.environ.get("BENCH_LOAD_PIN", "1") != "0"
CCD_CPUS: set[int] | None = set(_CORES[:-1]) if _PIN else None
OTHER_CPUS: set[int] | None = {_CORES[-1]} if _PIN else None
BLOCKS = {True: ["idle", "flood"], False: ["idle", "flood", "idle", "flood"]}  # by quick
EVENTS_PER_BLOCK = {True: 4, False: 16}
BLOCK_BUDGET_S = {True: 30.0, False: 45.0}  # reroute time a block may take (its events may be fewer)
MIN_REROUTES = {True: 3, False: 30}  # a condition's p95 from fewer is not a measurement (a target)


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


def reroutes(cfg, obs: Observer, n_events: int, budget_s: float, tag: str) -> tuple[list[dict], int]:
    """``bench_e2e``'s measurement, compacted: one record per reroute (``delay_s``: event stamp
    -> avoiding plan received; the times it is made of), and the events without an avoiding plan
    within ``EVENT_TIMEOUT_S``."""
    clear_m = cfg.robot.radius_m - cfg.area.resolution_m
    records, timeouts, gi, k = [], 0, 0, 0
    last_goal_t = time.time()
    t_end = time.time() + budget_s
    while len(records) < n_events and time.time() < t_end:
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
        t_cmd = time.time()  # which nodes see the box is worked out after its plan (the first call compiles)
        obs.command("add", oid, {"type": "rect", "min": lo.tolist(), "max": hi.tolist()})
        found = _avoiding_plan(obs, t_cmd, lo, hi, clear_m, EVENT_TIMEOUT_S)
        evs = obs.events_of(oid, "added")
        obs.command("remove", oid)
        seeing = nodes_seeing_box(cfg, lo, hi, N_NODES)
        if found is None or not evs:
            timeouts += 1
            say(NAME, f"{tag} {oid}: no avoiding plan within {EVENT_TIMEOUT_S:g} s")
        else:
            by_node = {e["node_id"]: e["stamp"] for e in evs}
            t_ev = min([by_node[n] for n in seeing if n in by_node] or list(by_node.values()))
            t_recv, msg, _clearance = found
            plans = [[round(t - t_ev, 4), m["reason"]] for t, m in obs.plans_since(t_cmd) if t <= t_recv]
            records.append({"id": oid, "box": [lo.tolist(), hi.tolist()], "t_cmd": t_cmd, "t_event": t_ev,
                            "t_plan_recv": t_recv, "plan_id": msg["plan_id"], "plan_stamp": msg["stamp"], "reason": msg["reason"],
                            "delay_s": t_recv - t_ev, "plans_until_avoiding": plans})
        time.sleep(RECOVER_S)
    return records, timeouts


def block(cfg, tag: str, rate: str | None, n_events: int, budget_s: float) -> dict:
    """One block with fresh processes; ``rate``: the nodes' ``--rate`` (None: the scenario's)."""
    OUT.mkdir(parents=True, exist_ok=True)
    ep = free_endpoint()
    n_sensors = 4 * round(cfg.area.width_m / cfg.area.cell_m) * round(cfg.area.height_m / cfg.area.cell_m)
    with Processes() as procs:
        ccd_log = OUT / f"{tag}_ccd.log"
        procs.start(["ccd_server.cli", "run", "--config", str(CONFIG), "--listen", ep, "--no-baselines",
                     "--report-s", "30"], ccd_log, cpus=CCD_CPUS)
        nodes = ["sensor_nodes.cli", "run", "--config", str(CONFIG), "--nodes", str(N_NODES), "--connect", ep]
        procs.start(nodes + (["--rate", rate] if rate is not None else []), OUT / f"{tag}_nodes.log",
                    cpus=OTHER_CPUS)
        obs = Observer(cfg, ep, readings=False)  # a Python subscriber to the flood would throttle the nodes
        prober = None
        try:
            st = wait_warm(obs.status, n_sensors, cfg.aggregation.window_readings, WARMUP_TIMEOUT_S)
            if st is None:
                raise RuntimeError(f"{tag}: the map did not warm up within {WARMUP_TIMEOUT_S:g} s; see {ccd_log}")
            procs.start(["robot_client.cli", "run", "--config", str(CONFIG), "--robot-id", ROBOT, "--connect", ep,
                         "--start", f"{START_XY[0]},{START_XY[1]}", "--goal", f"{GOALS[0][0]},{GOALS[0][1]}",
                         "--stay", "--duration", str(budget_s + 60)], OUT / f"{tag}_robot.log", cpus=OTHER_CPUS)
            if not wait_until(lambda: obs.latest_plan() and obs.pose, 30, 0.1):
                raise RuntimeError(f"{tag}: the robot got no plan within 30 s")
            prober = StatusProber(cfg, ep)
            prober.start()
            first = obs.status() or {}
            t0 = time.time()
            records, timeouts = reroutes(cfg, obs, n_events, budget_s, tag)
            seconds = time.time() - t0
            final = obs.status()
            applied_hz = ((final or {}).get("readings_applied", 0) - first.get("readings_applied", 0)) / (
                seconds * n_sensors) if first and final else float("nan")
            # before the processes stop (their stop makes the CCD log every node as gone)
            gone = ccd_log.read_text(errors="replace").count(" is gone")
            _attach_latency(records, ccd_log)
        finally:
            if prober is not None:
                prober.close()
            obs.close()
    lat = [x * 1e3 for x in prober.latencies]
    delays = [r["delay_s"] * 1e3 for r in records]
    say(NAME, f"{tag}: status p50 {percentile(lat, 50):.1f} ms p99 {percentile(lat, 99):.1f} ms max {max(lat):.0f} ms; "
              f"nodes declared gone {gone}; reroute p50 {percentile(delays, 50):.0f} ms p95 "
              f"{percentile(delays, 95):.0f} ms ({len(delays)} events, {timeouts} without a plan); "
              f"readings applied {applied_hz:.1f} Hz a sensor")
    return {"tag": tag, "rate": rate, "seconds": seconds, "status_ms": lat, "status_timeouts": prober.timeouts,
            "nodes_alive_min": min(prober.nodes_alive) if prober.nodes_alive else None, "nodes_gone": gone,
            "reroute_ms": delays, "reroute_timeouts": timeouts, "records": records, "final_status": final,
            "applied_hz_per_sensor": applied_hz}


def _row(label: str, blocks: list[dict]) -> list:
    s = [x for b in blocks for x in b["status_ms"]]
    d = [x for b in blocks for x in b["reroute_ms"]]
    ccd = [(r["plan_stamp"] - r["t_event"]) * 1e3 for b in blocks for r in b["records"]]
    finals = [b["final_status"] or {} for b in blocks]
    applied = sum(f.get("readings_applied") or 0 for f in finals)
    dropped = sum(f.get("readings_dropped") or 0 for f in finals)
    return [label, len(blocks), len(s), percentile(s, 50), percentile(s, 99), max(s) if s else float("nan"),
            sum(b["status_timeouts"] for b in blocks), sum(b["nodes_gone"] for b in blocks),
            min((b["nodes_alive_min"] for b in blocks if b["nodes_alive_min"] is not None), default=None),
            len(d), percentile(d, 50), percentile(d, 95), percentile(ccd, 50), sum(b["reroute_timeouts"] for b in blocks),
            float(np.mean([b["applied_hz_per_sensor"] for b in blocks])), applied, dropped]


STAGES = [  # (label, start, end) over an event's timeline: the event stamp, the CCD's latency record, receipt
    ("event -> the map change reaches the navigation (readings, ingest, notify)", "event", "map_change"),
    ("map change -> the navigation pass starts", "map_change", "pass"),
    ("pass -> cost field synced", "pass", "synced"),
    ("replanning", "synced", "planned"),
    ("publishing", "planned", "published"),
    ("published -> received", "published", "recv"),
    ("total: event -> avoiding plan received", "event", "recv"),
]


def _stage_table(by: dict[str, list[dict]]) -> dict:
    """Median and p95 of each stage per condition, from the CCD's latency record of each avoiding plan
    (``bench_e2e._attach_latency``): where a flood's extra time goes."""
    lines = {c: [{"event": r["t_event"], **r["ccd_latency"], "recv": r["t_plan_recv"]}
                 for b in bs for r in b["records"] if r.get("ccd_latency") and r["ccd_latency"]["map_change"] >= r["t_event"]]
             for c, bs in by.items()}
    rows = []
    for label, a, b in STAGES:
        row = [label]
        for c in RATES:
            xs = [(tl[b] - tl[a]) * 1e3 for tl in lines[c]]
            row += [percentile(xs, 50), percentile(xs, 95)]
        rows.append(row)
    headers = ["stage"] + [f"{c} {q} ms" for c in RATES for q in ("median", "p95")]
    return table("Where the time goes, event -> avoiding plan, idle vs flood", headers, rows,
                 [f"events with a complete record: {', '.join(f'{c} {len(v)}' for c, v in lines.items())}; the map "
                  "change is the first one the pass that published the avoiding plan synced (an earlier one when "
                  "the event's readings joined a change already waiting: then its stage is short or left out)",
                  "one clock: the node's world-event stamp, the CCD's nav_service latency log line, this client"])


def run(quick: bool) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    if OTHER_CPUS:  # this process (observer, prober) beside the load generators, before any session
        os.sched_setaffinity(0, OTHER_CPUS)
    order, n_events, budget_s = BLOCKS[quick], EVENTS_PER_BLOCK[quick], BLOCK_BUDGET_S[quick]
    done: list[dict] = []
    for i, cond in enumerate(order):
        say(NAME, f"block {i + 1}/{len(order)}: {cond} (nodes at --rate {RATES[cond] or 'the scenario'}), "
                  f"{n_events} reroutes")
        done.append(block(cfg, f"{cond}{i}", RATES[cond], n_events, budget_s))
    by = {c: [b for b, cc in zip(done, order) if cc == c] for c in RATES}
    pooled = {c: [x for b in bs for x in b["reroute_ms"]] for c, bs in by.items()}
    p95 = {c: percentile(xs, 95) for c, xs in pooled.items()}
    p50 = {c: percentile(xs, 50) for c, xs in pooled.items()}
    flood_status = [x for b in by["flood"] for x in b["status_ms"]]
    ratio = p95["flood"] / p95["idle"] if p95["idle"] > 0 else float("nan")
    targets = [
        target("status p99 under a reading flood", percentile(flood_status, 99), "<=", 50.0, "ms"),
        target("healthy nodes declared dead (all blocks)", sum(b["nodes_gone"] for b in done), "==", 0),
        target("reroute p95, flood / idle (pooled, same run)", ratio, "<=", 2.0, "x"),
        target("reroutes measured, the fewer of the two conditions", min(len(xs) for xs in pooled.values()), ">=",
               MIN_REROUTES[quick]),
    ]
    headers = ["phase", "blocks", "status queries", "status p50 ms", "status p99 ms", "status max ms", "no reply",
               "nodes gone", "nodes alive min", "reroutes", "reroute p50 ms", "reroute p95 ms", "stamped p50 ms", "no plan",
               "applied Hz a sensor", "readings applied", "readings dropped"]
    rows = [_row(c, bs) for c, bs in by.items()] + [_row(b["tag"], [b]) for b in done]
    notes = [f"{CONFIG.name}: 1600 sensors on {N_NODES} node processes, one robot, all on this machine's cores; "
             f"blocks in the order {', '.join(order)}, each with fresh processes and up to {n_events} reroutes; "
             "the first two rows pool each condition's blocks, the others are the blocks",
             f"status asked every {PROBE_S * 1e3:.0f} ms by its own peer (no reply within {PROBE_TIMEOUT_S:g} s "
             "counts as that long)",
             "nodes gone: 'node ... is gone' lines in the CCD's log (no node is killed: each one is a healthy "
             "node lost); nodes alive min: the lowest nodes_alive in a status reply",
             "reroute: the node's world event stamp -> the first plan received that keeps clear of a "
             f"{BOX_M} m box put {AHEAD_M} m ahead on the robot's plan (bench_e2e); "
             f"p50 ratio flood / idle {p50['flood'] / p50['idle'] if p50['idle'] > 0 else float('nan'):.2f}x; "
             "stamped: the event stamp -> the avoiding plan's stamp (the CCD's side, without the delivery)",
             "applied Hz a sensor: readings applied during the reroutes / (seconds x sensors), the blocks' mean "
             f"(the nodes' own rate is {cfg.nodes.rate_hz:g} Hz: below it, a flood leaves each sensor's window "
             "fewer readings than idle does); readings applied / dropped: the sum of the blocks' final ccd/status"]
    tables = [table("ccd/status, liveness and rerouting, idle vs a reading flood (--rate 0), alternating blocks",
                    headers, rows, notes), _stage_table(by)]
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "events.json").write_text(json.dumps({b["tag"]: b["records"] for b in done}, indent=1))
    return {"name": NAME, "title": "Load (status, liveness, rerouting under a reading flood)", "tables": tables,
            "targets": targets, "data": {"blocks": done, "order": order}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
