"""The robot-client process: drive a simulated robot along the CCD's plans over Zenoh.

A fixed-rate loop (``robot.pose_rate_hz``) steps the kinematics toward the follower's command
and publishes the pose. Plans arrive on a Zenoh thread and are queued; the loop hands them to
``PlanFollower``. The goal is re-sent until a first plan arrives, so the start order of CCD and
robot does not matter. In ``local_only`` mode the robot ignores the CCD and plans with
``LocalNavigator`` from its own short-range sensing of the simulated world.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from wsn_common.io.zenoh_bus import Bus
from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.geometry import Grid
from wsn_common.protocol import Goal, Keys, PathMsg, Pose, WorldCommand

from robot_client.follower import FollowerStatus, PlanFollower
from robot_client.kinematics import RobotState, step

log = logging.getLogger("robot_client")

GOAL_RESEND_S = 0.5


@dataclass
class RunResult:
    robot_id: str
    mode: str
    arrived: bool = False
    status: str = "idle"
    time_to_goal_s: float | None = None
    distance_m: float = 0.0
    start_t: float = 0.0
    trajectory: list = field(default_factory=list)   # [t, x, y, cell]
    plans: list = field(default_factory=list)        # [t, plan_id, reason, n_waypoints, x, y, cell]
    cells_visited: list = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self))


class RobotClient:
    def __init__(self, cfg: ScenarioConfig, bus: Bus, robot_id: str, goal: Goal,
                 start_xy: tuple[float, float], *, local_only: bool = False, epoch: float | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.robot_id = robot_id
        self.goal = goal
        self.grid = Grid.from_config(cfg.area)
        self.state = RobotState.at_rest(*start_xy)
        self.follower = PlanFollower(cfg.robot)
        self.local_only = local_only
        self.epoch = time.time() if epoch is None else epoch
        self._plans: queue.SimpleQueue = queue.SimpleQueue()
        self.result = RunResult(robot_id, "local_only" if local_only else "global")
        self._local = None
        self._world = None
        self._truth = None

    def _goal_xy(self) -> tuple[float, float]:
        if self.goal.cell is not None:
            return self.grid.cell_center(self.goal.cell)
        return (float(self.goal.x), float(self.goal.y))

    def start(self) -> None:
        k = self.keys
        self._pose_pub = self.bus.publisher(k.robot_pose(self.robot_id), command=True, json_payload=True)
        if self.local_only:
            from wsn_common.world import World

            from robot_client.local_nav import LocalNavigator

            self._world = World(self.cfg.world, self.grid)
            self._local = LocalNavigator(self.cfg, self.grid, self._goal_xy())
            self.bus.subscribe(k.world_commands, lambda key, p: self._plans.put(("cmd", p)))
        else:
            self.bus.subscribe(k.robot_path(self.robot_id), lambda key, p: self._plans.put(("path", p)))
            self._goal_pub = self.bus.publisher(k.robot_goal(self.robot_id), command=True, json_payload=True)

    # ---- one step ----------------------------------------------------------------------------
    def _take_messages(self, now: float) -> None:
        while True:
            try:
                kind, payload = self._plans.get_nowait()
            except queue.Empty:
                return
            try:
                if kind == "path":
                    msg = PathMsg.from_bytes(payload)
                    if self.follower.on_plan(msg.plan_id, msg.waypoints, msg.reason, now):
                        self._record_plan(now, msg.plan_id, msg.reason, len(msg.waypoints))
                else:
                    cmd = WorldCommand.from_bytes(payload)
                    if cmd.op == "add":
                        self._world.add(cmd.id, cmd.shape)
                    else:
                        self._world.remove(cmd.id)
            except MessageError as err:
                log.warning("%s: ignored malformed message: %s", self.robot_id, err)

    def _record_plan(self, now: float, plan_id: int, reason: str, n: int) -> None:
        cell = self.grid.cell_at(*np.clip([self.state.x, self.state.y], 0, [self.grid.width_m, self.grid.height_m]))
        self.result.plans.append([now - self.result.start_t, plan_id, reason, n,
                                  round(self.state.x, 4), round(self.state.y, 4), int(cell)])
        log.info("%s: plan %d (%s, %d waypoints) at cell %d", self.robot_id, plan_id, reason, n, cell)

    def _local_step(self, now: float) -> None:
        w = self._world
        w.set_robot(self.robot_id, self.state.x, self.state.y, self.cfg.robot.radius_m)
        events = w.advance(now - self.epoch)
        if events or self._truth is None:
            self._truth = w.rasterize()
        grew = self._local.sense(self.state.x, self.state.y, self._truth)
        if grew or self.follower.plan_id is None:
            wps = self._local.replan(self.state.x, self.state.y)
            pid = (self.follower.plan_id or 0) + 1
            reason = "local_replan" if wps else "no_path"
            self.follower.on_plan(pid, wps, reason, now)
            self._record_plan(now, pid, reason, len(wps))
        elif self.follower.plan_id is not None:
            # its own plans never go stale: re-confirm the current one
            self.follower.on_plan(self.follower.plan_id, self.follower.waypoints, "refresh", now)

    def run(self, stop: threading.Event, *, duration_s: float | None = None,
            stop_on_arrival: bool = True) -> RunResult:
        dt = 1.0 / self.cfg.robot.pose_rate_hz
        res = self.result
        res.start_t = t0 = time.time()
        next_t = time.monotonic()
        last_goal = -1e18
        last_cell = None
        while not stop.is_set():
            now = time.time()
            self._take_messages(now)
            if self.local_only:
                self._local_step(now)
            elif self.follower.plan_id is None and now - last_goal >= GOAL_RESEND_S:
                self._goal_pub.put(self.goal.to_bytes())
                last_goal = now
            vx, vy = self.follower.command(self.state, now)
            self.state = step(self.state, (vx, vy), dt, self.cfg.robot)
            x = float(np.clip(self.state.x, 0, self.grid.width_m))
            y = float(np.clip(self.state.y, 0, self.grid.height_m))
            self._pose_pub.put(Pose(x=x, y=y, theta=self.state.theta, stamp=now).to_bytes())
            cell = int(self.grid.cell_at(x, y))
            res.trajectory.append([round(now - t0, 3), round(x, 4), round(y, 4), cell])
            if cell != last_cell:
                res.cells_visited.append(cell)
                last_cell = cell
            res.status = str(self.follower.status)
            if self.follower.status == FollowerStatus.ARRIVED and not res.arrived:
                res.arrived = True
                res.time_to_goal_s = now - t0
                log.info("%s: arrived at cell %d after %.2f s, %.2f m", self.robot_id, cell,
                         res.time_to_goal_s, self.follower.distance_travelled)
                if stop_on_arrival:
                    break
            if duration_s is not None and now - t0 >= duration_s:
                log.warning("%s: time limit %.1f s reached (status %s)", self.robot_id, duration_s, res.status)
                break
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()
        res.distance_m = float(self.follower.distance_travelled)
        return res
