"""The robot's side of the CCD protocol, sans-IO: which CCD, which plan, what to tell it when.

``LinkCore`` is the decision logic of ``robot_client.api.RobotLink`` (and so of the reference
``robot-client``): the link feeds it what the transport delivered (CCD tokens, plan messages,
``ccd/fleet``, the other robots' poses) and the robot's intents (join, goal, cancel, leave),
each with the time ``now`` of one clock, and publishes the messages it returns. It does no I/O
and reads no clock, so every rule below is tested with plain data.

Which CCD (``CcdFollowing``): a plan is taken only when its ``ccd_epoch`` names a live token
(``{prefix}/ccd/alive/{epoch}``). The robot follows the epoch of the first such plan and
ignores every other epoch while that token lives; when it goes, the next live CCD's plans are
followed. A plan with no epoch, or a foreign one (e.g. ``plan_id`` 2**53 from a peer that
holds no token), changes nothing. Without authentication a peer can still declare a token of
its own before the real CCD does, or reuse the real epoch: that is what ``--secure``
(docs/PROTOCOL.md, "Security") is for.

Which plan (``follower.PlanOrder``, docs/PROTOCOL.md §7): a higher ``plan_id`` of the followed
CCD is a new plan (a ``PlanEvent``), the same id a keep-alive (no event, but the plan is
fresh), a lower one late and dropped unless the current plan is stale.

Re-establishing itself (docs/PROTOCOL.md §7, "Recovery"): the robot tells the CCD its
description and its goal again, at most every ``robot.goal_resend_s``, whenever the CCD may
not know them (``LinkCore.wanted``):

- with a goal, while it follows no live CCD (before the first plan, and after the followed
  token went: a restarted CCD is a new epoch that knows no robot), and at once when a CCD
  token appears then (``"no_ccd"``);
- with a goal, while its current plan is stale (nothing of it heard for
  ``robot.stale_plan_s``, also a ``no_path`` or an arrived plan): the CCD it follows was
  paused, overloaded, or forgot the robot (``ccd.robot_timeout_s``), so a stopped robot never
  waits on a CCD that knows nothing of it (``"stale"``);
- without a goal, while a CCD is live but its newest ``ccd/fleet`` does not list the robot
  (``"not_in_fleet"``): only the description then.

So the start order of CCD and robot does not matter, and a new CCD learns every robot from the
robots themselves (their poses never stopped) within one resend period of its token. A
``cancelled`` plan drops the goal (an operator cancelled it: it is not sent again), unless the
robot set a goal after the last plan it took (that cancellation was of the goal before).

The drive loop's navigation source over a link is ``CcdNavigation`` (last in this file).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.protocol import (FleetState, Goal, GoalCancel, Message, PathMsg, PlanReason, Pose,
                                 RobotDescription, RobotLeave)

from robot_client.follower import PlanFollower, PlanOrder, PlanVerdict
from robot_client.keep_clear import Disc
from robot_client.kinematics import RobotState
from robot_client.navigation import ConfirmPlan, NewPlan, PlanUpdate

if TYPE_CHECKING:
    from robot_client.api import RobotLink

log = logging.getLogger("robot_client")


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


@dataclass(frozen=True)
class PlanEvent:
    """A new plan for the robot (keep-alives of the current plan are no events).

    ``waypoints``: ``((x, y), ...)`` metres, the first where the CCD last saw the robot; empty
    means stop (``reason`` ``no_path``, with a ``detail``, or ``cancelled``). ``final`` False:
    the last waypoint is a hold or retreat point (``wait``, ``yield``): drive there, stop and
    wait for the next plan. ``stamp`` is the CCD's send time, ``received_s`` the link's clock
    when it took the plan, ``sent_s`` when it was sent on that clock (``PlanOrder``: a plan
    that came late is valid for that much less).
    """

    plan_id: int
    waypoints: tuple[tuple[float, float], ...]
    reason: PlanReason
    detail: str | None
    final: bool
    ccd_epoch: str | None
    stamp: float
    received_s: float
    sent_s: float | None = None

    @classmethod
    def of(cls, msg: PathMsg, received_s: float, sent_s: float | None = None) -> "PlanEvent":
        return cls(plan_id=msg.plan_id, waypoints=tuple((float(x), float(y)) for x, y in msg.waypoints),
                   reason=PlanReason(msg.reason), detail=msg.detail, final=msg.final,
                   ccd_epoch=msg.ccd_epoch, stamp=msg.stamp, received_s=float(received_s),
                   sent_s=None if sent_s is None else float(sent_s))

    @property
    def points(self) -> np.ndarray:
        """The waypoints as a float64 array of shape (k, 2) (a copy)."""
        return np.array(self.waypoints, dtype=np.float64).reshape(-1, 2)

    @property
    def stop(self) -> bool:
        """No waypoints: stop where you are (``no_path`` or ``cancelled``)."""
        return not self.waypoints


class LinkCore:
    """The decisions of one robot's link to the CCD (pure): see the module docstring.

    Inputs are the ``on_*`` methods (what arrived) and the intents ``join``, ``set_goal``,
    ``cancel_goal``, ``leave``; the intents and ``due`` return the messages to publish now, in
    order (``RobotDescription``, ``Goal``, ``GoalCancel``, ``RobotLeave``).
    """

    def __init__(self, robot_id: str, cfg: ScenarioConfig, description: RobotDescription) -> None:
        self.robot_id = robot_id
        self.cfg = cfg
        self.description = description
        self.following = CcdFollowing()
        self.order = PlanOrder(cfg.robot.stale_plan_s)
        self.current: PlanEvent | None = None
        self.goal: Goal | None = None
        self.joined = False
        self.fleet: FleetState | None = None
        self._fleet_s = -math.inf  # when the newest fleet was taken
        self._poses: dict[str, tuple[float, float, float]] = {}  # other robot -> (x, y, taken at)
        self._goal_unanswered = False  # a goal was set after the last plan taken
        self._last_sent_s = -math.inf  # the last description (and goal) sent
        self.joins_sent = 0
        self.goals_sent = 0
        self.resends: dict[str, int] = {}  # announcements sent by ``due``, by ``wanted`` reason
        self.late = 0  # plans of the followed CCD older than the current one

    # ---- the robot's intents -------------------------------------------------------------------
    def join(self, now: float) -> list[Message]:
        self.joined = True
        return self._announce(now)

    def set_goal(self, goal: Goal, now: float) -> list[Message]:
        """A new goal: the description and the goal at once (a lost join must not leave the
        CCD planning for the wrong footprint)."""
        self.goal = goal
        self._goal_unanswered = True
        return self._announce(now)

    def cancel_goal(self, reason: str | None = None) -> list[Message]:
        self.goal = None
        self._goal_unanswered = False
        return [GoalCancel(reason=reason)]

    def leave(self, reason: str | None = None) -> list[Message]:
        self.joined = False
        self.goal = None
        return [RobotLeave(reason=reason)]

    def _announce(self, now: float) -> list[Message]:
        self._last_sent_s = now
        out: list[Message] = [self.description]
        self.joins_sent += 1
        if self.goal is not None:
            out.append(self.goal)
            self.goals_sent += 1
        return out

    # ---- what arrived ----------------------------------------------------------------------------
    def on_token(self, epoch: str, alive: bool, now: float) -> None:
        if self.following.token(epoch, alive):
            log.warning("%s: the CCD %s is gone: waiting for a live CCD", self.robot_id, epoch)
            self._last_sent_s = -math.inf  # tell the next CCD at once
        elif alive and self.following.followed is None:
            log.info("%s: CCD %s is up", self.robot_id, epoch)
            self._last_sent_s = -math.inf  # a new CCD knows nobody: tell it at once

    def on_path(self, msg: PathMsg, now: float) -> PlanEvent | None:
        """A plan message: the new plan it is, or None (a keep-alive, late, or not followed)."""
        was = self.following.followed
        if not self.following.accepts(msg.ccd_epoch):
            log.debug("%s: ignored a plan of CCD %s (following %s)", self.robot_id, msg.ccd_epoch, was)
            return None
        if was != self.following.followed:
            log.info("%s: following CCD %s", self.robot_id, self.following.followed)
        verdict = self.order.judge(msg.plan_id, msg.ccd_epoch, now)
        if verdict == PlanVerdict.SAME:
            self.order.heard(now, msg.stamp)
            return None
        if verdict == PlanVerdict.LATE:
            self.late += 1
            return None
        self.order.take(msg.plan_id, msg.ccd_epoch, now, msg.stamp)
        event = PlanEvent.of(msg, now, self.order.last_heard_s)
        if event.reason == PlanReason.CANCELLED and not self._goal_unanswered and self.goal is not None:
            log.info("%s: the goal was cancelled", self.robot_id)
            self.goal = None
        self._goal_unanswered = False
        self.current = event
        return event

    def on_fleet(self, msg: FleetState, now: float) -> None:
        """``ccd/fleet``, taken only from a live CCD (the followed one, once there is one)."""
        epoch = msg.ccd_epoch
        if epoch is None or epoch not in self.following.live or self.following.followed not in (None, epoch):
            return
        self.fleet = msg
        self._fleet_s = now

    def on_pose(self, robot_id: str, pose: Pose, now: float) -> None:
        """Another robot's pose (the robot's own echo is ignored)."""
        if robot_id != self.robot_id:
            self._poses[robot_id] = (pose.x, pose.y, now)

    # ---- decisions -------------------------------------------------------------------------------
    def stale(self, now: float) -> bool:
        """A plan was taken and nothing of it has been heard for ``robot.stale_plan_s``."""
        return self.order.is_stale(now)

    def wanted(self, now: float) -> str | None:
        """Why the CCD may not know the robot (and its goal) now, or None."""
        if not self.joined:
            return None
        if self.goal is not None:
            if self.following.followed is None:
                return "no_ccd"
            if self.order.is_stale(now):
                return "stale"
            return None
        if self.following.live and not self._fleet_lists_me():
            return "not_in_fleet"
        return None

    def due(self, now: float) -> list[Message]:
        """What to send again now (``wanted``, at most every ``robot.goal_resend_s``)."""
        why = self.wanted(now)
        if why is None or now - self._last_sent_s < self.cfg.robot.goal_resend_s:
            return []
        self.resends[why] = self.resends.get(why, 0) + 1
        if why == "stale":
            log.info("%s: plans of CCD %s are stale: sending the goal again", self.robot_id,
                     self.following.followed)
        return self._announce(now)

    def _fleet_lists_me(self) -> bool:
        f = self.fleet
        if f is None or f.ccd_epoch not in self.following.live:
            return False
        return any(r.id == self.robot_id for r in f.robots)

    def others(self, now: float) -> list[Disc]:
        """The other robots' discs for keep-clear: positions from their poses (else from the
        fleet), none older than ``ccd.robot_timeout_s``; radii from the fleet, else
        ``robot.radius_m``."""
        timeout_s = self.cfg.ccd.robot_timeout_s
        for rid in [r for r, (_, _, t) in self._poses.items() if now - t > timeout_s]:
            del self._poses[rid]
        fleet = self.fleet.robots if self.fleet is not None else []
        radius = {r.id: r.radius_m for r in fleet}
        out = [Disc(x, y, radius.get(rid, self.cfg.robot.radius_m), rid) for rid, (x, y, _) in self._poses.items()]
        if now - self._fleet_s <= timeout_s:
            out += [Disc(r.x, r.y, r.radius_m, r.id) for r in fleet
                    if r.id != self.robot_id and r.id not in self._poses and r.x is not None and r.y is not None]
        return out


class CcdNavigation:
    """The drive loop's navigation source over a ``RobotLink``: send the goal, take the plans.

    The link's ``tick`` (on the drive loop's thread) decodes what the transport queued and
    re-sends description and goal as ``LinkCore`` decides; new plans become ``NewPlan``
    updates, a keep-alive heard since the last step a ``ConfirmPlan`` at the time it was heard.
    """

    mode = "global"

    def __init__(self, link: "RobotLink", goal: Goal) -> None:
        self.link = link
        self.goal = goal
        self._confirmed_s = -math.inf

    @property
    def following(self) -> CcdFollowing:
        return self.link.core.following

    @property
    def goals_sent(self) -> int:
        return self.link.core.goals_sent

    @property
    def goal_resends(self) -> dict[str, int]:
        """Announcements re-sent, by ``LinkCore.wanted`` reason."""
        return self.link.core.resends

    def start(self) -> None:
        self.link.set_goal(goal=self.goal)

    def plans(self, now: float, state: RobotState, follower: PlanFollower) -> list[PlanUpdate]:
        updates: list[PlanUpdate] = [
            NewPlan(ev.plan_id, ev.waypoints, ev.reason, ev.ccd_epoch, detail=ev.detail, final=ev.final,
                    heard_s=ev.sent_s)
            for ev in self.link.tick(now)]
        heard = self.link.core.order.last_heard_s
        if heard > self._confirmed_s:
            self._confirmed_s = heard
            if not updates:
                updates.append(ConfirmPlan(heard))
        return updates

    def after_plans(self, now: float, follower: PlanFollower) -> None:
        pass  # the link's tick re-sent what was due


__all__ = ["CcdFollowing", "CcdNavigation", "LinkCore", "PlanEvent"]
