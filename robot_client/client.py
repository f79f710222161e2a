"""The robot-client process: drive a simulated robot along the plans of a navigation source.

The robot talks to the CCD through a ``robot_client.api.RobotLink`` (the API any robot can
use): ``start`` joins with ``robot.radius_m`` and ``robot.max_speed_mps``, ``leave`` leaves
(the CLI calls it however the run ends). One drive loop at ``robot.pose_rate_hz``
(``RobotClient.run``): each step it takes the plan updates of its navigation source and hands
them to ``PlanFollower``, checks the follower's command against the other robots
(``robot_client.keep_clear``: it brakes this step while its next ``fleet.guard_lookahead_m``
would bring it too close to another robot's disc), steps the kinematics, publishes the pose
through the link, records the trajectory and stops on arrival. The plans come from the CCD
(``CcdNavigation`` over the link, the default) or, with ``local_only``, from the robot's own
short-range sensing of a simulated world (``LocalOnlyNavigation``, the paper's baseline). The
sources queue what the transport delivers and decode it on the loop's thread.

A ``no_path`` plan stops the robot where it is and it waits for a newer plan (the CCD
re-examines every ``no_path``), until its time limit; a plan that is not ``final`` (``wait``,
``yield``) ends at a point to hold at (``holding``); a ``cancelled`` one stops it. Only the
end of a ``final`` plan is an arrival.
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
from wsn_common.io.transport import Transport
from wsn_common.protocol import Goal, PlanReason

from robot_client.api import RobotLink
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
    ended: str = ""                                   # arrived, time_limit or stopped
    keep_clear_stops: int = 0                         # times it braked to keep clear of a robot
    trajectory: list = field(default_factory=list)   # [t, x, y, cell]
    plans: list = field(default_factory=list)        # [t, plan_id, reason, n_waypoints, x, y, cell]
    cells_visited: list = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self))


class RobotClient:
    """One simulated robot from ``start_xy`` (metres) to ``goal``.

    ``local_only`` picks the navigation source (see the module docstring); ``navigation``
    replaces it (any ``NavigationSource``). ``epoch`` is the UNIX time of scenario t=0
    (default: now). ``link``: the robot's link to the CCD (default: one over ``bus``, joining
    with ``robot.radius_m`` and ``robot.max_speed_mps``).
    """

    def __init__(self, cfg: ScenarioConfig, bus: Transport, robot_id: str, goal: Goal,
                 start_xy: tuple[float, float], *, local_only: bool = False,
                 epoch: float | None = None, navigation: NavigationSource | None = None,
                 link: RobotLink | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.robot_id = robot_id
        self.goal = goal
        self.grid = Grid.from_config(cfg.area)
        self.state = RobotState.at_rest(*start_xy)
        self.follower = PlanFollower(cfg.robot)
        self.epoch = time.time() if epoch is None else epoch
        self.link = link if link is not None else RobotLink(
            bus, robot_id=robot_id, radius_m=cfg.robot.radius_m, max_speed_mps=cfg.robot.max_speed_mps,
            cfg=cfg)
        if navigation is None:
            navigation = (LocalOnlyNavigation(cfg, bus, robot_id, self._goal_xy(), epoch=self.epoch)
                          if local_only else CcdNavigation(self.link, goal))
        self.navigation: NavigationSource = navigation
        # the CCD source ticks the link itself (its plans come out of the tick); else the loop does
        self._loop_ticks_link = not (isinstance(navigation, CcdNavigation) and navigation.link is self.link)
        self._keeping_clear = False
        self.result = RunResult(robot_id, navigation.mode)
        self._started = False

    def _goal_xy(self) -> tuple[float, float]:
        if self.goal.cell is not None:
            return self.grid.cell_center(self.goal.cell)
        assert self.goal.x is not None and self.goal.y is not None  # Goal: a cell, or x and y
        return (float(self.goal.x), float(self.goal.y))

    def start(self) -> None:
        """Join (the description, then the liveliness token), then start the navigation."""
        self.link.join()
        self.navigation.start()
        self._started = True

    def leave(self, reason: str | None = None) -> None:
        """Leave the fleet (``RobotLeave``, the token undeclared); the loop publishes no pose after."""
        self.link.leave(reason)

    # ---- plans ---------------------------------------------------------------------------------
    def _take(self, update: PlanUpdate, now: float) -> None:
        match update:
            case NewPlan(plan_id=plan_id, waypoints=waypoints, reason=reason, ccd_epoch=ccd_epoch,
                         detail=detail, final=final, heard_s=heard_s):
                sent = now if heard_s is None else min(heard_s, now)
                if self.follower.on_plan(plan_id, waypoints, reason, sent, ccd_epoch, final=final):
                    self._record_plan(now, plan_id, reason, len(waypoints))
                    self._explain(reason, detail, final, len(waypoints))
            case ConfirmPlan(heard_s=heard_s):
                if self.follower.plan_id is not None:
                    self.follower.on_plan(self.follower.plan_id, self.follower.waypoints,
                                          PlanReason.REFRESH, now if heard_s is None else heard_s,
                                          self.follower.ccd_epoch)

    def _explain(self, reason: PlanReason, detail: str | None, final: bool, n: int) -> None:
        """A log line for the plans that stop or hold the robot: it waits, it does not give up."""
        if reason == PlanReason.CANCELLED:
            log.warning("%s: the goal was cancelled: stopped", self.robot_id)
        elif n == 0:
            log.warning("%s: no path (%s): stopped, waiting for a newer plan", self.robot_id, detail)
        elif not final:
            log.info("%s: %s: driving to a point to hold at (%s)", self.robot_id, reason, detail)

    def _record_plan(self, now: float, plan_id: int, reason: PlanReason, n: int) -> None:
        cell = self.grid.cell_at(*np.clip([self.state.x, self.state.y], 0, [self.grid.width_m, self.grid.height_m]))
        self.result.plans.append([now - self.result.start_t, plan_id, str(reason), n,
                                  round(self.state.x, 4), round(self.state.y, 4), int(cell)])
        log.info("%s: plan %d (%s, %d waypoints) at cell %d", self.robot_id, plan_id, reason, n, cell)

    # ---- the drive loop ------------------------------------------------------------------------
    def _keep_clear(self, command: tuple[float, float], now: float) -> tuple[float, float]:
        """``command``, or a stop while the motion ahead comes too close to another robot."""
        if command == (0.0, 0.0):
            self._keeping_clear = False
            return command
        blocker = self.link.keep_clear(self.state.x, self.state.y, self.follower.waypoints,
                                       self.follower.next_index, now)
        if blocker is None:
            if self._keeping_clear:
                log.info("%s: clear again: driving on", self.robot_id)
            self._keeping_clear = False
            return command
        if not self._keeping_clear:
            self.result.keep_clear_stops += 1
            log.info("%s: keeping clear of %s at (%.3f, %.3f): stopped", self.robot_id,
                     blocker.robot_id, blocker.x, blocker.y)
        self._keeping_clear = True
        return (0.0, 0.0)

    def run(self, stop: threading.Event, *, duration_s: float | None = None,
            stop_on_arrival: bool = True) -> RunResult:
        if not self._started:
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
            if self._loop_ticks_link:
                self.link.tick(now)
            command = self._keep_clear(self.follower.command(self.state, now), now)
            self.state = step(self.state, command, dt, self.cfg.robot)
            x = float(np.clip(self.state.x, 0, self.grid.width_m))
            y = float(np.clip(self.state.y, 0, self.grid.height_m))
            self.link.publish_pose(x, y, self.state.theta, now)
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
                    res.ended = "arrived"
                    break
            if duration_s is not None and now - t0 >= duration_s:
                log.warning("%s: time limit %.1f s reached (status %s)", self.robot_id, duration_s, res.status)
                res.ended = "time_limit"
                break
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()
        res.ended = res.ended or "stopped"
        res.distance_m = float(self.follower.distance_travelled)
        return res


__all__ = ["RobotClient", "RunResult"]
