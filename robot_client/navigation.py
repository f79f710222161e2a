"""What a navigation source hands the robot's drive loop, and what a source must offer.

The drive loop (``robot_client.client.RobotClient``) steps the kinematics toward the
``PlanFollower``'s command and publishes the pose; where the plans come from is a navigation
source's business: the CCD (``robot_client.ccd_navigation``) or the robot's own sensing
(``robot_client.local_only``). Each control step the loop asks its source for plan updates,
applies them to the follower in order, then lets the source act on the outcome.

The updates are small frozen messages dispatched by type, never tagged tuples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from wsn_common.protocol import PlanReason

from robot_client.follower import PlanFollower
from robot_client.kinematics import RobotState


@dataclass(frozen=True)
class NewPlan:
    """A plan message for the follower; recorded in the run when it replaces the current one.

    ``waypoints`` is ``[[x, y], ...]`` in metres (empty with ``PlanReason.NO_PATH`` or
    ``CANCELLED``); ``ccd_epoch`` the sending CCD's epoch (None for a robot's own plans);
    ``detail`` why there is no path; ``final`` False when the last waypoint is a point to hold
    at, not the goal; ``heard_s`` when the CCD sent it, on the drive loop's clock (None: now).
    """

    plan_id: int
    waypoints: Sequence[Sequence[float]]
    reason: PlanReason
    ccd_epoch: str | None = None
    detail: str | None = None
    final: bool = True
    heard_s: float | None = None


@dataclass(frozen=True)
class ConfirmPlan:
    """The current plan is still good: refresh its validity (not recorded as a new plan).

    ``heard_s``: when the keep-alive was heard (None: now, as for a robot's own plans)."""

    heard_s: float | None = None


PlanUpdate = NewPlan | ConfirmPlan


class NavigationSource(Protocol):
    """Where the drive loop's plans come from."""

    #: ``RunResult.mode``: ``"global"`` (the CCD's plans) or ``"local_only"``.
    mode: str

    def start(self) -> None:
        """Declare subscriptions and publishers (once, before the first step)."""
        ...

    def plans(self, now: float, state: RobotState, follower: PlanFollower) -> list[PlanUpdate]:
        """The plan updates of this step, in order; ``follower`` is read, never changed."""
        ...

    def after_plans(self, now: float, follower: PlanFollower) -> None:
        """Act on the follower once this step's updates are applied (e.g. re-send the goal)."""
        ...


__all__ = ["ConfirmPlan", "NavigationSource", "NewPlan", "PlanUpdate"]
