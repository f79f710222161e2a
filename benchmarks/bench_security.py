"""The cost of security: ingest readings/s and reroute latency, plain TCP vs ``--secure``, same run.

Two modes, interleaved run by run so slow phases of the shared machine hit both:

- **plain**: the default deployment (every process a Zenoh peer on ``tcp/127.0.0.1``, gossip on);
- **secure**: ``ccd-server secure init`` identities, every link mutual TLS + user/password to the
  CCD, which runs as the router holding the access-control rules; everyone else its client.

Each run measures, with the real processes (``ccd-server run``, ``sensor-nodes run --nodes 2``):

- **ingest**: ``run --no-nav --no-baselines`` on ``paper_static.toml`` (1600 sensors); the nodes
  publish as fast as they can (``--rate 0``) for a few seconds; rate = readings into the map
  (applied + filtered) / (last change of the CCD's counters - first reading seen), so a backlog
  the CCD drains after the nodes stopped counts against it;
- **reroute**: ``paper_dynamic.toml`` at the scenario's 20 Hz; this process is robot r1 (its pose
  at 20 Hz in the middle of the area, a goal 3.5 m straight down) and, as the operator, puts a
  0.4 m box across the robot's plan; latency = the node's world event -> the robot receiving the
  first new plan that avoids the box. The box is removed and the map settles between events.

In secure mode this process itself uses the identities ``robot-r1`` and ``operator`` (as any
client must). Everything is bounded in time, writes only under ``out/`` (``--json-out``) or a
temporary folder, and stops only the processes it started.
"""

from __future__ import annotations

import json
import re
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import Processes, ROOT, free_endpoint, main, median, percentile, say, spread, table, wait_until

NAME = "bench_security"
INGEST_CONFIG = ROOT / "configs" / "paper_static.toml"
REROUTE_CONFIG = ROOT / "configs" / "paper_dynamic.toml"
N_NODES = 2
ROBOT = "r1"
START_XY = (2.5, 4.5)
GOAL_XY = (2.5, 1.0)
BOX = {"type": "rect", "min": [2.3, 2.70], "max": [2.7, 2.80]}  # across the straight plan
LINGER_S = 60.0
STALL_S = 1.5
SETTLE_S = 2.0        # after a box is removed, before the next event
EVENT_TIMEOUT_S = 5.0
WARMUP_TIMEOUT_S = 120.0
_SENT_RE = re.compile(r"(node\d+): stopped after (\d+) rounds, (\d+) readings sent")


class Session:
    """One of this process's Zenoh sessions: plain peer, or a secured client as ``identity``."""

    def __init__(self, cfg, ep: str, secure_dir: Path | None, identity: str) -> None:
        from wsn_common.io.cli import identity_overlays
        from wsn_common.io.zenoh_bus import Bus

        if secure_dir is None:
            self.bus = Bus.open(cfg.network, connect=[ep])
        else:
            self.bus = Bus.open(cfg.network, listen=[], connect=[ep], secure=True,
                                overlays=identity_overlays(cfg.network, secure_dir, identity))

    def status(self) -> dict | None:
        try:
            replies = self.bus.get("wsn/ccd/status", timeout_s=2.0)
        except Exception:
            return None
        return json.loads(replies[0][1]) if replies else None

    def close(self) -> None:
        self.bus.close()


def _endpoint(secure_dir: Path | None) -> str:
    ep = free_endpoint()
    return ep.replace("tcp/", "tls/") if secure_dir is not None else ep


def ingest_run(mode: str, secure_dir: Path | None, duration_s: float, workdir: Path, tag: str) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(INGEST_CONFIG)
    ep = _endpoint(secure_dir)
    sec = ["--secure", str(secure_dir)] if secure_dir is not None else []
    with Processes() as procs:
        procs.start(["ccd_server.cli", "run", "--config", str(INGEST_CONFIG), "--listen", ep, "--no-nav",
                     "--no-baselines", "--report-s", "3600", "--log-level", "WARNING", *sec], workdir / f"{tag}_ccd.log")
        obs = Session(cfg, ep, secure_dir, "operator")
        try:
            if wait_until(obs.status, timeout_s=60, interval_s=0.2) is None:
                raise RuntimeError(f"{tag}: the CCD did not answer within 60 s")
            nodes_log = workdir / f"{tag}_nodes.log"
            procs.start(["sensor_nodes.cli", "run", "--config", str(INGEST_CONFIG), "--nodes", str(N_NODES),
                         "--rate", "0", "--duration", str(duration_s), "--linger", str(LINGER_S), "--connect", ep,
                         *sec], nodes_log)
            t0 = time.time()
            first_t, last, changed_at, sent = None, None, time.time(), None
            while time.time() < t0 + duration_s + 90:
                st = obs.status()
                now = time.time()
                if st is not None:
                    into = st["readings_applied"] + st["readings_filtered"]
                    if into and first_t is None:
                        first_t = now
                    if into != last:
                        last, changed_at = into, now
                if sent is None:
                    found = {m.group(1): int(m.group(3)) for m in _SENT_RE.finditer(nodes_log.read_text(errors="replace"))}
                    if len(found) == N_NODES:
                        sent = sum(found.values())
                if (sent is not None and st is not None and st["readings_pending"] == 0
                        and now - changed_at >= STALL_S):
                    break
                time.sleep(0.05)
            else:
                raise RuntimeError(f"{tag}: did not finish in time")
            rate = (last or 0) / max(changed_at - (first_t or changed_at), 1e-9)
            return {"mode": mode, "rate": rate, "sent": sent, "into_map": last, "status": st}
        finally:
            obs.close()


class Robot:
    """Robot r1 held still: pose at 20 Hz, goal until a plan comes; plans with receipt times."""

    def __init__(self, session: Session) -> None:
        from wsn_common.protocol import Goal, Keys, Pose

        self.bus = session.bus
        self.keys = Keys("wsn")
        self.lock = threading.Lock()
        self.plans: list[tuple[float, dict]] = []
        self._stop = threading.Event()
        self.bus.subscribe(self.keys.robot_path(ROBOT), self._on_path)
        pose_pub = self.bus.publisher(self.keys.robot_pose(ROBOT), command=True, json_payload=True)
        goal = Goal(x=GOAL_XY[0], y=GOAL_XY[1]).to_bytes()

        def loop() -> None:
            n = 0
            while not self._stop.is_set():
                pose_pub.put(Pose(x=START_XY[0], y=START_XY[1], theta=-np.pi / 2, stamp=time.time()).to_bytes())
                if not self.plans and n % 10 == 0:
                    self.bus.put(self.keys.robot_goal(ROBOT), goal, command=True)
                n += 1
                self._stop.wait(0.05)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def _on_path(self, key: str, payload: bytes) -> None:
        now = time.time()
        with self.lock:
            self.plans.append((now, json.loads(payload)))

    def plans_since(self, t: float) -> list[tuple[float, dict]]:
        with self.lock:
            return [p for p in self.plans if p[0] > t]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def _crosses_box(waypoints: list) -> bool:
    lo, hi = np.array(BOX["min"]), np.array(BOX["max"])
    wps = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    for a, b in zip(wps[:-1], wps[1:]):
        ts = np.linspace(0, 1, max(2, int(np.hypot(*(b - a)) / 0.01)))
        pts = a + ts[:, None] * (b - a)
        if np.any(np.all((pts >= lo) & (pts <= hi), axis=1)):
            return True
    return False


def reroute_run(mode: str, secure_dir: Path | None, n_events: int, workdir: Path, tag: str) -> dict:
    from wsn_common.config import load_config
    from wsn_common.protocol import WorldCommand

    cfg = load_config(REROUTE_CONFIG)
    ep = _endpoint(secure_dir)
    sec = ["--secure", str(secure_dir)] if secure_dir is not None else []
    delays: list[float] = []
    timeouts = 0
    with Processes() as procs:
        procs.start(["ccd_server.cli", "run", "--config", str(REROUTE_CONFIG), "--listen", ep, "--no-baselines",
                     "--report-s", "3600", "--log-level", "WARNING", *sec], workdir / f"{tag}_ccd.log")
        procs.start(["sensor_nodes.cli", "run", "--config", str(REROUTE_CONFIG), "--nodes", str(N_NODES),
                     "--connect", ep, *sec], workdir / f"{tag}_nodes.log")
        op = Session(cfg, ep, secure_dir, "operator")
        rs = Session(cfg, ep, secure_dir, f"robot-{ROBOT}")
        events: list[tuple[float, dict]] = []
        lock = threading.Lock()

        def on_event(key: str, payload: bytes) -> None:
            with lock:
                events.append((time.time(), json.loads(payload)))

        op.bus.subscribe("wsn/world/events/*", on_event)
        robot = None
        try:
            need = 2 * cfg.aggregation.window_readings * 1600
            if not wait_until(lambda: (lambda s: s and s["sensors_alive"] == 1600
                                       and s["readings_applied"] >= need)(op.status()), WARMUP_TIMEOUT_S, 0.3):
                raise RuntimeError(f"{tag}: the map did not warm up; logs in {workdir}")
            robot = Robot(rs)
            if not wait_until(lambda: robot.plans_since(0), 20, 0.05):
                raise RuntimeError(f"{tag}: the robot got no plan")
            time.sleep(SETTLE_S)
            for k in range(n_events):
                oid = f"sec{k}"
                t_cmd = time.time()
                op.bus.put("wsn/world/obstacles", WorldCommand.model_validate(
                    {"op": "add", "id": oid, "shape": BOX}).to_bytes(), command=True)

                def rerouted():
                    with lock:
                        ev = [e for t, e in events if e["obstacle_id"] == oid and e["op"] == "added"]
                    if not ev:
                        return None
                    t_ev = min(e["stamp"] for e in ev)
                    for t_recv, plan in robot.plans_since(t_cmd):
                        if plan["reason"] not in ("refresh", "no_path") and plan["waypoints"] \
                                and not _crosses_box(plan["waypoints"]):
                            return t_recv - t_ev
                    return None

                d = wait_until(rerouted, EVENT_TIMEOUT_S, 0.005)
                if d is None:
                    timeouts += 1
                else:
                    delays.append(d)
                op.bus.put("wsn/world/obstacles", WorldCommand(op="remove", id=oid).to_bytes(), command=True)
                time.sleep(SETTLE_S)
            return {"mode": mode, "delays": delays, "timeouts": timeouts}
        finally:
            if robot is not None:
                robot.stop()
            rs.close()
            op.close()


def run(quick: bool) -> dict:
    from ccd_server.tools.secure_init import secure_init
    from wsn_common.config import load_config

    repeats = 1 if quick else 2
    duration_s = 1.5 if quick else 3.0
    n_events = 3 if quick else 8
    ingest: dict[str, list[dict]] = {"plain": [], "secure": []}
    reroute: dict[str, list[dict]] = {"plain": [], "secure": []}
    with tempfile.TemporaryDirectory(prefix="wsn-bench-security-") as tmp:
        tmpd = Path(tmp)
        secure_dir = tmpd / "ids"
        secure_init(load_config(REROUTE_CONFIG), secure_dir, nodes=N_NODES, robots=[ROBOT])
        for rep in range(repeats):
            for mode in ("plain", "secure"):
                sd = secure_dir if mode == "secure" else None
                r = ingest_run(mode, sd, duration_s, tmpd, f"ingest_{mode}_{rep}")
                say(NAME, f"ingest {mode} {rep + 1}/{repeats}: {r['rate']:,.0f} readings/s ({r['sent']:,} sent)")
                ingest[mode].append(r)
                rr = reroute_run(mode, sd, n_events, tmpd, f"reroute_{mode}_{rep}")
                say(NAME, f"reroute {mode} {rep + 1}/{repeats}: median "
                          f"{median(rr['delays']) if rr['delays'] else float('nan'):.3f} s, {rr['timeouts']} timeouts")
                reroute[mode].append(rr)
    rows = []
    for mode in ("plain", "secure"):
        rates = [r["rate"] for r in ingest[mode]]
        d = [x for r in reroute[mode] for x in r["delays"]]
        rows.append([mode, median(rates), spread(rates), len(d), median(d) if d else None,
                     percentile(d, 95) if d else None, sum(r["timeouts"] for r in reroute[mode])])
    ratio_rate = rows[1][1] / rows[0][1] if rows[0][1] else None
    ratio_p95 = rows[1][5] / rows[0][5] if rows[0][5] and rows[1][5] else None
    notes = [f"ingest: {INGEST_CONFIG.name}, {N_NODES} node processes at --rate 0 for {duration_s:g} s, "
             f"{repeats} runs per mode; reroute: {REROUTE_CONFIG.name} at 20 Hz, {n_events} box events per run",
             f"secure / plain: ingest {ratio_rate:.2f}x, reroute p95 {ratio_p95:.2f}x" if ratio_rate and ratio_p95
             else "secure / plain: not computable (a mode had no samples)",
             "secure: mutual TLS + user/password on every link, the CCD a router with access control, the "
             "others its clients (no direct node-to-node or node-to-robot links)",
             "reroute delay = the node's world event stamp -> this process (robot r1) receives the first new plan "
             "that avoids the box; all processes share the machine's 2 cores"]
    tables = [table("Cost of security: plain TCP peers vs --secure (same run, interleaved)",
                    ["mode", "ingest readings/s (median)", "min..max", "reroute events", "reroute median s",
                     "reroute p95 s", "reroute timeouts"], rows, notes)]
    return {"name": NAME, "title": "Security: the cost of TLS, authentication and access control",
            "tables": tables, "targets": [],
            "data": {"ingest": {m: [{k: v for k, v in r.items() if k != "status"} for r in rs] for m, rs in ingest.items()},
                     "reroute": reroute}}


if __name__ == "__main__":
    raise SystemExit(main(run, __doc__))
