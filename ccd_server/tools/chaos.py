"""The chaos soak (``make chaos``): real processes, seeded faults, invariants checked throughout.

Theory of operation
-------------------
On loopback this starts the CCD (``ccd-server run``, ``--tiles`` optional), one
``sensor-nodes run --nodes K --node-index I`` process per node (so one can be killed alone)
and 3-5 ``robot-client run`` processes, each driving one leg to a reachable goal cell; when a
robot arrives (its process exits 0) the next leg starts where it stands. Once the map is warm,
the seeded schedule (``chaos_faults``) kills (-9), pauses (SIGSTOP/SIGCONT) and restarts
nodes, the CCD, tile workers and robots, and adds and removes obstacles (a ``WorldCommand``;
after every node restart the whole world is sent again, since a node keeps its world only in
memory). Plain Zenoh sessions sample poses and plans as they come (plans on one of their own,
``Soak.check_plan_feed``), ``ccd/status`` every ``--status-s`` and ``ccd/map`` every ``--map-s``
(``CcdQuerier``), and /proc for the children's fds and RSS.
Every decision about a sample is made by the pure ``chaos_invariants``; this module only
starts, signals, samples and prints.

Recovery is timed from the end of a fault (the restart or SIGCONT; the command for obstacles)
to: all sensors alive again (nodes), all sensors alive and every driving robot holding a new
plan (CCD), every tile alive (worker), the robot's first plan (robot), the map showing the
obstacle (add) or its covered area safe again (remove). The run ends by itself; exit status 0
only with 0 violations. Everything goes to ``out/chaos`` (JSON and the children's logs).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import random
import shutil
import signal
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ccd_server.tools import chaos_invariants as inv
from ccd_server.tools.chaos_faults import Fault, FaultKind, ScheduleSpec, pick_obstacle, schedule
from sensor_nodes.routing import node_share
from wsn_common.config import ScenarioConfig, load_config
from wsn_common.errors import ConfigError, WsnError
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.io.cli import describe, exit_on_config_error, setup_logging
from wsn_common.io.endpoints import free_endpoint
from wsn_common.io.supervisor import Supervisor
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import CcdStatus, Keys, PathMsg, Pose, WorldCommand, WorldEvent

DEFAULT_OUT = Path("out") / "chaos"


class SoakFailed(WsnError):
    """The soak could not get going (no warm map)."""


def _say(text: str) -> None:
    print(f"[chaos {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def _proc_sample(pid: int) -> tuple[int, float] | None:
    try:
        n_fd = len(os.listdir(f"/proc/{pid}/fd"))
        with open(f"/proc/{pid}/status") as f:
            rss = next((int(line.split()[1]) for line in f if line.startswith("VmRSS:")), 0)
        return n_fd, rss / 1024.0
    except (OSError, StopIteration, ValueError):
        return None


def _cmdline(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return None


def _children_of(pids: set[int]) -> dict[int, int]:
    """pid -> parent pid of every live process whose parent is in ``pids`` (one /proc scan)."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid in pids:
            out[int(entry)] = ppid
    return out


class RenewableSession:
    """A Zenoh session of the harness's own, linked to the CCD's endpoint, that ``renew``
    replaces with a fresh one (its subscriptions declared again). The CCD's pauses and restarts
    can leave an old session's link to it dead while every other peer's works (``CcdQuerier``,
    ``Soak.check_plan_feed``). ``renewed_at``: when, for the report; a new session is churn for
    every peer, which links to it over gossip. Not thread-safe: its owner serialises."""

    def __init__(self, cfg: ScenarioConfig, endpoint: str,
                 subscriptions: Sequence[tuple[str, Callable[[str, bytes], None]]] = ()) -> None:
        self._cfg, self._ep, self._subscriptions = cfg, endpoint, list(subscriptions)
        self.bus = self._open()
        self.renewed_at: list[float] = []

    def _open(self) -> Bus:
        bus = Bus.open(self._cfg.network, connect=[self._ep])
        for key, callback in self._subscriptions:
            bus.subscribe(key, callback)
        return bus

    @property
    def renewed(self) -> int:
        return len(self.renewed_at)

    def renew(self) -> None:
        self.bus.close()
        self.bus = self._open()
        self.renewed_at.append(time.time())

    def close(self) -> None:
        self.bus.close()  # idempotent


class CcdQuerier:
    """The harness's queries to the CCD, on a session of their own (``RenewableSession``) that
    is renewed after ``renew_after`` empty answers in a row while the CCD process runs. A Zenoh
    1.10 session that saw a queryable go and come back (the CCD killed and restarted) can keep
    getting no replies while its subscriptions work (eclipse-zenoh/zenoh#2767); a new session
    asks afresh. Robots never query the CCD, so this is the harness's problem only. Thread-safe
    (one lock)."""

    def __init__(self, cfg: ScenarioConfig, endpoint: str, ccd_running, renew_after: int = 3) -> None:
        self._running, self.renew_after = ccd_running, renew_after
        self._lock = threading.Lock()
        self.session = RenewableSession(cfg, endpoint)
        self._closed = False
        self._empty = 0

    def get(self, key: str, timeout_s: float) -> list[tuple[str, bytes]]:
        with self._lock:
            if self._closed:
                return []
            replies = self.session.bus.get(key, timeout_s)
            if replies or not self._running():
                self._empty = 0
                return replies
            self._empty += 1
            if self._empty >= self.renew_after:
                self.session.renew()
                self._empty = 0
            return replies

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self.session.close()


class Soak:
    """One soak run: its processes, its samples, its verdicts."""

    def __init__(self, cfg: ScenarioConfig, args, workdir: Path) -> None:
        self.cfg, self.args, self.workdir = cfg, args, workdir
        self.keys = Keys(cfg.network.prefix)
        self.grid = Grid.from_config(cfg.area)
        self.ep = free_endpoint()
        self.epoch = time.time()
        self.procs = Supervisor(stop_grace_s=cfg.ccd.worker_stop_grace_s + 3.0, kind="chaos process")
        self.rng = random.Random(args.seed + 1)  # goals and obstacle places; the faults use seed
        self.sensors = scenario_sensors(cfg)
        self.n_sensors = len(self.sensors)
        self.radius = cfg.robot.radius_m
        self.robot_ids = [f"r{i}" for i in range(args.robots)]
        self.lock = threading.Lock()
        self.events: list[tuple[float, str, str, object]] = []  # (t, kind, robot, payload)
        self.names: dict[str, str] = {}  # role -> current Supervisor child name
        self.gen: defaultdict[str, int] = defaultdict(int)
        self.node_down = [inv.Downtime() for _ in range(args.nodes)]
        self.node_sensors = [node_share(self.n_sensors, args.nodes, i) for i in range(args.nodes)]
        self.obstacles: dict[str, dict[str, Any]] = {}  # what is in the world now (contacts are checked against it)
        self.config_shapes = {o.id: o.shape.model_dump() for o in cfg.world.obstacles}
        self.removed: set[str] = set()
        self.exempt: set[tuple[str, str]] = set()  # (robot, wall) pairs: the wall appeared on the robot
        self.poses: dict[str, tuple[float, float]] = {}
        self.pose_t: dict[str, float] = {}
        self.stale = {r: inv.StaleWatch(cfg.robot.stale_plan_s, cfg.robot.max_speed_mps / cfg.robot.max_accel_mps2)
                      for r in self.robot_ids}
        self.last_plan_t: dict[str, float] = {}
        self.nopath_since: dict[str, float] = {}  # robots on no_path since then
        self.stuck_maps: list[str] = []  # maps saved when a robot had been on no_path for 10 s
        self.plan_log: list[tuple] = []  # (t, robot, reason, waypoints, detail) of every plan seen
        self.last_plan: dict[str, dict] = {}  # the latest plan message per robot (for the report)
        self.goal: dict[str, tuple[float, float]] = {}
        self.leg_start: dict[str, float] = {}
        self.leg_first_pose: dict[str, float] = {}  # the current leg's process is up from then
        self.arrivals: dict[str, list[float]] = defaultdict(list)
        self.legs_failed: list[dict] = []
        self.killed_robot: set[str] = set()
        self.violations: list[inv.Violation] = []
        self._last_v: dict[tuple[str, str], float] = {}
        self.n_samples: defaultdict[str, int] = defaultdict(int)
        self.status: dict | None = None
        self.status_t = 0.0
        self.status_lat: list[float] = []
        self.status_fail = 0
        self.maps: list[tuple[float, float, np.ndarray]] = []  # latest (t_req, t_reply, S) only
        self.proc_series: dict[str, list[tuple[float, int, float]]] = defaultdict(list)
        self.seen_pids: dict[int, str] = {}
        self.fault_log: list[dict[str, Any]] = []
        self.pending: list[dict[str, Any]] = []  # faults whose recovery is not yet seen
        self.stop = threading.Event()
        self.resend_at: list[float] = []
        # every robot's plans, on a session of their own (check_plan_feed); poses and world
        # events stay on the main session
        self.feed: RenewableSession | None = None
        self.ccd_back_at: float | None = None  # the CCD came back then, and no plan has been heard since
        res = cfg.area.resolution_m
        self.masks = inv.cone_masks(self.grid.x_m, self.grid.y_m, self.sensors.x_m, self.sensors.y_m,
                                    self.sensors.heading_rad, self.sensors.aperture_rad,
                                    self.sensors.max_range_m + cfg.sensor_model.delta_r_m, 2 * res)

    # ---- violations ---------------------------------------------------------------------------------
    def _flag(self, found: list[inv.Violation], subject: str = "") -> None:
        """Count a violation episode once per kind and subject per second (a robot inside an
        obstacle for 2 s is one event of 20 samples)."""
        for v in found:
            key = (v.kind, subject or v.detail)
            if v.t - self._last_v.get(key, -math.inf) > 1.0:
                self.violations.append(v)
                _say(f"VIOLATION {v.kind}: {v.detail}")
            self._last_v[key] = v.t

    # ---- processes ------------------------------------------------------------------------------------
    def _start(self, role: str, argv: list[str]) -> int:
        self.gen[role] += 1
        name = f"{role}#{self.gen[role]}"
        pid = self.procs.start(name, argv, log_path=self.workdir / f"{role}_{self.gen[role]}.log")
        self.names[role] = name
        self.seen_pids[pid] = _cmdline(pid) or " ".join(argv)
        return pid

    def _pid(self, role: str) -> int | None:
        name = self.names.get(role)
        if name is None or self.procs.returncode(name) is not None:
            return None
        return self.procs.pid(name)

    def start_ccd(self) -> None:
        py = sys.executable
        tiles = ["--tiles", self.args.tiles] if self.args.tiles else []
        self._start("ccd", [py, "-m", "ccd_server.cli", "run", "--config", self.args.config, "--listen", self.ep,
                            "--no-baselines", "--report-s", "5", "--log-level", "WARNING", *tiles])

    def start_node(self, i: int) -> None:
        self._start(f"node{i}", [sys.executable, "-m", "sensor_nodes.cli", "run", "--config", self.args.config,
                                 "--connect", self.ep, "--nodes", str(self.args.nodes), "--node-index", str(i),
                                 "--epoch", repr(self.epoch), "--log-level", "WARNING"])

    def start_leg(self, rid: str, start: tuple[float, float], goal: tuple[float, float]) -> None:
        self.goal[rid] = goal
        self.leg_start[rid] = time.time()
        self.leg_first_pose.pop(rid, None)
        self.stale[rid].on_leg_start(time.time())
        self._start(rid, [sys.executable, "-m", "robot_client.cli", "run", "--config", self.args.config,
                          "--robot-id", rid, "--connect", self.ep, "--start", f"{start[0]:.4f},{start[1]:.4f}",
                          "--goal", f"{goal[0]:.4f},{goal[1]:.4f}", "--duration", str(self.args.leg_timeout_s),
                          "--epoch", repr(self.epoch), "--log-level", "INFO",
                          "--trace", str(self.workdir / f"{rid}_{self.gen[rid] + 1}_trace.json")])

    # ---- world ----------------------------------------------------------------------------------------
    def _world_shapes(self, *, all_config: bool) -> list[dict]:
        shapes = dict(self.obstacles)
        if all_config:  # goals avoid the walls that may still appear
            shapes.update({k: v for k, v in self.config_shapes.items() if k not in self.removed})
        return list(shapes.values())

    def choose_goal(self, rid: str, start: tuple[float, float]) -> tuple[float, float]:
        free = inv.free_mask(self.grid.width_m, self.grid.height_m, 0.05, self._world_shapes(all_config=True),
                             self.radius + 0.12)
        others = [p for r, p in self.goal.items() if r != rid] + [p for r, p in self.poses.items() if r != rid]
        for _ in range(400):
            cell = self.rng.randrange(1, self.grid.n_cells + 1)
            g = self.grid.cell_center(cell)
            if math.dist(g, start) < 1.5 or any(math.dist(g, o) < 0.6 for o in others):
                continue
            if inv.reachable(free, 0.05, start, g):
                return g
        raise SoakFailed(f"{rid}: no reachable goal from {start}")

    def send_world(self, bus: Bus) -> None:
        """The whole world again (a restarted node knows only its config): the obstacles present
        as adds, the removed ones as removes."""
        for oid, shape in self.obstacles.items():
            bus.put(self.keys.world_commands, WorldCommand.model_validate(
                {"op": "add", "id": oid, "shape": shape}).to_bytes(), command=True)
        for oid in self.removed:
            bus.put(self.keys.world_commands, WorldCommand(op="remove", id=oid).to_bytes(), command=True)

    # ---- sampling (Zenoh threads push, the main loop handles) -----------------------------------------------
    def _on_pose(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.events.append((time.time(), "pose", self.keys.robot_of(key), Pose.from_bytes(payload)))

    def _on_path(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.events.append((time.time(), "path", self.keys.robot_of(key), PathMsg.from_bytes(payload)))

    def _on_world(self, key: str, payload: bytes) -> None:
        ev = WorldEvent.from_bytes(payload)
        with self.lock:
            if ev.op in ("appeared", "added") and ev.obstacle_id in self.config_shapes \
                    and ev.obstacle_id not in self.removed and ev.obstacle_id not in self.obstacles:
                shape = self.config_shapes[ev.obstacle_id]
                self.obstacles[ev.obstacle_id] = shape
                # the scenario's walls appear where they are, robots or not: a robot they appear
                # on is not judged against that wall until it is clear of it
                for rid, (x, y) in self.poses.items():
                    if inv.shape_distance_m(shape, x, y) < self.radius + 0.05:
                        self.exempt.add((rid, ev.obstacle_id))

    def poll_ccd(self, bus: CcdQuerier) -> None:
        """Thread: status every ``--status-s``, map every ``--map-s`` (each a blocking query)."""
        next_map = 0.0
        while not self.stop.is_set():
            t0 = time.time()
            replies = bus.get(self.keys.ccd_status, timeout_s=1.0)
            t1 = time.time()
            if replies:
                self.status = CcdStatus.model_validate_json(replies[0][1]).model_dump()
                self.status_t = t1
                self.status_lat.append(t1 - t0)
            elif self._pid("ccd") is not None:
                self.status_fail += 1
            if t1 >= next_map:
                next_map = t1 + self.args.map_s
                replies = bus.get(self.keys.ccd_map, timeout_s=self.cfg.ccd.query_reply_timeout_s)
                t2 = time.time()
                if replies:
                    with np.load(io.BytesIO(replies[0][1])) as z:
                        self._check_map(t1, t2, np.asarray(z["S"]), float(z["safe_threshold"]))
            self.stop.wait(max(0.0, self.args.status_s - (time.time() - t0)))

    def _check_map(self, t_req: float, t_reply: float, safe: np.ndarray, thr: float) -> None:
        grace = {"kill": self.args.kill_grace_s, "pause": self.cfg.network.lease_s + self.args.pause_grace_s}
        live = np.ones(self.n_sensors, dtype=bool)
        with self.lock:
            for i, down in enumerate(self.node_down):
                if down.certainly_dead(t_req, t_reply, grace):
                    live[self.node_sensors[i]] = False
            self.n_samples["map"] += 1
            self._flag(inv.unseen_safe(t_reply, safe, thr, self.masks, live), "map")
            self.maps = [(t_req, t_reply, safe)]
            stuck = [r for r, since in list(self.nopath_since.items()) if t_reply - since > 10.0]
        for rid in stuck:  # evidence: what the map said while a robot sat on no_path
            name = f"stuck_{rid}_{self.gen[rid]}.npz"
            if name not in self.stuck_maps:
                self.stuck_maps.append(name)
                np.savez_compressed(self.workdir / name, S=safe, pose=np.asarray(self.poses.get(rid, (np.nan, np.nan))),
                                    goal=np.asarray(self.goal.get(rid, (np.nan, np.nan))),
                                    others=np.asarray([p for r, p in self.poses.items() if r != rid]))
        self._obstacle_recovery(t_reply, safe, thr)

    def _obstacle_recovery(self, t: float, safe: np.ndarray, thr: float) -> None:
        for p in list(self.pending):
            if p["kind"] not in (FaultKind.ADD_OBSTACLE, FaultKind.REMOVE_OBSTACLE) or p.get("rect") is None:
                continue
            x0, y0, x1, y1 = p["rect"]
            xs, ys = self.grid.x_m, self.grid.y_m
            jj = np.nonzero((xs > x0) & (xs < x1))[0]
            ii = np.nonzero((ys > y0) & (ys < y1))[0]
            s = safe[np.ix_(ii, jj)]
            done = (s < thr).all() if p["kind"] == FaultKind.ADD_OBSTACLE else (s >= thr).mean() >= 0.5
            if done and t > p["t_end"]:
                self._recovered(p, t)

    def _recovered(self, p: dict, t: float) -> None:
        p["recovery_s"] = round(t - p["t_end"], 3)
        if p in self.pending:
            self.pending.remove(p)

    # ---- the main loop's steps ------------------------------------------------------------------------------
    def handle_events(self) -> None:
        with self.lock:
            batch, self.events = self.events, []
        for t, kind, rid, msg in inv.in_judging_order(batch):
            if kind == "path" and self.ccd_back_at is not None and t >= self.ccd_back_at:
                self._link_seen(t)  # any robot's plan: the watcher's link to the CCD is back
            if rid not in self.stale:
                continue
            if kind == "path":
                assert isinstance(msg, PathMsg)
                self.stale[rid].on_plan(t, bool(msg.waypoints))
                if len(self.plan_log) < 20000:
                    self.plan_log.append((round(t - getattr(self, "t_warm", t), 3), rid, str(msg.reason),
                                          len(msg.waypoints), msg.detail))
                self.last_plan[rid] = {"t": round(t - getattr(self, "t_warm", t), 2), "reason": str(msg.reason),
                                       "detail": msg.detail, "epoch": msg.ccd_epoch, "map_version": msg.map_version}
                if msg.waypoints:
                    self.last_plan_t[rid] = t
                    self.nopath_since.pop(rid, None)
                else:
                    self.nopath_since.setdefault(rid, t)
            else:
                assert isinstance(msg, Pose)
                self.n_samples["pose"] += 1
                self.poses[rid], self.pose_t[rid] = (msg.x, msg.y), t
                if t > self.leg_start.get(rid, 0.0):
                    self.leg_first_pose.setdefault(rid, t)
                self._flag(self.stale[rid].on_pose(rid, msg.stamp, msg.x, msg.y, t), rid)
                with self.lock:
                    for key in [e for e in self.exempt if e[0] == rid]:
                        if inv.shape_distance_m(self.obstacles.get(key[1], self.config_shapes[key[1]]),
                                                msg.x, msg.y) >= self.radius + 0.05:
                            self.exempt.discard(key)
                    obstacles = {o: sh for o, sh in self.obstacles.items() if (rid, o) not in self.exempt}
                self._flag(inv.obstacle_contacts(t, {rid: (msg.x, msg.y)}, obstacles, self.radius,
                                                 self.args.contact_tolerance_m), rid)

    def check_contacts(self, t: float) -> None:
        # a killed robot still stands where it stopped: its last pose stays in the check
        for v in inv.robot_contacts(t, dict(self.poses), self.radius, self.args.contact_tolerance_m):
            pair = v.detail.split(" are ")[0]
            a, b = pair.split(" and ")
            evidence = "; ".join(
                f"{r} {self.stale[r].speed_mps:.2f} m/s, goal {self.goal.get(r)}, process "
                f"{'up' if self._pid(r) else 'down'}, last plan {self.last_plan.get(r)}" for r in (a, b))
            self._flag([inv.Violation(v.kind, v.t, f"{v.detail} ({evidence})")], pair)

    def sample_procs(self, t: float) -> None:
        roots = {pid for pid in (self._pid(r) for r in list(self.names)) if pid is not None}
        kids = _children_of(roots)
        for pid in kids:
            if pid not in self.seen_pids:
                self.seen_pids[pid] = _cmdline(pid) or "?"
        role_of = {self._pid(r): r for r in self.names}
        for pid in roots | set(kids):
            s = _proc_sample(pid)
            if s is not None:
                name = role_of.get(pid) or f"{role_of.get(kids.get(pid), '?')}-child"
                self.proc_series[f"{name}:{pid}"].append((t, s[0], s[1]))

    def manage_robots(self, bus: Bus) -> None:
        for ev in self.procs.check():
            role = ev.name.split("#")[0]
            if role not in self.stale or self.names.get(role) != ev.name:
                continue
            now = time.time()
            if role in self.killed_robot:
                continue  # restarted by the fault's own end
            start = self.poses.get(role)
            if start is None:
                raise SoakFailed(f"{role} exited ({ev.returncode}) before its first pose; see its log")
            if ev.returncode == 0:
                self.arrivals[role].append(now)
            else:
                self.legs_failed.append({"robot": role, "t": round(now - self.t_warm, 2), "code": ev.returncode,
                                         "goal": self.goal.get(role)})
                _say(f"{role}: leg to {self.goal.get(role)} ended with status {ev.returncode} (not arrived)")
            self.start_leg(role, start, self.choose_goal(role, start))

    # ---- faults -----------------------------------------------------------------------------------------------
    def inject(self, f: Fault, bus: Bus) -> dict[str, Any]:
        now = time.time()
        rec: dict[str, Any] = {"kind": f.kind, "target": f.target, "t": round(now - self.t_warm, 2), "hold_s": f.hold_s,
               "t_end": now + f.hold_s, "recovery_s": None}
        if f.kind in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE):
            i = int(f.target)
            pid = self._pid(f"node{i}")
            if pid is None:
                rec["skipped"] = True
                return rec
            how = "kill" if f.kind == FaultKind.KILL_NODE else "pause"
            os.kill(pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
            with self.lock:
                self.node_down[i].down(now, how)
            rec["pid"] = pid
        elif f.kind in (FaultKind.KILL_CCD, FaultKind.PAUSE_CCD):
            pid = self._pid("ccd")
            if pid is None:
                rec["skipped"] = True
                return rec
            os.kill(pid, signal.SIGKILL if f.kind == FaultKind.KILL_CCD else signal.SIGSTOP)
            rec["pid"] = pid
        elif f.kind == FaultKind.KILL_WORKER:
            ccd = self._pid("ccd")
            workers = sorted(_children_of({ccd})) if ccd else []
            if not workers:
                rec["skipped"] = True
                return rec
            rec["pid"] = workers[int(f.target) % len(workers)]
            os.kill(rec["pid"], signal.SIGKILL)
        elif f.kind == FaultKind.KILL_ROBOT:
            rid = self.robot_ids[int(f.target)]
            pid = self._pid(rid)
            if pid is None:
                rec["skipped"] = True
                return rec
            self.killed_robot.add(rid)
            os.kill(pid, signal.SIGKILL)
            rec["pid"], rec["target"] = pid, rid
        elif f.kind == FaultKind.ADD_OBSTACLE:
            keep = list(self.poses.values()) + list(self.goal.values())
            for _ in range(20):
                rect = pick_obstacle(self.rng, width_m=self.grid.width_m, height_m=self.grid.height_m,
                                     keep_clear=keep, clear_m=self.args.obstacle_clear_m + self.radius)
                if rect is None:
                    break
                shape = {"type": "rect", "min": [rect[0], rect[1]], "max": [rect[2], rect[3]]}
                free = inv.free_mask(self.grid.width_m, self.grid.height_m, 0.05,
                                     self._world_shapes(all_config=True) + [shape], self.radius + 0.05)
                if all(inv.reachable(free, 0.05, self.poses[r], self.goal[r]) for r in self.poses if r in self.goal):
                    break
            else:
                rect = None
            if rect is None:
                rec["skipped"] = True
                return rec
            with self.lock:
                self.obstacles[f.target] = shape
            bus.put(self.keys.world_commands, WorldCommand.model_validate(
                {"op": "add", "id": f.target, "shape": shape}).to_bytes(), command=True)
            rec["rect"] = rect
        elif f.kind == FaultKind.REMOVE_OBSTACLE:
            with self.lock:
                gone = self.obstacles.pop(f.target, None)
                self.removed.add(f.target)
            if gone is None:
                rec["skipped"] = True
                return rec
            bus.put(self.keys.world_commands, WorldCommand(op="remove", id=f.target).to_bytes(), command=True)
            rec["rect"] = (*gone["min"], *gone["max"])
            self.pending = [p for p in self.pending  # an add not yet seen in the map stays unrecovered
                            if not (p["kind"] == FaultKind.ADD_OBSTACLE and p["target"] == f.target)]
        rec["robots_driving"] = [r for r in self.robot_ids if self._pid(r) is not None]
        return rec

    def restore(self, rec: dict[str, Any], bus: Bus) -> None:
        """The end of a held fault: restart or SIGCONT what it took down."""
        kind, now = rec["kind"], time.time()
        if kind in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE):
            i = int(rec["target"])
            if kind == FaultKind.KILL_NODE:
                self.start_node(i)
            else:
                os.kill(rec["pid"], signal.SIGCONT)
            with self.lock:
                self.node_down[i].up(now)
            self.resend_at.append(now + 3.0)  # the whole world again, once the node has linked
        elif kind in (FaultKind.KILL_CCD, FaultKind.PAUSE_CCD):
            if kind == FaultKind.KILL_CCD:
                self.start_ccd()
            else:
                os.kill(rec["pid"], signal.SIGCONT)
            self.ccd_back_at = time.time()
            for watch in self.stale.values():  # its links come back in any order (StaleWatch.ccd_back)
                watch.ccd_back(self.ccd_back_at)
        elif kind == FaultKind.KILL_ROBOT:
            rid = rec["target"]
            self.killed_robot.discard(rid)
            start = self.poses[rid]
            self.start_leg(rid, start, self.goal[rid])
        rec["t_end"] = now

    def _link_seen(self, t: float) -> None:
        self.ccd_back_at = None
        for watch in self.stale.values():
            watch.link_seen(t)

    def check_plan_feed(self, now: float) -> None:
        """A CCD back for ``--relink-timeout-s`` and not one plan heard from it: renew the plan
        feed's session. After a CCD pause longer than the lease every peer re-links to the CCD;
        once (CI, 2026-12-25) the harness's link never delivered a plan again while the robots'
        links did, and every robot drove and arrived on plans the harness never heard. Motion is
        judged only once the harness hears the CCD again or has renewed (``StaleWatch.link_seen``),
        so a CCD that truly says nothing is then judged as usual."""
        if self.ccd_back_at is None or now - self.ccd_back_at <= self.args.relink_timeout_s:
            return
        assert self.feed is not None
        self.feed.renew()
        _say(f"no plan heard {now - self.ccd_back_at:.1f} s after the CCD came back: plan feed session renewed")
        self._link_seen(time.time())

    def check_recovery(self, now: float) -> None:
        st = self.status
        full = bool(st and st["sensors_alive"] == self.n_sensors)
        for p in list(self.pending):
            if now < p["t_end"] or "restored" not in p:
                continue
            fresh = full and self.status_t > p["t_end"]
            kind = p["kind"]
            if kind in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE) and fresh:
                self._recovered(p, self.status_t)
            elif kind in (FaultKind.KILL_CCD, FaultKind.PAUSE_CCD) and fresh:
                if all(self.last_plan_t.get(r, 0) > p["t_end"] or self._pid(r) is None for r in p["robots_driving"]):
                    self._recovered(p, max([self.status_t] + [self.last_plan_t.get(r, 0) for r in p["robots_driving"]]))
            elif kind == FaultKind.KILL_WORKER and fresh and st is not None:
                if st["tiles"] and all(tile["alive"] for tile in st["tiles"]):
                    self._recovered(p, self.status_t)
            elif kind == FaultKind.KILL_ROBOT:
                # a plan to the dead robot's key may still come from the CCD: count only those
                # after the new process's first pose
                rid = p["target"]
                up = self.leg_first_pose.get(rid)
                if up is not None and self.last_plan_t.get(rid, 0) > max(up, p["t_end"]):
                    self._recovered(p, self.last_plan_t[rid])

    # ---- the run -----------------------------------------------------------------------------------------------
    def run(self) -> dict:
        args, cfg = self.args, self.cfg
        spec = ScheduleSpec(duration_s=args.duration_s, n_nodes=args.nodes, n_robots=args.robots,
                            tiled=bool(args.tiles), min_gap_s=args.min_gap_s, max_gap_s=args.max_gap_s,
                            quiet_tail_s=args.quiet_tail_s)
        faults = schedule(spec, args.seed)
        _say(f"{len(faults)} faults scheduled (seed {args.seed}); CCD on {self.ep}, {args.nodes} node processes, "
             f"{args.robots} robots{', tiles ' + args.tiles if args.tiles else ''}; logs in {self.workdir}")
        self.start_ccd()
        for i in range(args.nodes):
            self.start_node(i)
        with Bus.open(cfg.network, connect=[self.ep]) as bus:
            bus.subscribe(self.keys.robot_pose_all, self._on_pose)
            bus.subscribe(self.keys.world_events_all, self._on_world)
            self.feed = RenewableSession(cfg, self.ep, [(self.keys.robot_path_all, self._on_path)])
            try:
                self.querier = CcdQuerier(cfg, self.ep, lambda: self._pid("ccd") is not None)
                poller = threading.Thread(target=self.poll_ccd, args=(self.querier,), name="chaos-poll",
                                          daemon=True)
                poller.start()
                try:
                    return self._drive(bus, faults)
                finally:
                    self.stop.set()
                    poller.join(timeout=5.0)
                    self.querier.close()
                    poller.join(timeout=cfg.ccd.query_reply_timeout_s + 2)
            finally:
                self.feed.close()

    def _drive(self, bus: Bus, faults: list[Fault]) -> dict:
        args = self.args
        deadline = time.time() + args.warmup_timeout_s
        while not (self.status and self.status["sensors_alive"] == self.n_sensors
                   and self.status["readings_applied"] >= 2 * self.cfg.aggregation.window_readings * self.n_sensors):
            if time.time() > deadline:
                raise SoakFailed(f"map not warm within {args.warmup_timeout_s} s (last status {self.status})")
            time.sleep(0.2)
        starts: list[tuple[float, float]] = []
        free = inv.free_mask(self.grid.width_m, self.grid.height_m, 0.05, self._world_shapes(all_config=True),
                             self.radius + 0.12)
        while len(starts) < args.robots:
            p = self.grid.cell_center(self.rng.randrange(1, self.grid.n_cells + 1))
            r, c = min(free.shape[0] - 1, int(p[1] / 0.05)), min(free.shape[1] - 1, int(p[0] / 0.05))
            if free[r, c] and all(math.dist(p, q) >= 0.8 for q in starts):
                starts.append(p)
        for rid, p in zip(self.robot_ids, starts):
            self.poses[rid] = p
            self.start_leg(rid, p, self.choose_goal(rid, p))
        self.t_warm = t0 = time.time()
        _say(f"map warm; {args.robots} robots started; soak runs {args.duration_s:.0f} s")
        queue = list(faults)
        held: list[dict] = []
        next_proc, next_say = t0, t0 + 10
        while (now := time.time()) < t0 + args.duration_s:
            self.handle_events()
            self.check_contacts(now)
            self.manage_robots(bus)
            if queue and now >= t0 + queue[0].t_s:
                f = queue.pop(0)
                rec = self.inject(f, bus)
                rec["legs"] = {r: self.names.get(r) for r in self.robot_ids}
                self.fault_log.append(rec)
                if not rec.get("skipped"):
                    _say(f"fault {f.kind} on {rec['target']} (hold {f.hold_s:.1f} s)")
                    self.pending.append(rec)
                    if f.hold_s > 0:
                        held.append(rec)
                    else:
                        rec["restored"] = True
            for rec in [h for h in held if now >= h["t_end"]]:
                held.remove(rec)
                self.restore(rec, bus)
                rec["restored"] = True
            if self.resend_at and now >= self.resend_at[0]:
                self.resend_at.pop(0)
                self.send_world(bus)
            self.check_plan_feed(now)
            self.check_recovery(now)
            if now >= next_proc:
                self.sample_procs(now)
                next_proc = now + 1.0
            if now >= next_say:
                st = self.status or {}
                _say(f"t={now - t0:.0f}s faults {len(self.fault_log)}/{len(faults)}, violations "
                     f"{len(self.violations)}, arrivals {sum(len(v) for v in self.arrivals.values())}, "
                     f"map v{st.get('map_version')}, sensors {st.get('sensors_alive')}/{self.n_sensors}")
                next_say = now + 10
            time.sleep(0.1)
        return self._finish(bus, faults, t0)

    def _finish(self, bus: Bus, faults: list[Fault], t0: float) -> dict:
        args, now = self.args, time.time()
        self.stop.set()  # no more map checks: the nodes stop next, and their area goes unknown
        self.handle_events()
        done = [f for f in self.fault_log if not f.get("skipped")]
        last = max((f["t_end"] for f in done), default=t0)
        self._flag(inv.missing_arrivals(now, last, args.arrival_bound_s, self.robot_ids, self.arrivals))
        # accounting: stop the nodes, let the CCD drain, then its counters must add up
        for i in range(args.nodes):
            pid = self._pid(f"node{i}")
            if pid is not None:
                os.kill(pid, signal.SIGTERM)
        t_stop = time.time()
        while any(self._pid(f"node{i}") is not None for i in range(args.nodes)) and time.time() < t_stop + 10:
            time.sleep(0.1)
        final, prev = None, None
        while time.time() < t_stop + 15:
            replies = self.querier.get(self.keys.ccd_status, timeout_s=2.0)
            if replies:
                final = CcdStatus.model_validate_json(replies[0][1]).model_dump()
                if prev and final["readings_received"] == prev["readings_received"] and final["readings_pending"] == 0:
                    break
                prev = final
            time.sleep(0.5)
        if final is None:
            self._flag([inv.Violation("accounting", time.time(), "no final ccd/status")])
        else:
            self._flag(inv.accounting(time.time(), final))
        self.sample_procs(time.time())
        for name, series in self.proc_series.items():
            self._flag(inv.leaks(time.time(), name, series, args.leak_warmup_s, args.max_fd_growth,
                                 args.max_rss_growth_mb))
        self.stop.set()
        codes = self.procs.stop()
        time.sleep(1.0)
        alive = {pid: c for pid in self.seen_pids if (c := _cmdline(pid)) is not None}
        self._flag(inv.orphans(time.time(), self.seen_pids, alive))
        return self._report(faults, final, codes, t0)

    def _report(self, faults: list[Fault], final: dict | None, codes: dict, t0: float) -> dict:
        by_kind: dict[str, dict] = {}
        for kind in FaultKind:
            recs = [f for f in self.fault_log if f["kind"] == kind and not f.get("skipped")]
            if not recs and not any(f["kind"] == kind for f in self.fault_log):
                continue
            rec_s = [f["recovery_s"] for f in recs if f["recovery_s"] is not None]
            by_kind[str(kind)] = {"injected": len(recs), "skipped": sum(1 for f in self.fault_log if f["kind"] == kind
                                                                       and f.get("skipped")),
                                  "recovered": len(rec_s), **inv.percentiles(rec_s)}
        vk: dict[str, int] = defaultdict(int)
        for v in self.violations:
            vk[v.kind] += 1
        return {
            "config": self.args.config, "seed": self.args.seed, "duration_s": self.args.duration_s,
            "robots": self.args.robots, "nodes": self.args.nodes, "tiles": self.args.tiles,
            "faults": by_kind, "violations_by_kind": dict(vk), "violations": [v.__dict__ for v in self.violations[:200]],
            "arrivals": {r: len(self.arrivals.get(r, [])) for r in self.robot_ids}, "legs_failed": self.legs_failed,
            "last_plan": self.last_plan, "goals": self.goal, "last_poses": self.poses,
            "obstacles_at_end": self.obstacles, "plan_log": self.plan_log, "stuck_maps": self.stuck_maps,
            "robot_loop_stalls": {r: {"count": len(w.gaps_s), "max_s": round(max(w.gaps_s, default=0.0), 2)}
                                  for r, w in self.stale.items()},
            "status_latency": inv.percentiles(self.status_lat), "status_failures": self.status_fail,
            "samples": dict(self.n_samples), "final_status": final,
            "query_sessions_renewed": self.querier.session.renewed,
            "query_sessions_renewed_t": [round(t - t0, 2) for t in self.querier.session.renewed_at],
            "plan_feed_renewed": self.feed.renewed if self.feed is not None else 0,
            "plan_feed_renewed_t": [round(t - t0, 2) for t in self.feed.renewed_at] if self.feed is not None else [],
            "fault_log": [{k: (round(v - t0, 2) if k == "t_end" else v) for k, v in f.items() if k != "legs"}
                          for f in self.fault_log],
            "exit_codes": codes,
        }


def print_table(rep: dict) -> None:
    print("\nfault | injected | recovered | p50 s | p95 s | max s")
    print("--- | --- | --- | --- | --- | ---")
    for kind, row in rep["faults"].items():
        print(f"{kind} | {row['injected']} | {row['recovered']} | {row['p50']} | {row['p95']} | {row['max']}")
    print("\ninvariant | violations")
    print("--- | ---")
    for kind in ("obstacle_contact", "robot_contact", "moving_without_plan", "unseen_safe", "no_arrival",
                 "accounting", "fd_leak", "rss_leak", "orphan"):
        print(f"{kind} | {rep['violations_by_kind'].get(kind, 0)}")
    print(f"\narrivals: {rep['arrivals']} ({len(rep['legs_failed'])} legs ended without arriving)")
    print(f"robot loop stalls (no pose for > 0.3 s): {rep['robot_loop_stalls']}")
    sl = rep["status_latency"]
    print(f"ccd/status: p50 {sl['p50']} s, p95 {sl['p95']} s, max {sl['max']} s, "
          f"{rep['status_failures']} unanswered while the CCD ran; samples {rep['samples']}; "
          f"query session renewed {rep['query_sessions_renewed']} times (see CcdQuerier), plan feed "
          f"{rep['plan_feed_renewed']} times (see Soak.check_plan_feed)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m ccd_server.tools.chaos", description=describe(__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--config", default="configs/paper_dynamic.toml", help="the scenario")
    ap.add_argument("--duration-s", type=float, default=180.0, help="seconds of soak after the warm-up")
    ap.add_argument("--seed", type=int, default=1, help="seed of the fault schedule, goals and obstacles")
    ap.add_argument("--robots", type=int, default=3, help="robot clients (1-5)")
    ap.add_argument("--nodes", type=int, default=3, help="sensor-node processes")
    ap.add_argument("--tiles", default=None, metavar="COLSxROWS", help="run the CCD over tile workers")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="folder for the JSON report and logs")
    ap.add_argument("--min-gap-s", type=float, default=6.0, help="least time between faults")
    ap.add_argument("--max-gap-s", type=float, default=12.0, help="most time between faults")
    ap.add_argument("--quiet-tail-s", type=float, default=45.0, help="no fault in the last this many seconds")
    ap.add_argument("--arrival-bound-s", type=float, default=40.0,
                    help="every robot must arrive within this long after the last fault")
    ap.add_argument("--leg-timeout-s", type=float, default=90.0, help="a robot gives up a leg after this long")
    ap.add_argument("--warmup-timeout-s", type=float, default=120.0, help="the map may take this long to warm up")
    ap.add_argument("--status-s", type=float, default=0.5, help="ccd/status query period")
    ap.add_argument("--map-s", type=float, default=1.0, help="ccd/map query period")
    ap.add_argument("--relink-timeout-s", type=float, default=3.0,
                    help="a CCD back this long without a plan heard from it: renew the plan feed's session "
                         "(a restarted CCD's first plan came 1.3-1.9 s after its start)")
    ap.add_argument("--kill-grace-s", type=float, default=0.5,
                    help="a killed node's area may stay safe this long (its token goes at once)")
    ap.add_argument("--pause-grace-s", type=float, default=0.5,
                    help="a paused node's area may stay safe network.lease_s plus this long")
    ap.add_argument("--obstacle-clear-m", type=float, default=0.6,
                    help="an added obstacle keeps this far from every robot and goal (beyond the radius)")
    ap.add_argument("--contact-tolerance-m", type=float, default=0.0, help="overlap allowed in the contact checks")
    ap.add_argument("--leak-warmup-s", type=float, default=30.0, help="a process's fds and RSS are judged from then")
    ap.add_argument("--max-fd-growth", type=int, default=32, help="open fds a process may gain after its warm-up")
    ap.add_argument("--max-rss-growth-mb", type=float, default=64.0, help="RSS a process may gain after its warm-up")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("WARNING")
    with exit_on_config_error():
        if not 1 <= args.robots <= 5:
            raise ConfigError(f"--robots {args.robots}: give 1 to 5")
        if args.nodes < 1 or args.duration_s <= 0 or args.min_gap_s <= 0 or args.max_gap_s < args.min_gap_s:
            raise ConfigError("--nodes must be >= 1, --duration-s > 0, 0 < --min-gap-s <= --max-gap-s")
        cfg = load_config(args.config)
        if args.nodes > len(scenario_sensors(cfg)):
            raise ConfigError(f"--nodes {args.nodes}: the scenario has only {len(scenario_sensors(cfg))} sensors")
    out = Path(args.out)
    workdir = out / f"logs_seed{args.seed}"
    if workdir.is_dir():  # this seed's previous run: its traces must not mix with this one's
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    soak = Soak(cfg, args, workdir)
    try:
        rep = soak.run()
    except SoakFailed as err:
        soak.procs.stop()
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        soak.procs.stop()
    print_table(rep)
    if soak.maps:  # the last map's safe set, for the evidence of any violation
        np.savez_compressed(out / f"last_map_seed{args.seed}.npz", S=soak.maps[-1][2])
    path = out / f"chaos_seed{args.seed}.json"
    path.write_text(json.dumps(rep, indent=1, default=str))
    _say(f"report in {path}")
    return 0 if not rep["violations_by_kind"] else 1


if __name__ == "__main__":
    sys.exit(main())
