"""The CCD-following navigation source: send the goal, take the CCD's plans.

Plans arrive on a transport thread (``{prefix}/robots/{id}/path``) and are only queued there,
undecoded, with the CCD liveliness tokens (``{prefix}/ccd/alive/{epoch}``); the drive loop's
thread decodes them, so a malformed message is logged and dropped without touching the loop.

Re-establishing itself (docs/PROTOCOL.md §7, "Recovery"): the robot tells the CCD its goal
again, at most every ``robot.goal_resend_s``, whenever the CCD may not know it:

- while it follows no live CCD (before the first plan, and after the followed token went: a
  restarted CCD is a new epoch that knows no goal), and at once when a CCD token appears then;
- while its current plan is stale (nothing of it heard for ``robot.stale_plan_s``, also a
  ``no_path`` or an arrived plan): the CCD it follows was paused, overloaded, or forgot the
  robot (``ccd.robot_timeout_s``), so a stopped robot never waits on a CCD that knows nothing
  of it.

So the start order of CCD and robot does not matter, and a new CCD learns every robot's goal
from the robots themselves (their poses never stopped) within one resend period of its token.

Which CCD (``CcdFollowing``, pure): a plan is taken only when its ``ccd_epoch`` names a live
token. The robot follows the epoch of the first such plan and ignores every other epoch while
that token lives; when it goes, the next live CCD's plans are followed. A plan with no epoch,
or a foreign one (e.g. ``plan_id`` 2**53 from a peer that holds no token), changes nothing.
Without authentication a peer can still declare a token of its own before the real CCD does,
or reuse the real epoch: that is what ``--secure`` (docs/PROTOCOL.md, "Security") is for.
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


@dataclass(frozen=True)
class CcdToken:
    """A CCD liveliness token (``{prefix}/ccd/alive/{epoch}``) appeared or went away."""

    key: str
    alive: bool


class CcdFollowing:
    """Which CCD's plans a robot takes (pure): see the module docstring."""

    def __init__(self) -> None:
        self.live: set[str] = set()
        self.followed: str | None = None
        self.ignored = 0  # plans of no live or of another CCD

    def token(self, epoch: str, alive: bool) -> bool:
        """A token change; True when the followed CCD just went away."""
        if alive:
            self.live.add(epoch)
            return False
        self.live.discard(epoch)
        if epoch == self.followed:
            self.followed = None
            return True
        return False

    def accepts(self, epoch: str | None) -> bool:
        """Whether a plan of ``epoch`` is to be followed (following its CCD if none is yet)."""
        if epoch is None or epoch not in self.live or self.followed not in (None, epoch):
            self.ignored += 1
            return False
        self.followed = epoch
        return True


class CcdNavigation:
    """Follow the CCD's plans for ``robot_id`` towards ``goal``."""

    mode = "global"

    def __init__(self, cfg: ScenarioConfig, bus: Transport, robot_id: str, goal: Goal) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.robot_id = robot_id
        self.goal = goal
        self.following = CcdFollowing()
        self._inbox: queue.SimpleQueue[PathReceived | CcdToken] = queue.SimpleQueue()
        self._goal_pub: Publisher | None = None
        self._last_goal_s = -1e18  # time.time() of the last goal sent
        self.goals_sent = 0
        self.goal_resends: dict[str, int] = {}  # goals sent by goal_wanted() reason

    def start(self) -> None:
        k = self.keys
        self.bus.liveliness_subscribe(k.ccd_alive_all, lambda key, alive: self._inbox.put(CcdToken(key, alive)))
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
                if isinstance(item, CcdToken):
                    epoch = self.keys.epoch_of(item.key)
                    if self.following.token(epoch, item.alive):
                        log.warning("%s: the CCD %s is gone: waiting for a live CCD", self.robot_id, epoch)
                        self._last_goal_s = -1e18  # tell the next CCD the goal at once
                    elif item.alive and self.following.followed is None:
                        log.info("%s: CCD %s is up: sending the goal", self.robot_id, epoch)
                        self._last_goal_s = -1e18  # a new CCD knows no goal: tell it at once
                    continue
                msg = PathMsg.from_bytes(item.payload)
            except MessageError as err:
                log.warning("%s: ignored malformed message: %s", self.robot_id, err)
                continue
            was = self.following.followed
            if not self.following.accepts(msg.ccd_epoch):
                log.debug("%s: ignored a plan of CCD %s (following %s)", self.robot_id, msg.ccd_epoch, was)
                continue
            if was != self.following.followed:
                log.info("%s: following CCD %s", self.robot_id, self.following.followed)
            updates.append(NewPlan(msg.plan_id, msg.waypoints, msg.reason, msg.ccd_epoch))

    def goal_wanted(self, now: float, follower: PlanFollower) -> str | None:
        """Why the CCD may not know the goal now (``"no_ccd"``, ``"stale"``), or None."""
        if self.following.followed is None:
            return "no_ccd"
        if follower.is_stale(now):
            return "stale"
        return None

    def after_plans(self, now: float, follower: PlanFollower) -> None:
        why = self.goal_wanted(now, follower)
        if why is None or now - self._last_goal_s < self.cfg.robot.goal_resend_s:
            return
        if self._goal_pub is None:
            raise RuntimeError(f"{self.robot_id}: step before start()")
        self._goal_pub.put(self.goal.to_bytes())
        self._last_goal_s = now
        self.goals_sent += 1
        self.goal_resends[why] = self.goal_resends.get(why, 0) + 1
        if why == "stale":
            log.info("%s: plans of CCD %s are stale: sending the goal again", self.robot_id,
                     self.following.followed)


__all__ = ["CcdFollowing", "CcdNavigation", "CcdToken", "PathReceived"]
