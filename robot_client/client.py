"""The robot-client process: drive a simulated robot along the plans of a navigation source.

One drive loop at ``robot.pose_rate_hz`` (``RobotClient.run``): each step it takes the plan
updates of its navigation source and hands them to ``PlanFollower``, steps the kinematics toward
the follower's command, publishes the pose, records the trajectory and stops on arrival. The
plans come from the CCD (``CcdNavigation``, the default) or, with ``local_only``, from the
robot's own short-range sensing of a simulated world (``LocalOnlyNavigation``, the paper's
baseline). The sources queue what the transport delivers and decode it on the loop's thread.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.geometry import Grid
from wsn_common.io.transport import Publisher, Transport
from wsn_common.protocol import Goal, Keys, PlanReason, Pose

from robot_client.ccd_navigation import CcdNavigation
from robot_client.follower import FollowerStatus, PlanFollower
from robot_client.kinematics import RobotState, step
from robot_client.local_only import LocalOnlyNavigation
from robot_client.navigation import ConfirmPlan, NavigationSource, NewPlan, PlanUpdate

log = logging.getLogger("robot_client")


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
    """One simulated robot from ``start_xy`` (metres) to ``goal``.

    ``local_only`` picks the navigation source (see the module docstring); ``navigation``
    replaces it (any ``NavigationSource``). ``epoch`` is the UNIX time of scenario t=0
    (default: now).
    """

    def __init__(self, cfg: ScenarioConfig, bus: Transport, robot_id: str, goal: Goal,
                 start_xy: tuple[float, float], *, local_only: bool = False,
                 epoch: float | None = None, navigation: NavigationSource | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.robot_id = robot_id
        self.goal = goal
        self.grid = Grid.from_config(cfg.area)
        self.state = RobotState.at_rest(*start_xy)
        self.follower = PlanFollower(cfg.robot)
        self.epoch = time.time() if epoch is None else epoch
        if navigation is None:
            navigation = (LocalOnlyNavigation(cfg, bus, robot_id, self._goal_xy(), epoch=self.epoch)
                          if local_only else CcdNavigation(cfg, bus, robot_id, goal))
        self.navigation: NavigationSource = navigation
        self.result = RunResult(robot_id, navigation.mode)
        self._pose_pub: Publisher | None = None

    def _goal_xy(self) -> tuple[float, float]:
        if self.goal.cell is not None:
            return self.grid.cell_center(self.goal.cell)
        assert self.goal.x is not None and self.goal.y is not None  # Goal: a cell, or x and y
        return (float(self.goal.x), float(self.goal.y))

    def start(self) -> None:
        self._pose_pub = self.bus.publisher(self.keys.robot_pose(self.robot_id), command=True,
                                            json_payload=True)
        self.navigation.start()

    # ---- plans ---------------------------------------------------------------------------------
    def _take(self, update: PlanUpdate, now: float) -> None:
        match update:
            case NewPlan(plan_id, waypoints, reason, ccd_epoch):
                if self.follower.on_plan(plan_id, waypoints, reason, now, ccd_epoch):
                    self._record_plan(now, plan_id, reason, len(waypoints))
            case ConfirmPlan():
                if self.follower.plan_id is not None:
                    self.follower.on_plan(self.follower.plan_id, self.follower.waypoints,
                                          PlanReason.REFRESH, now, self.follower.ccd_epoch)

    def _record_plan(self, now: float, plan_id: int, reason: PlanReason, n: int) -> None:
        cell = self.grid.cell_at(*np.clip([self.state.x, self.state.y], 0, [self.grid.width_m, self.grid.height_m]))
        self.result.plans.append([now - self.result.start_t, plan_id, str(reason), n,
                                  round(self.state.x, 4), round(self.state.y, 4), int(cell)])
        log.info("%s: plan %d (%s, %d waypoints) at cell %d", self.robot_id, plan_id, reason, n, cell)

    # ---- the drive loop ------------------------------------------------------------------------
    def run(self, stop: threading.Event, *, duration_s: float | None = None,
            stop_on_arrival: bool = True) -> RunResult:
        if self._pose_pub is None:
            raise RuntimeError(f"{self.robot_id}: run() before start()")
        dt = 1.0 / self.cfg.robot.pose_rate_hz
        res = self.result
        res.start_t = t0 = time.time()
        next_t = time.monotonic()
        last_cell = None
        while not stop.is_set():
            now = time.time()
            for update in self.navigation.plans(now, self.state, self.follower):
                try:
                    self._take(update, now)
                except MessageError as err:  # waypoints that are not a finite (n, 2) array
                    log.warning("%s: ignored malformed message: %s", self.robot_id, err)
            self.navigation.after_plans(now, self.follower)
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


__all__ = ["RobotClient", "RunResult"]
