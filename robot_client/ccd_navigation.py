"""The CCD-following navigation source: send the goal, take the CCD's plans.

Plans arrive on a transport thread (``{prefix}/robots/{id}/path``) and are only queued there,
undecoded; the drive loop's thread decodes them, so a malformed message is logged and dropped
without touching the loop. The goal is re-sent every ``robot.goal_resend_s`` until a first plan
arrives, so the start order of CCD and robot does not matter.
"""

from __future__ import annotations

import logging
import queue
from dataclasses import dataclass

from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.io.transport import Publisher, Transport
from wsn_common.protocol import Goal, Keys, PathMsg

from robot_client.follower import PlanFollower
from robot_client.kinematics import RobotState
from robot_client.navigation import NewPlan, PlanUpdate

log = logging.getLogger("robot_client")


@dataclass(frozen=True)
class PathReceived:
    """A ``protocol.PathMsg`` payload from the CCD, still undecoded."""

    payload: bytes


class CcdNavigation:
    """Follow the CCD's plans for ``robot_id`` towards ``goal``."""

    mode = "global"

    def __init__(self, cfg: ScenarioConfig, bus: Transport, robot_id: str, goal: Goal) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.robot_id = robot_id
        self.goal = goal
        self._inbox: queue.SimpleQueue[PathReceived] = queue.SimpleQueue()
        self._goal_pub: Publisher | None = None
        self._last_goal_s = -1e18  # time.time() of the last goal sent
        self.goals_sent = 0

    def start(self) -> None:
        k = self.keys
        self.bus.subscribe(k.robot_path(self.robot_id), lambda key, p: self._inbox.put(PathReceived(p)))
        self._goal_pub = self.bus.publisher(k.robot_goal(self.robot_id), command=True, json_payload=True)

    def plans(self, now: float, state: RobotState, follower: PlanFollower) -> list[PlanUpdate]:
        updates: list[PlanUpdate] = []
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return updates
            try:
                msg = PathMsg.from_bytes(item.payload)
            except MessageError as err:
                log.warning("%s: ignored malformed message: %s", self.robot_id, err)
                continue
            updates.append(NewPlan(msg.plan_id, msg.waypoints, msg.reason))

    def after_plans(self, now: float, follower: PlanFollower) -> None:
        if follower.plan_id is None and now - self._last_goal_s >= self.cfg.robot.goal_resend_s:
            if self._goal_pub is None:
                raise RuntimeError(f"{self.robot_id}: step before start()")
            self._goal_pub.put(self.goal.to_bytes())
            self._last_goal_s = now
            self.goals_sent += 1


__all__ = ["CcdNavigation", "PathReceived"]
