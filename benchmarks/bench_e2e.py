"""End to end: from an obstacle appearing in the world to the robot holding a plan around it.

Two phases, each with the real processes on loopback: ``ccd-server run`` (map + navigation) and
``sensor-nodes run --nodes 2`` at 20 Hz. This process is one more Zenoh peer, a plain client
that times everything from the instant it sends its ``WorldCommand`` (``wsn/world/obstacles``):

**Moving robot** (``configs/paper_dynamic.toml``, 1600 sensors, plus ``robot-client run`` with
one robot). This process keeps the robot moving (a cycle of goals far apart, the next one sent
when the robot gets close to the current one) and for each event

1. takes the robot's current plan (``wsn/robots/r1/path``) and pose (``wsn/robots/r1/pose``),
   and puts a ``BOX_M`` square box on the plan ``AHEAD_M`` ahead of the robot;
2. the nodes apply it on their next tick and publish a ``WorldEvent`` stamped with that tick's
   time; the readings of that tick already see the box;
3. waits for the first plan whose every segment keeps ``radius - resolution`` clear of the box
   (the robot disc, one raster point thinner, swept along the waypoints never touches it);
4. removes the box and lets the map recover for ``RECOVER_S`` before the next event.

The scripted walls of the scenario appear only when a robot enters cell 41 (x < 0.25 m); the
goals keep the robot away.

**Standing robot** (``configs/paper_static.toml``, the issue's setup). This process is the
robot itself: it stands still in the middle of cell ``STAND_CELL`` (publishing its pose at
``robot.pose_rate_hz``) with a goal ``STAND_GOAL_CELL`` straight ahead, and for each event puts
a ``WALL_LEN_M`` wall across its plan ``WALL_AHEAD_M`` ahead, waits for the first avoiding
plan, removes the wall and waits until its plan runs through the freed place again.

Delays, both reported: from the command sent here (what a user sees), and from the world-event
stamp of the node whose sensors see the obstacle (the earliest of them when both do; the
command waits up to one node period for that tick). All processes share one clock. The
breakdown splits each delay at the node's tick, the arrival here of that node's readings of
the tick, and the CCD's latency record of the avoiding plan (``nav_service``: when the map
change reached the navigation, when its pass started, the cost-field update, the replanning,
the publication). An offline replay of the same obstacles counts how many node rounds the map
needs before every point inside each one is unsafe.
"""

from __future__ import annotations

import json
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import (Processes, ROOT, free_endpoint, median, percentile, say, spread, table, target, wait_until,
                    wait_warm)
from sensor_nodes.routing import nodes_seeing_box
from wsn_common.polylines import path_clearance, point_ahead

NAME = "bench_e2e"
CONFIG = ROOT / "configs" / "paper_dynamic.toml"
STATIC_CONFIG = ROOT / "configs" / "paper_static.toml"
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
STAND_CELL = 41           # standing phase: the robot stands in the middle of this cell ...
STAND_GOAL_CELL = 121     # ... with a goal in this one, straight ahead (the same column)
WALL_AHEAD_M = 0.5        # the wall goes across the plan this far ahead of the robot
WALL_LEN_M = 0.8
WALL_THICK_M = 0.05
RESTORE_TIMEOUT_S = 8.0   # after a wall is removed: wait this long for the plan to run through again
P95_TARGET_MS = 60.0      # command -> avoiding plan, at 20 Hz (issue 14)
P99_TARGET_MS = 80.0
LATENCY_RE = re.compile(r"robot (\S+): plan (\d+) \((\w+)\).*latency: map change at (-?[\d.]+), pass at ([\d.]+), "
                        r"synced ([\d.]+), planned ([\d.]+), published ([\d.]+)")


# ---- the observer session ---------------------------------------------------------------------------
class Observer:
    """This process's Zenoh peer: plans, poses and world events of the run, with receipt times;
    ``readings``: the reading batches too (their receipt times; a reading subscriber is one
    more receiver the nodes' blocking publications wait for, which a flood must not meet)."""

    def __init__(self, cfg, endpoint: str, readings: bool = True) -> None:
        from wsn_common.io.zenoh_bus import Bus
        from wsn_common.protocol import Keys

        self.keys = Keys(cfg.network.prefix)
        self.bus = Bus.open(cfg.network, connect=[endpoint])
        self.lock = threading.Lock()
        self.plans: list[tuple[float, dict]] = []      # (receipt time, PathMsg as dict)
        self.pose: tuple[float, float, float] | None = None
        self.events: list[dict] = []                   # WorldEvent dicts (+ "recv")
        self.readings: list[tuple[float, str]] = []    # (receipt time, node id) of reading batches
        self.bus.subscribe(self.keys.robot_path(ROBOT), self._on_path)
        self.bus.subscribe(self.keys.robot_pose(ROBOT), self._on_pose)
        self.bus.subscribe(self.keys.world_events_all, self._on_event)
        if readings:
            self.bus.subscribe(self.keys.readings_all, self._on_readings)

    def _on_path(self, key: str, payload: bytes) -> None:
        now = time.time()
        msg = json.loads(payload)
        with self.lock:
            self.plans.append((now, msg))

    def _on_pose(self, key: str, payload: bytes) -> None:
        p = json.loads(payload)
        self.pose = (float(p["x"]), float(p["y"]), time.time())

    def _on_readings(self, key: str, payload: bytes) -> None:
        now = time.time()
        with self.lock:
            self.readings.append((now, self.keys.last_segment(key)))
            if len(self.readings) > 4000:
                del self.readings[:2000]

    def first_readings_after(self, t: float, nodes: list[str]) -> float | None:
        """Receipt time of the first reading batch of one of ``nodes`` received after ``t``."""
        with self.lock:
            return next((r for r, n in self.readings if r >= t and n in nodes), None)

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

    def stand(self, xy: tuple[float, float], rate_hz: float, stop: threading.Event) -> threading.Thread:
        """Be the robot: publish a pose at ``xy`` at ``rate_hz`` until ``stop`` (a thread)."""
        from wsn_common.protocol import Pose

        def loop() -> None:
            while not stop.wait(1.0 / rate_hz):
                self.bus.put(self.keys.robot_pose(ROBOT), Pose(x=xy[0], y=xy[1], theta=-np.pi / 2,
                                                               stamp=time.time()).to_bytes())

        th = threading.Thread(target=loop, name="bench-e2e-pose", daemon=True)
        th.start()
        return th

    def close(self) -> None:
        self.bus.close()


def evidence_rounds(cfg, boxes: list[tuple[list, list]], max_rounds: int, aggregation=None) -> list[int | None]:
    """Offline replay: node rounds after a box appears until every map point inside it is unsafe.

    One ``FuzzyMap`` of the scenario is warmed up with ``window_readings`` rounds of the
    scenario's world at its start (no scripted obstacle triggered); for each box a copy of it gets
    rounds of the world with that box until the largest S at a raster point inside the box is
    below ``planner.safe_threshold`` (None: not within ``max_rounds``). No robot, no transport:
    what the map alone needs. ``aggregation``: another evidence rule (default the scenario's).
    """
    import copy

    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors
    from sensor_nodes.sonar import SonarSimulator
    from wsn_common.world import World

    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    sim = SonarSimulator(sensors, cfg.sensor_model, cfg.world.seed)
    period = 1.0 / cfg.nodes.rate_hz
    idx = np.arange(len(sensors))
    empty = World(cfg.world, grid).geometry()
    warm = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation if aggregation is None else aggregation)
    n0 = cfg.aggregation.window_readings
    for k in range(n0):
        warm.apply(idx, sim.read(empty).ranges, np.full(idx.size, k * period))
    X, Y = grid.world_points()
    out: list[int | None] = []
    for lo, hi in boxes:
        fmap = copy.deepcopy(warm)
        w = World(cfg.world, grid)
        w.add("bench_box", {"type": "rect", "min": list(lo), "max": list(hi)})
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


# ---- one system under test ---------------------------------------------------------------------------
def _start_system(procs: Processes, cfg, config: Path, tmpd: Path, ep: str) -> Observer:
    """``ccd-server run`` and the node processes of ``config``; this peer once the map is warm."""
    n_sensors = 4 * round(cfg.area.width_m / cfg.area.cell_m) * round(cfg.area.height_m / cfg.area.cell_m)
    say(NAME, f"starting ccd-server on {ep} and {N_NODES} sensor-node processes ({config.name})")
    procs.start(["ccd_server.cli", "run", "--config", str(config), "--listen", ep, "--no-baselines",
                 "--report-s", "30"], tmpd / "ccd.log")
    procs.start(["sensor_nodes.cli", "run", "--config", str(config), "--nodes", str(N_NODES), "--connect", ep],
                tmpd / "nodes.log")
    obs = Observer(cfg, ep)
    try:
        st = wait_warm(obs.status, n_sensors, cfg.aggregation.window_readings, WARMUP_TIMEOUT_S)
        if st is None:
            raise RuntimeError(f"the map did not warm up within {WARMUP_TIMEOUT_S} s; logs in {tmpd}")
        if not wait_until(lambda: obs.world_states() >= N_NODES, 20, 0.2):
            raise RuntimeError("the nodes' world state did not answer")
        say(NAME, f"map warm ({st['readings_applied']:,} readings)")
    except BaseException:
        obs.close()
        raise
    return obs


def _avoiding_plan(obs: Observer, t_cmd: float, lo: np.ndarray, hi: np.ndarray, clear_m: float,
                   timeout_s: float) -> tuple[float, dict, float] | None:
    """(receipt, plan, clearance) of the first plan received after ``t_cmd`` that keeps
    ``clear_m`` from the rectangle, or None within ``timeout_s``."""
    deadline = t_cmd + timeout_s
    seen = 0
    while time.time() < deadline:
        plans = obs.plans_since(t_cmd)
        for t_recv, msg in plans[seen:]:
            w = np.asarray(msg["waypoints"], dtype=float).reshape(-1, 2)
            if len(w) >= 2:
                c = path_clearance(w, lo, hi)
                if c >= clear_m:
                    return t_recv, msg, c
        seen = len(plans)
        time.sleep(0.002)
    return None


def _record(obs: Observer, cfg, oid: str, lo: np.ndarray, hi: np.ndarray, t_cmd: float, found, clear_m: float,
            extra: dict) -> dict | None:
    """One event's numbers (None when no node reported the obstacle)."""
    evs = obs.events_of(oid, "added")
    if not evs:
        return None
    seeing = nodes_seeing_box(cfg, lo, hi, N_NODES)
    by_node = {e["node_id"]: e["stamp"] for e in evs}
    stamps = [(by_node[n], n) for n in seeing if n in by_node] or [(v, k) for k, v in by_node.items()]
    t_ev, ev_node = min(stamps)
    t_recv, msg, c = found
    t_read = obs.first_readings_after(t_ev, [n for _, n in stamps])
    before = [[round(t - t_ev, 4), m["reason"], round(path_clearance(
        np.asarray(m["waypoints"], dtype=float).reshape(-1, 2), lo, hi), 4) if m["waypoints"] else None]
        for t, m in obs.plans_since(t_cmd) if t <= t_recv]
    return {"plans_until_avoiding": before, "id": oid, "box": [lo.tolist(), hi.tolist()], "seeing_nodes": seeing,
            "event_node": ev_node, "event_stamps": by_node, "t_cmd": t_cmd, "t_event": t_ev, "t_readings_recv": t_read,
            "t_plan_recv": t_recv, "plan_id": msg["plan_id"], "plan_stamp": msg["stamp"], "reason": msg["reason"],
            "clearance_m": c, "delay_s": t_recv - t_ev, "delay_from_command_s": t_recv - t_cmd,
            "ccd_side_s": msg["stamp"] - t_ev, **extra}


def _one_event(obs: Observer, cfg, oid: str, lo: np.ndarray, hi: np.ndarray, clear_m: float, extra: dict,
               records: list[dict], timeouts: list[dict], n_events: int, phase: str) -> dict | None:
    """Put the obstacle ``oid`` in the world, wait for the first plan around it, take it out
    again; the record (also appended to ``records``), or None (a miss, in ``timeouts``)."""
    t_cmd = time.time()
    obs.command("add", oid, {"type": "rect", "min": lo.tolist(), "max": hi.tolist()})
    found = _avoiding_plan(obs, t_cmd, lo, hi, clear_m, EVENT_TIMEOUT_S)
    obs.command("remove", oid)
    rec = None if found is None else _record(obs, cfg, oid, lo, hi, t_cmd, found, clear_m, extra)
    if rec is None:
        timeouts.append({"id": oid, "events": len(obs.events_of(oid, "added")), "plans": len(obs.plans_since(t_cmd))})
        say(NAME, f"{oid}: no avoiding plan within {EVENT_TIMEOUT_S} s")
        return None
    records.append(rec)
    if len(records) % 6 == 0 or len(records) == n_events:
        d = [r["delay_from_command_s"] * 1e3 for r in records]
        say(NAME, f"{phase}: {len(records)}/{n_events} events: last {d[-1]:.0f} ms from the command, "
                  f"median so far {median(d):.0f} ms")
    return rec


def _attach_latency(records: list[dict], log_path: Path) -> None:
    """The CCD's latency record (``nav_service``) of each event's avoiding plan, by plan id."""
    lat = {}
    for line in log_path.read_text(errors="replace").splitlines():
        m = LATENCY_RE.search(line)
        if m and m.group(1) == ROBOT:
            lat[int(m.group(2))] = dict(zip(("map_change", "pass", "synced", "planned", "published"),
                                            (float(m.group(i)) for i in range(4, 9))))
    for r in records:
        r["ccd_latency"] = lat.get(int(r["plan_id"]))


# ---- phase 1: a moving robot, boxes on its plan -----------------------------------------------------
def _moving_phase(procs: Processes, tmpd: Path, quick: bool) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    n_events = 5 if quick else 36
    budget_s = 60.0 if quick else 240.0
    clear_m = cfg.robot.radius_m - cfg.area.resolution_m
    ep = free_endpoint()
    records, timeouts, skipped = [], [], 0
    obs = _start_system(procs, cfg, CONFIG, tmpd, ep)
    try:
        say(NAME, "moving robot: starting robot-client")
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
            _one_event(obs, cfg, oid, lo, hi, clear_m, {"robot_xy_at_command": [x, y], "plan_left_m": left},
                       records, timeouts, n_events, "moving")
            time.sleep(RECOVER_S)
        final = obs.status()
    finally:
        obs.close()
    walls = "wall_101_107" in (tmpd / "nodes.log").read_text(errors="replace")
    _attach_latency(records, tmpd / "ccd.log")
    return {"cfg": cfg, "config": CONFIG.name, "n_events": n_events, "records": records, "timeouts": timeouts,
            "skipped": skipped, "final": final, "clear_m": clear_m, "walls": walls,
            "what": f"a moving robot, a {BOX_M} m box {AHEAD_M} m ahead on its plan"}


# ---- phase 2: a robot standing still, a wall across its plan -------------------------------------------
def _wall_across(cfg, wps: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """A WALL_LEN_M x WALL_THICK_M rectangle across the plan WALL_AHEAD_M ahead of ``pos``,
    perpendicular to the plan's main direction there, shifted to lie inside the area."""
    p, _left = point_ahead(wps, pos, WALL_AHEAD_M)
    if p is None:
        return None
    d = p - pos
    along_x = abs(d[0]) >= abs(d[1])  # the plan runs along x: the wall spans y
    half = np.array([WALL_THICK_M, WALL_LEN_M]) / 2 if along_x else np.array([WALL_LEN_M, WALL_THICK_M]) / 2
    size = np.array([cfg.area.width_m, cfg.area.height_m])
    c = np.clip(p, half, size - half)
    return c - half, c + half


def _standing_phase(procs: Processes, tmpd: Path, quick: bool) -> dict:
    from wsn_common.config import load_config
    from wsn_common.geometry import Grid

    cfg = load_config(STATIC_CONFIG)
    grid = Grid.from_config(cfg.area)
    n_events = 5 if quick else 30
    budget_s = 60.0 if quick else 240.0
    clear_m = cfg.robot.radius_m - cfg.area.resolution_m
    stand = np.asarray(grid.cell_center(STAND_CELL), dtype=float)
    goal = tuple(float(v) for v in grid.cell_center(STAND_GOAL_CELL))
    ep = free_endpoint()
    records, timeouts, skipped = [], [], 0
    obs = _start_system(procs, cfg, STATIC_CONFIG, tmpd, ep)
    stop = threading.Event()
    try:
        say(NAME, f"standing robot: this process stands at {stand.round(3).tolist()} (cell {STAND_CELL}) "
                  f"with a goal in cell {STAND_GOAL_CELL}")
        obs.stand((float(stand[0]), float(stand[1])), cfg.robot.pose_rate_hz, stop)
        time.sleep(0.3)
        if not wait_until(lambda: (obs.goal(goal), obs.latest_plan())[1], 10, 0.5):
            raise RuntimeError("the standing robot got no plan within 10 s")
        t_end = time.time() + budget_s
        k = 0
        while len(records) < n_events and time.time() < t_end:
            _t, plan = obs.latest_plan()
            wps = np.asarray(plan["waypoints"], dtype=float).reshape(-1, 2)
            rect = _wall_across(cfg, wps, stand) if len(wps) >= 2 else None
            if rect is None:
                skipped += 1
                time.sleep(0.1)
                continue
            lo, hi = rect
            oid = f"wall{k}"
            k += 1
            rec = _one_event(obs, cfg, oid, lo, hi, clear_m, {}, records, timeouts, n_events, "standing")
            # the next event must be a reroute again: wait until the plan runs through the freed place
            t_rm = time.time()
            time.sleep(RECOVER_S / 2)
            back = wait_until(lambda: (lambda lp: lp is not None and len(lp[1]["waypoints"]) >= 2 and path_clearance(
                np.asarray(lp[1]["waypoints"], dtype=float).reshape(-1, 2), lo, hi) < clear_m)(obs.latest_plan()),
                RESTORE_TIMEOUT_S, 0.05)
            if not back:
                say(NAME, f"{oid}: the plan did not come back through the freed place within "
                          f"{RESTORE_TIMEOUT_S + RECOVER_S / 2:g} s")
            elif rec is not None:
                rec["plan_back_after_s"] = time.time() - t_rm
            time.sleep(0.2)
        final = obs.status()
    finally:
        stop.set()
        obs.close()
    _attach_latency(records, tmpd / "ccd.log")
    return {"cfg": cfg, "config": STATIC_CONFIG.name, "n_events": n_events, "records": records,
            "timeouts": timeouts, "skipped": skipped, "final": final, "clear_m": clear_m, "walls": False,
            "what": f"a robot standing in cell {STAND_CELL}, a {WALL_LEN_M} m wall {WALL_AHEAD_M} m ahead across its plan"}


# ---- the run ---------------------------------------------------------------------------------------------
def run(quick: bool) -> dict:
    phases = []
    for name, fn in (("moving", _moving_phase), ("standing", _standing_phase)):
        with tempfile.TemporaryDirectory(prefix=f"wsn-bench-e2e-{name}-") as tmp, Processes() as procs:
            phases.append(fn(procs, Path(tmp), quick))
    for ph in phases:
        cfg = ph["cfg"]
        say(NAME, f"offline replay ({ph['config']}): node rounds each obstacle needs before the map marks all of it unsafe")
        boxes = [tuple(r["box"]) for r in ph["records"]]
        now = evidence_rounds(cfg, boxes, EVIDENCE_MAX_ROUNDS)
        old = evidence_rounds(cfg, boxes, EVIDENCE_MAX_ROUNDS, cfg.aggregation.model_copy(update={"drop_on_closer_m": None}))
        for r, n, o in zip(ph["records"], now, old):
            r["evidence_rounds"] = n
            r["evidence_rounds_every_jump_at_once"] = o
    return _report(quick, phases)


# ---- the report ------------------------------------------------------------------------------------------
STAGES = [  # (label, start, end) over the per-event timeline of _timeline
    ("command -> node tick (waits for the next tick: the physical floor)", "cmd", "tick"),
    ("node tick -> its readings received (simulate, encode, transport)", "tick", "readings"),
    ("readings -> map change reaches the navigation (ingest, notify)", "readings", "map_change"),
    ("map change -> navigation pass starts", "map_change", "pass"),
    ("map -> cost field (sets, CostField.update, planner.update)", "pass", "synced"),
    ("replanning (D* Lite repair, path checks)", "synced", "planned"),
    ("publishing", "planned", "published"),
    ("plan published -> received by the client", "published", "recv"),
]


def _timeline(r: dict) -> dict | None:
    lat = r.get("ccd_latency")
    if lat is None or lat["map_change"] < 0 or r.get("t_readings_recv") is None:
        return None
    return {"cmd": r["t_cmd"], "tick": r["t_event"], "readings": r["t_readings_recv"], **lat, "recv": r["t_plan_recv"]}


def _phase_tables(ph: dict) -> tuple[list[dict], list[dict]]:
    cfg, records, timeouts, clear_m = ph["cfg"], ph["records"], ph["timeouts"], ph["clear_m"]
    tag = f"{ph['config']}, {ph['what']}"
    d = [r["delay_s"] * 1e3 for r in records]
    dc = [r["delay_from_command_s"] * 1e3 for r in records]
    ccd = [r["ccd_side_s"] * 1e3 for r in records]
    first = [next((t * 1e3 for t, reason, _c in r["plans_until_avoiding"] if reason != "refresh" and t >= 0),
                  r["delay_s"] * 1e3) for r in records]
    crossed = sum(any(reason != "refresh" and t >= 0 and (c is None or c < clear_m)
                      for t, reason, c in r["plans_until_avoiding"]) for r in records)
    rows = []
    for label, xs in (("command sent -> avoiding plan received (external client)", dc),
                      ("world event stamp -> avoiding plan received", d),
                      ("world event stamp -> avoiding plan stamped by the CCD", ccd),
                      ("world event stamp -> first new plan received (avoiding or not)", first)):
        rows.append([label, len(xs), percentile(xs, 50), percentile(xs, 95), percentile(xs, 99), spread(xs)])
    reasons: dict[str, int] = {}
    for r in records:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    final = ph["final"]
    period_ms = 1e3 / cfg.nodes.rate_hz
    notes = [f"{len(records)} events ({len(timeouts)} without an avoiding plan within {EVENT_TIMEOUT_S:g} s, not in "
             f"the table); avoiding = every segment >= {clear_m:.4f} m from the obstacle (robot radius - one raster point)",
             f"in {crossed} of {len(records)} events the CCD's first new plan after the event still crossed the obstacle",
             f"median clearance of the avoiding plans {median([r['clearance_m'] for r in records]):.3f} m; "
             f"plan reasons: {reasons}",
             f"nodes at {cfg.nodes.rate_hz:g} Hz: a command waits up to one tick ({period_ms:.0f} ms) before it is in the "
             f"world, so 'command sent' includes that wait",
             ("final CCD status: " + (f"readings applied {final['readings_applied']:,}, dropped "
                                      f"{final['readings_dropped']}, lost {final['readings_lost']}" if final else "?"))
             + ("; the scenario's scripted walls were triggered" if ph["walls"] else "")]
    tables = [table(f"Obstacle appears -> the robot has a plan around it ({tag}; real processes)",
                    ["delay", "events", "p50 ms", "p95 ms", "p99 ms", "min..max ms"], rows, notes)]
    lines = [tl for tl in (_timeline(r) for r in records) if tl is not None]
    b_rows = []
    for label, a, b in STAGES:
        xs = [(tl[b] - tl[a]) * 1e3 for tl in lines]
        b_rows.append([label, len(xs), median(xs), percentile(xs, 95), spread(xs)])
    tot = [(tl["recv"] - tl["cmd"]) * 1e3 for tl in lines]
    net = [(tl["recv"] - tl["tick"]) * 1e3 for tl in lines]
    b_rows.append(["total: command -> avoiding plan received", len(tot), median(tot), percentile(tot, 95), spread(tot)])
    b_rows.append(["total minus the tick wait: node tick -> avoiding plan received", len(net), median(net),
                   percentile(net, 95), spread(net)])
    tables.append(table(f"Where the time goes, command -> avoiding plan ({tag})",
                        ["stage", "events", "median ms", "p95 ms", "min..max ms"], b_rows,
                        ["timestamps: this client (command, readings and plan receipt), the node's world-event "
                         "stamp (its tick), the CCD's latency record of the avoiding plan (nav_service log); one clock",
                         "'map change reaches the navigation' is the first map change of the pass that published the "
                         "avoiding plan: a later one when the plan came with a later round",
                         f"{len(records) - len(lines)} events without a complete record are left out of this table"]))
    groups: dict[str, list[dict]] = {}
    for r in records:
        n = r.get("evidence_rounds")
        key = f"> {EVIDENCE_MAX_ROUNDS}" if n is None else ("1" if n == 1 else "2-3" if n <= 3 else f"4-{EVIDENCE_MAX_ROUNDS}")
        groups.setdefault(key, []).append(r)
    first_round = {"1": 1, "2-3": 2, f"4-{EVIDENCE_MAX_ROUNDS}": 4, f"> {EVIDENCE_MAX_ROUNDS}": EVIDENCE_MAX_ROUNDS + 1}
    ev_rows = [[key, len(rs), sum(1 for r in rs if r.get("evidence_rounds_every_jump_at_once") == 1),
                (first_round[key] - 1) * period_ms,
                median([r["delay_from_command_s"] * 1e3 for r in rs]), max(r["delay_from_command_s"] * 1e3 for r in rs)]
               for key, rs in sorted(groups.items(), key=lambda kv: (kv[0].startswith(">"), kv[0]))]
    old_hist: dict[str, int] = {}
    for r in records:
        o = r.get("evidence_rounds_every_jump_at_once")
        old_hist[str(o)] = old_hist.get(str(o), 0) + 1
    agg = cfg.aggregation
    tables.append(table(
        f"Node rounds each obstacle needs before the map marks all of it unsafe (offline replay of the same "
        f"obstacles, no robot; {ph['config']})",
        ["rounds until max S inside < safe_threshold", "events", "of them 1 round with every jump at once (old rule)",
         "map ready >= ms after the event stamp", "median delay from the command ms", "max delay ms"], ev_rows,
        [f"one round = one node tick ({period_ms:.0f} ms); round 1 is the tick of the event itself; a plan through a "
         f"point with S >= {cfg.planner.safe_threshold} is a valid plan on the map the CCD has",
         f"rule: an echo nearer than every range in its sensor's window by more than drop_on_closer_m = "
         f"{agg.drop_on_closer_m} m drops the window at once; a farther jump (> drop_on_jump_m = {agg.drop_on_jump_m} m, "
         f"or an echo vanishing) only once the next reading confirms it",
         f"the old rule (every jump at once, an echo appearing within delta_r of the maximum range no jump) on the "
         f"same obstacles: rounds {dict(sorted(old_hist.items()))}"]))
    one = sum(1 for r in records if r.get("evidence_rounds") == 1)
    targets = [target(f"{ph['config']}: p95 command -> avoiding plan", percentile(dc, 95) if dc else float("inf"),
                      "<=", P95_TARGET_MS, "ms"),
               target(f"{ph['config']}: p99 command -> avoiding plan", percentile(dc, 99) if dc else float("inf"),
                      "<=", P99_TARGET_MS, "ms"),
               target(f"{ph['config']}: obstacles unsafe after their first round (replay)", one, "==", len(records)),
               target(f"{ph['config']}: events measured", len(records), ">=", ph["n_events"] if ph["n_events"] < 30 else 30)]
    return tables, targets


def _report(quick: bool, phases: list[dict]) -> dict:
    tables, targets, data = [], [], {}
    for ph in phases:
        t, g = _phase_tables(ph)
        tables += t
        targets += g
        data[ph["config"]] = {"events": ph["records"], "timeouts": ph["timeouts"], "skipped_polls": ph["skipped"],
                              "final_status": ph["final"]}
    moving = phases[0]
    d = [r["delay_s"] * 1e3 for r in moving["records"]]
    targets.append(target(f"{moving['config']}: p95 world event -> avoiding plan", percentile(d, 95) if d else float("inf"),
                          "<=", 100.0, "ms"))
    return {"name": NAME, "title": "End to end (obstacle -> new plan at the robot)", "tables": tables,
            "targets": targets, "data": data}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
