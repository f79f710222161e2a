"""The local-only navigation source: the paper's baseline robot, blind to the CCD.

It keeps its own copy of the simulated world (``wsn_common.world.World``: the scenario's
obstacles and timeline, plus the world commands it hears on ``{prefix}/world/obstacles``) and
senses it with ``LocalNavigator``'s short-range ranger. It replans when what it knows grew (or
it has no plan yet) and otherwise re-confirms its plan, which never goes stale.

World commands arrive on a transport thread and are only queued there (their own inbox); the
drive loop's thread applies them before sensing, so the world is touched by one thread.
"""

from __future__ import annotations

import logging
import queue
from dataclasses import dataclass

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.geometry import Grid
from wsn_common.io.transport import Transport
from wsn_common.protocol import Keys, PlanReason, WorldCommand
from wsn_common.world import World

from robot_client.follower import PlanFollower
from robot_client.kinematics import RobotState
from robot_client.local_nav import LocalNavigator
from robot_client.navigation import ConfirmPlan, NewPlan, PlanUpdate

log = logging.getLogger("robot_client")


@dataclass(frozen=True)
class WorldCommandReceived:
    """A ``protocol.WorldCommand`` payload, still undecoded."""

    payload: bytes


class LocalOnlyNavigation:
    """Plan towards ``goal_xy`` (metres) from the robot's own sensing of its simulated world.

    ``epoch`` is the UNIX time of scenario t=0 (the world's timeline runs from it).
    """

    mode = "local_only"

    def __init__(self, cfg: ScenarioConfig, bus: Transport, robot_id: str,
                 goal_xy: tuple[float, float], *, epoch: float) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.robot_id = robot_id
        self.epoch = epoch
        self.grid = Grid.from_config(cfg.area)
        self.world = World(cfg.world, self.grid)
        self.navigator = LocalNavigator(cfg, self.grid, goal_xy)
        self._truth: np.ndarray | None = None  # the world's obstacle raster, redrawn on events
        self._inbox: queue.SimpleQueue[WorldCommandReceived] = queue.SimpleQueue()
        self.commands_applied = 0

    def start(self) -> None:
        self.bus.subscribe(self.keys.world_commands, lambda key, p: self._inbox.put(WorldCommandReceived(p)))

    def _apply_world_commands(self) -> None:
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return
            try:
                cmd = WorldCommand.from_bytes(item.payload)
            except MessageError as err:
                log.warning("%s: ignored malformed message: %s", self.robot_id, err)
                continue
            if cmd.op == "add":
                self.world.add(cmd.id, cmd.shape)
            else:
                self.world.remove(cmd.id)
            self.commands_applied += 1

    def plans(self, now: float, state: RobotState, follower: PlanFollower) -> list[PlanUpdate]:
        self._apply_world_commands()
        w = self.world
        w.set_robot(self.robot_id, state.x, state.y, self.cfg.robot.radius_m)
        events = w.advance(now - self.epoch)
        if events or self._truth is None:
            self._truth = w.rasterize()
        grew = self.navigator.sense(state.x, state.y, self._truth)
        if grew or follower.plan_id is None:
            waypoints = self.navigator.replan(state.x, state.y)
            reason = PlanReason.LOCAL_REPLAN if len(waypoints) else PlanReason.NO_PATH
            return [NewPlan((follower.plan_id or 0) + 1, waypoints, reason)]
        return [ConfirmPlan()]  # its own plans never go stale

    def after_plans(self, now: float, follower: PlanFollower) -> None:
        pass  # nobody to ask


__all__ = ["LocalOnlyNavigation", "WorldCommandReceived"]
