"""End to end: from an obstacle appearing in the world to the robot holding a plan around it.

The real processes on loopback, on ``configs/paper_dynamic.toml`` (1600 sensors, 20 Hz):
``ccd-server run`` (map + navigation), ``sensor-nodes run --nodes 2`` and ``robot-client run``
with one robot. This process is one more Zenoh peer: it keeps the robot moving (a cycle of
goals far apart, the next one sent when the robot gets close to the current one) and for each
event

1. takes the robot's current plan (``wsn/robots/r1/path``) and pose (``wsn/robots/r1/pose``),
   and puts a ``BOX_M`` square box on the plan ``AHEAD_M`` ahead of the robot
   (a ``WorldCommand`` on ``wsn/world/obstacles``);
2. the nodes apply it on their next tick and publish a ``WorldEvent`` stamped with that tick's
   time; the readings of that tick already see the box;
3. waits for the first plan whose every segment keeps ``radius - resolution`` clear of the box
   (the robot disc, one raster point thinner, swept along the waypoints never touches it);
4. removes the box and lets the map recover for ``RECOVER_S`` before the next event.

Delay = receipt of that plan here - the event stamp of the node whose sensors see the box
(the earliest of them when both do). All processes share one clock. The scripted walls of the
scenario appear only when a robot enters cell 41 (x < 0.25 m); the goals keep the robot away.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import Processes, ROOT, free_endpoint, median, percentile, say, spread, table, target, wait_until

NAME = "bench_e2e"
CONFIG = ROOT / "configs" / "paper_dynamic.toml"
ROBOT = "r1"
N_NODES = 2
START_XY = (1.0, 1.0)
GOALS = [(4.0, 4.0), (4.0, 1.0), (1.0, 4.0), (1.0, 1.0)]
ARRIVE_M = 0.35       # closer than this to the goal: send the next one
AHEAD_M = 0.6         # the box goes on the plan this far ahead of the robot
TAIL_M = 0.4          # ... leaving at least this much plan behind it
EDGE_M = 0.4          # ... and at least this far from the area's edges (room to go round)
BOX_M = 0.1
EVENT_TIMEOUT_S = 3.0
RECOVER_S = 2.0
WARMUP_TIMEOUT_S = 60.0
EVIDENCE_MAX_ROUNDS = 25  # offline replay: give up after this many node rounds


# ---- geometry helpers ----------------------------------------------------------------------------
def point_ahead(wps: np.ndarray, p: np.ndarray, ahead: float) -> tuple[np.ndarray | None, float]:
    """The point ``ahead`` metres along the polyline from the projection of ``p``; and the
    polyline length left after the projection. (None, left) when it is shorter than ``ahead``."""
    a, b = wps[:-1], wps[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    t = np.clip(np.sum((p - a) * ab, axis=1) / L2, 0.0, 1.0)
    k = int(np.argmin(np.sum((a + t[:, None] * ab - p) ** 2, axis=1)))
    seg_len = np.sqrt(L2)
    left = (1.0 - t[k]) * seg_len[k] + seg_len[k + 1:].sum()
    d = ahead + t[k] * seg_len[k]
    for j in range(k, len(ab)):
        if d <= seg_len[j]:
            return a[j] + ab[j] * (d / seg_len[j]), float(left)
        d -= seg_len[j]
    return None, float(left)


def segment_rect_distance(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Euclidean distance between segment p0-p1 and the axis-aligned rectangle [lo, hi]."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0  # Liang-Barsky: does the segment enter the rectangle?
    hit = True
    for k in range(2):
        if abs(d[k]) < 1e-15:
            if p0[k] < lo[k] or p0[k] > hi[k]:
                hit = False
                break
            continue
        ta, tb = (lo[k] - p0[k]) / d[k], (hi[k] - p0[k]) / d[k]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            hit = False
            break
    if hit:
        return 0.0

    def pt_rect(q):
        return float(np.hypot(*np.maximum(np.maximum(lo - q, q - hi), 0.0)))

    def pt_seg(q):
        L2 = float(d @ d)
        u = 0.0 if L2 == 0 else min(1.0, max(0.0, float((q - p0) @ d) / L2))
        return float(np.hypot(*(p0 + u * d - q)))

    corners = [lo, hi, np.array([lo[0], hi[1]]), np.array([hi[0], lo[1]])]
    return min([pt_rect(p0), pt_rect(p1)] + [pt_seg(c) for c in corners])


def path_clearance(wps: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    if len(wps) < 2:
        return float(np.hypot(*np.maximum(np.maximum(lo - wps[0], wps[0] - hi), 0.0))) if len(wps) else 0.0
    return min(segment_rect_distance(wps[i], wps[i + 1], lo, hi) for i in range(len(wps) - 1))


# ---- the observer session ---------------------------------------------------------------------------
class Observer:
    """This process's Zenoh peer: plans, poses and world events of the run, with receipt times."""

    def __init__(self, cfg, endpoint: str) -> None:
        from wsn_common.io.zenoh_bus import Bus
        from wsn_common.protocol import Keys

        self.keys = Keys(cfg.network.prefix)
        self.bus = Bus.open(cfg.network, connect=[endpoint])
        self.lock = threading.Lock()
        self.plans: list[tuple[float, dict]] = []      # (receipt time, PathMsg as dict)
        self.pose: tuple[float, float, float] | None = None
        self.events: list[dict] = []                   # WorldEvent dicts (+ "recv")
        self.bus.subscribe(self.keys.robot_path(ROBOT), self._on_path)
        self.bus.subscribe(self.keys.robot_pose(ROBOT), self._on_pose)
        self.bus.subscribe(self.keys.world_events_all, self._on_event)

    def _on_path(self, key: str, payload: bytes) -> None:
        now = time.time()
        msg = json.loads(payload)
        with self.lock:
            self.plans.append((now, msg))

    def _on_pose(self, key: str, payload: bytes) -> None:
        p = json.loads(payload)
        self.pose = (float(p["x"]), float(p["y"]), time.time())

    def _on_event(self, key: str, payload: bytes) -> None:
        e = json.loads(payload)
        e["recv"] = time.time()
        with self.lock:
            self.events.append(e)

    def latest_plan(self) -> tuple[float, dict] | None:
        with self.lock:
            return self.plans[-1] if self.plans else None

    def plans_since(self, t: float) -> list[tuple[float, dict]]:
        with self.lock:
            return [p for p in self.plans if p[0] > t]

    def events_of(self, obstacle_id: str, op: str) -> list[dict]:
        with self.lock:
            return [e for e in self.events if e["obstacle_id"] == obstacle_id and e["op"] == op]

    def status(self) -> dict | None:
        replies = self.bus.get(self.keys.ccd_status, timeout_s=1.0)
        return json.loads(replies[0][1]) if replies else None

    def world_states(self) -> int:
        return len(self.bus.get(self.keys.world_state_all, timeout_s=1.0))

    def command(self, op: str, obstacle_id: str, shape: dict | None = None) -> None:
        from wsn_common.protocol import WorldCommand

        cmd = WorldCommand.model_validate({"op": op, "id": obstacle_id, **({"shape": shape} if shape else {})})
        self.bus.put(self.keys.world_commands, cmd.to_bytes(), command=True)

    def goal(self, xy: tuple[float, float]) -> None:
        from wsn_common.protocol import Goal

        self.bus.put(self.keys.robot_goal(ROBOT), Goal(x=xy[0], y=xy[1]).to_bytes(), command=True)

    def close(self) -> None:
        self.bus.close()


def _seeing_nodes(cfg, lo: np.ndarray, hi: np.ndarray) -> list[str]:
    """Node ids hosting at least one sensor whose cone sees the box."""
    from wsn_common.config import WorldConfig
    from wsn_common.geometry import Grid, scenario_sensors
    from wsn_common.cone_geometry import first_hit_distance
    from sensor_nodes.node import node_id_for, node_share
    from wsn_common.world import World

    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    w = World(WorldConfig(), grid)
    w.add("box", {"type": "rect", "min": lo.tolist(), "max": hi.tolist()})
    sees = np.isfinite(first_hit_distance(sensors, w.geometry()))
    return [node_id_for(i) for i in range(N_NODES) if sees[node_share(len(sensors), N_NODES, i)].any()]


def evidence_rounds(cfg, boxes: list[tuple[list, list]], max_rounds: int) -> list[int | None]:
    """Offline replay: node rounds after a box appears until every map point inside it is unsafe.

    One ``FuzzyMap`` of the scenario is warmed up with ``window_readings`` rounds of the empty
    world; for each box a copy of it gets rounds of the world with that box until the largest S
    at a raster point inside the box is below ``planner.safe_threshold`` (None: not within
    ``max_rounds``). No robot, no transport: what the map alone needs.
    """
    import copy

    from wsn_common.config import WorldConfig
    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors
    from sensor_nodes.sonar import SonarSimulator
    from wsn_common.world import World

    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    sim = SonarSimulator(sensors, cfg.sensor_model, cfg.world.seed)
    period = 1.0 / cfg.nodes.rate_hz
    idx = np.arange(len(sensors))
    empty = World(WorldConfig(), grid).geometry()
    warm = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    n0 = cfg.aggregation.window_readings
    for k in range(n0):
        warm.apply(idx, sim.read(empty).ranges, np.full(idx.size, k * period))
    X, Y = grid.world_points()
    out: list[int | None] = []
    for lo, hi in boxes:
        fmap = copy.deepcopy(warm)
        w = World(WorldConfig(), grid)
        w.add("box", {"type": "rect", "min": list(lo), "max": list(hi)})
        geo = w.geometry()
        inside = (X >= lo[0]) & (X <= hi[0]) & (Y >= lo[1]) & (Y <= hi[1])
        got = None
        for r in range(1, max_rounds + 1):
            fmap.apply(idx, sim.read(geo).ranges, np.full(idx.size, (n0 + r) * period))
            if not inside.any() or float(fmap.sets().S[inside].max()) < cfg.planner.safe_threshold:
                got = r
                break
        out.append(got)
    return out


# ---- the run ---------------------------------------------------------------------------------------------
def run(quick: bool) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    n_events = 5 if quick else 36
    budget_s = 60.0 if quick else 240.0
    clear_m = cfg.robot.radius_m - cfg.area.resolution_m
    n_sensors = 4 * round(cfg.area.width_m / cfg.area.cell_m) * round(cfg.area.height_m / cfg.area.cell_m)
    ep = free_endpoint()
    records, timeouts, skipped = [], [], 0
    with tempfile.TemporaryDirectory(prefix="wsn-bench-e2e-") as tmp, Processes() as procs:
        tmpd = Path(tmp)
        say(NAME, f"starting ccd-server on {ep} and {N_NODES} sensor-node processes ({CONFIG.name})")
        procs.start(["ccd_server.cli", "run", "--config", str(CONFIG), "--listen", ep, "--no-baselines",
                     "--report-s", "30"], tmpd / "ccd.log")
        procs.start(["sensor_nodes.cli", "run", "--config", str(CONFIG), "--nodes", str(N_NODES), "--connect", ep],
                    tmpd / "nodes.log")
        obs = Observer(cfg, ep)
        try:
            need = 2 * cfg.aggregation.window_readings * n_sensors
            st = wait_until(lambda: (lambda s: s if s and s["sensors_alive"] == n_sensors
                                     and s["readings_applied"] >= need else None)(obs.status()),
                            WARMUP_TIMEOUT_S, 0.3)
            if st is None:
                raise RuntimeError(f"the map did not warm up within {WARMUP_TIMEOUT_S} s; logs in {tmpd}")
            if not wait_until(lambda: obs.world_states() >= N_NODES, 20, 0.2):
                raise RuntimeError("the nodes' world state did not answer")
            say(NAME, f"map warm ({st['readings_applied']:,} readings); starting the robot")
            gi = 0
            procs.start(["robot_client.cli", "run", "--config", str(CONFIG), "--robot-id", ROBOT, "--connect", ep,
                         "--start", f"{START_XY[0]},{START_XY[1]}", "--goal", f"{GOALS[0][0]},{GOALS[0][1]}",
                         "--stay", "--duration", str(budget_s + 60)], tmpd / "robot.log")
            if not wait_until(lambda: obs.latest_plan() and obs.pose, 30, 0.1):
                raise RuntimeError("the robot got no plan within 30 s")
            t_end = time.time() + budget_s
            k = 0
            last_goal_t = time.time()
            while len(records) < n_events and time.time() < t_end:
                x, y, _ = obs.pose
                pos = np.array([x, y])
                goal = np.array(GOALS[gi])
                _t, plan = obs.latest_plan()
                wps = np.asarray(plan["waypoints"], dtype=float).reshape(-1, 2)
                if np.hypot(*(pos - goal)) < ARRIVE_M or (plan["reason"] == "no_path" and time.time() - last_goal_t > 2):
                    gi = (gi + 1) % len(GOALS)
                    obs.goal(GOALS[gi])
                    last_goal_t = time.time()
                    wait_until(lambda: any(p["reason"] == "new_goal" for _, p in obs.plans_since(last_goal_t)), 3, 0.02)
                    continue
                if len(wps) < 2 or plan["reason"] == "no_path":
                    time.sleep(0.05)
                    continue
                p, left = point_ahead(wps, pos, AHEAD_M)
                if p is None or left < AHEAD_M + TAIL_M or not (
                        EDGE_M <= p[0] <= cfg.area.width_m - EDGE_M and EDGE_M <= p[1] <= cfg.area.height_m - EDGE_M):
                    skipped += 1
                    time.sleep(0.05)
                    continue
                lo, hi = p - BOX_M / 2, p + BOX_M / 2
                oid = f"bench{k}"
                k += 1
                seeing = _seeing_nodes(cfg, lo, hi)
                t_cmd = time.time()
                obs.command("add", oid, {"type": "rect", "min": lo.tolist(), "max": hi.tolist()})
                found = None
                deadline = t_cmd + EVENT_TIMEOUT_S
                while found is None and time.time() < deadline:
                    for t_recv, msg in obs.plans_since(t_cmd):
                        w = np.asarray(msg["waypoints"], dtype=float).reshape(-1, 2)
                        if len(w) >= 2:
                            c = path_clearance(w, lo, hi)
                            if c >= clear_m:
                                found = (t_recv, msg, c)
                                break
                    time.sleep(0.005)
                evs = obs.events_of(oid, "added")
                obs.command("remove", oid)
                if found is None or not evs:
                    timeouts.append({"id": oid, "events": len(evs), "plans": len(obs.plans_since(t_cmd))})
                    say(NAME, f"{oid}: no avoiding plan within {EVENT_TIMEOUT_S} s ({len(evs)} world events)")
                else:
                    by_node = {e["node_id"]: e["stamp"] for e in evs}
                    stamps = [by_node[n] for n in seeing if n in by_node] or list(by_node.values())
                    t_ev = min(stamps)
                    t_recv, msg, c = found
                    before = [[round(t - t_ev, 4), m["reason"], round(path_clearance(
                        np.asarray(m["waypoints"], dtype=float).reshape(-1, 2), lo, hi), 4) if m["waypoints"] else None]
                        for t, m in obs.plans_since(t_cmd) if t <= t_recv]
                    records.append({"plans_until_avoiding": before, "robot_xy_at_command": [x, y],
                                    "plan_left_m": left, "id": oid, "box": [lo.tolist(), hi.tolist()], "seeing_nodes": seeing,
                                    "event_stamps": by_node, "t_cmd": t_cmd, "t_event": t_ev, "t_plan_recv": t_recv,
                                    "plan_stamp": msg["stamp"], "reason": msg["reason"], "clearance_m": c,
                                    "delay_s": t_recv - t_ev, "delay_from_command_s": t_recv - t_cmd,
                                    "ccd_side_s": msg["stamp"] - t_ev})
                    if len(records) % 6 == 0 or len(records) == n_events:
                        d = [r["delay_s"] * 1e3 for r in records]
                        say(NAME, f"{len(records)}/{n_events} events: last {d[-1]:.0f} ms, median so far {median(d):.0f} ms")
                time.sleep(RECOVER_S)
            final = obs.status()
        finally:
            obs.close()
            walls = "wall_101_107" in (tmpd / "nodes.log").read_text(errors="replace")
    say(NAME, "offline replay: node rounds each box needs before the map marks all of it unsafe")
    rounds = evidence_rounds(cfg, [tuple(r["box"]) for r in records], EVIDENCE_MAX_ROUNDS)
    for r, n in zip(records, rounds):
        r["evidence_rounds"] = n
    return _report(quick, n_events, records, timeouts, skipped, final, clear_m, walls, cfg)


def _report(quick, n_events, records, timeouts, skipped, final, clear_m, walls, cfg) -> dict:
    d = [r["delay_s"] * 1e3 for r in records]
    dc = [r["delay_from_command_s"] * 1e3 for r in records]
    ccd = [r["ccd_side_s"] * 1e3 for r in records]
    # the CCD's first reaction: its first new plan after the event, avoiding or not
    first = [next((t * 1e3 for t, reason, _c in r["plans_until_avoiding"] if reason != "refresh" and t >= 0),
                  r["delay_s"] * 1e3) for r in records]
    crossed = sum(any(reason != "refresh" and t >= 0 and (c is None or c < clear_m)
                      for t, reason, c in r["plans_until_avoiding"]) for r in records)
    rows = []
    for label, xs in (("world event stamp -> avoiding plan received", d),
                      ("command sent -> avoiding plan received", dc),
                      ("world event stamp -> avoiding plan stamped by the CCD", ccd),
                      ("world event stamp -> first new plan received (avoiding or not)", first)):
        rows.append([label, len(xs), percentile(xs, 50), percentile(xs, 95), percentile(xs, 99), spread(xs)])
    reasons = {}
    for r in records:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    notes = [f"{len(records)} events ({len(timeouts)} without an avoiding plan within {EVENT_TIMEOUT_S:g} s, not in "
             f"the table); {BOX_M} m box {AHEAD_M} m ahead of the robot on its current plan; avoiding = every "
             f"segment >= {clear_m:.3f} m from the box (robot radius - one raster point)",
             f"in {crossed} of {len(records)} events the CCD's first new plan after the event still crossed "
             f"the box (clearance < {clear_m:.3f} m): the map had not darkened all of it yet, and the "
             f"avoiding plan came with later readings",
             f"median clearance of the avoiding plans {median([r['clearance_m'] for r in records]):.3f} m; "
             f"plan reasons: {reasons}",
             f"nodes at {CONFIG.name}'s 20 Hz: a command waits up to one tick (50 ms) before it is in the world, "
             f"so 'command sent' adds that wait; the CCD replans at most every 50 ms "
             f"(planner.replan_min_interval_s) and its nav loop ticks every 10 ms",
             ("final CCD status: " + (f"readings applied {final['readings_applied']:,}, dropped "
                                      f"{final['readings_dropped']}, lost {final['readings_lost']}" if final else "?"))
             + ("; the scenario's scripted walls were triggered" if walls else "")]
    tables = [table("Obstacle appears on the robot's path -> the robot has a plan around it "
                    "(paper_dynamic, 1600 sensors at 20 Hz, real processes)",
                    ["delay", "events", "p50 ms", "p95 ms", "p99 ms", "min..max ms"], rows, notes)]
    period_ms = 1e3 / cfg.nodes.rate_hz
    groups: dict[str, list[dict]] = {}
    for r in records:
        n = r.get("evidence_rounds")
        key = f"> {EVIDENCE_MAX_ROUNDS}" if n is None else ("1" if n == 1 else "2-3" if n <= 3 else f"4-{EVIDENCE_MAX_ROUNDS}")
        groups.setdefault(key, []).append(r)
    first_round = {"1": 1, "2-3": 2, f"4-{EVIDENCE_MAX_ROUNDS}": 4, f"> {EVIDENCE_MAX_ROUNDS}": EVIDENCE_MAX_ROUNDS + 1}
    ev_rows = [[key, len(rs), (first_round[key] - 1) * period_ms,
                median([r["delay_s"] * 1e3 for r in rs]), max(r["delay_s"] * 1e3 for r in rs)]
               for key, rs in sorted(groups.items(), key=lambda kv: (kv[0].startswith(">"), kv[0]))]
    tables.append(table(
        "Why the tail: node rounds each box needs before the map marks all of it unsafe (offline replay of "
        "the same boxes, no robot), against the delays measured live",
        ["rounds until max S in the box < safe_threshold", "events", "map ready >= ms after the event stamp",
         "median delay ms", "max delay ms"], ev_rows,
        [f"one round = one node tick ({period_ms:.0f} ms); round 1 is the tick of the event itself; a plan through a box point with S >= "
         f"{cfg.planner.safe_threshold} is a valid plan on the map the CCD has",
         "a sensor whose new echo is within drop_on_jump_m of its previous echo, or an echo appearing within "
         "delta_r of the maximum range, keeps its window of older readings, so their evidence fades only as "
         "new readings push them out"]))
    targets = [target("p95 world event -> avoiding plan", percentile(d, 95) if d else float("inf"), "<=", 100.0, "ms"),
               target("events measured", len(records), ">=", n_events if quick else 30)]
    return {"name": NAME, "title": "End to end (obstacle -> new plan at the robot)", "tables": tables,
            "targets": targets, "data": {"events": records, "timeouts": timeouts, "skipped_polls": skipped,
                                         "final_status": final}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
