"""The robot side of the path protocol: turn the CCD's waypoint plans into velocity commands.

Pure logic, sans-IO: the client pushes plan messages in (:meth:`PlanFollower.on_plan`) and pulls
a target velocity out for each control step (:meth:`PlanFollower.command`); time only enters
through the ``stamp_now`` / ``now`` arguments (seconds of one clock, the client's).

Theory of operation
-------------------
*Which plan.* Plans carry an increasing ``plan_id`` within one CCD epoch (``ccd_epoch``, the
CCD start's id; the caller, ``robot_client.ccd_navigation``, passes only plans of the live CCD
it follows). A plan of another epoch starts a new stream and replaces the current plan
whatever its id. A higher id replaces the current plan; a lower id is late and ignored, unless
the current plan is stale: then the lower id is what the CCD still sends, and it replaces the
current plan, so one forged message with a huge id holds a robot for ``stale_plan_s`` at most.
The same id again is the CCD's periodic re-send: it changes nothing but counts as a sign of
life. A plan stays *valid* until ``stale_plan_s`` after the last
message of the current plan was sent (``PlanOrder``: a message that came late counts as
heard that much earlier); past that the robot brakes (``stopped_stale``) until the next
message of the current plan or a newer plan. These rules are ``PlanOrder``'s, shared with the
robot API (``robot_client.api``), which hands a user's robot only the plans they let through.
An empty waypoint list (the CCD sends it with reason ``PlanReason.NO_PATH``,
:mod:`wsn_common.protocol`) means stop (``stopped_no_path``; ``cancelled`` for reason
``PlanReason.CANCELLED``).

*Where to go.* The follower heads straight for the next waypoint. It advances to the following
one when within ``waypoint_tolerance_m`` of it, or when the robot has passed it (its projection
on the segment leading to the waypoint lies beyond the waypoint). Within the tolerance of the
final waypoint the goal is reached (``arrived``) and the command is zero; the end of a plan that
is not ``final`` (a ``wait`` or ``yield`` plan: a hold or retreat point) is ``holding`` instead,
stopped until the next plan. When a new plan arrives, the first command afterwards
re-synchronises: the next waypoint is the end of the plan segment closest to the robot (or that
segment's start when the closest point is the start), so the leading waypoints the robot has
already passed are skipped, with no jump back. A new plan that re-confirms the course (the CCD
plans from the pose it last heard, so its first waypoint lies a little behind the robot) thus
continues where the robot is, at the speed it has: nothing is reset but the waypoint list.

*How fast.* For every waypoint ``k`` still ahead, the path distance ``D_k`` from the robot and
a speed cap ``c_k`` at that waypoint bound the speed by
``max(c_k, stopping_speed(D_k, a, tau, c_k))`` (:mod:`robot_client.kinematics`): the robot can
always slow to every cap in time, even when a command acts only one control period ``tau``
later (``tau`` is the interval between the last two ``command`` calls), and a speed already at
or below ``c_k`` needs no braking for waypoint ``k``. For a corner ``D_k`` is shortened by the
tolerance, since the turn starts that far before it. The final waypoint has cap 0. A corner
turning by ``phi`` has the cap ``sqrt(a * tol / 2) / sin(phi / 2)``: turning the velocity ``v``
by ``phi`` at acceleration ``a`` lags the ideal sharp turn by ``2 v**2 sin(phi/2)**2 / a``
metres, so this keeps the corner cut within the waypoint tolerance ``tol``. Straight-through
waypoints are not capped.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from enum import StrEnum
from typing import Sequence

import numpy as np

from wsn_common.config import RobotConfig
from wsn_common.errors import MessageError
from wsn_common.protocol import PlanReason

from robot_client.kinematics import Odometer, RobotState, stopping_speed


class FollowerStatus(StrEnum):
    """What the follower is doing (compares equal to the plain strings)."""

    IDLE = "idle"                        # no plan received yet
    FOLLOWING = "following"              # driving along a valid plan
    STOPPED_NO_PATH = "stopped_no_path"  # the CCD said there is no path
    STOPPED_STALE = "stopped_stale"      # no plan message for longer than stale_plan_s
    HOLDING = "holding"                  # at the end of a plan that is not final: wait for the next
    CANCELLED = "cancelled"              # the goal was cancelled: stopped
    ARRIVED = "arrived"                  # within tolerance of the final plan's last waypoint


class PlanVerdict(StrEnum):
    """What a plan message is to the current plan (``PlanOrder.judge``)."""

    NEW = "new"    # it replaces the current plan
    SAME = "same"  # the current plan again: a keep-alive
    LATE = "late"  # an older plan of the current CCD: ignored


class PlanOrder:
    """Which plan message is the current one (docs/PROTOCOL.md §7), pure.

    Plan ids compare only within one CCD epoch: a higher id is new, the same id a keep-alive,
    a lower one late, unless the current plan is stale (nothing of it heard for
    ``stale_plan_s``): then the lower id is what the CCD still sends, and it is new. A plan of
    another epoch is new whatever its id. ``judge`` only looks; ``take`` and ``heard`` commit,
    so a caller can check a message before it becomes current.

    A message vouches for its plan as of when it was sent, not when it arrived. Given its
    ``sent_s`` (the message's ``stamp``, the sender's clock), it counts as heard ``now`` less
    how much later it came than the quickest of the last ``DELAY_WINDOW`` messages of that epoch
    (the sender's clock offset cancels out). Keep-alives a CCD queued just before it was paused
    and delivered after it resumed, seconds old, therefore do not bring a stale plan back to
    life (a robot drove on for a second before the resumed CCD had said anything new: the
    chaos soak's ``moving_without_plan``, most likely).
    """

    DELAY_WINDOW = 32  # messages (refreshes every stale_plan_s / 3: 10-30 s of them)

    def __init__(self, stale_plan_s: float) -> None:
        self.stale_plan_s = float(stale_plan_s)
        self.plan_id: int | None = None
        self.epoch: str | None = None
        self.last_heard_s = -math.inf  # when the last message of the current plan was sent, on this clock
        self._delays: deque[float] = deque(maxlen=self.DELAY_WINDOW)  # arrival - stamp, this epoch
        self._delays_epoch: str | None = None

    def judge(self, plan_id: int, epoch: str | None, now: float) -> PlanVerdict:
        plan_id = operator.index(plan_id)
        same_stream = self.plan_id is not None and epoch == self.epoch
        if same_stream and plan_id == self.plan_id:
            return PlanVerdict.SAME
        if same_stream and plan_id < self.plan_id and not self.is_stale(now):  # type: ignore[operator]
            return PlanVerdict.LATE
        return PlanVerdict.NEW

    def take(self, plan_id: int, epoch: str | None, now: float, sent_s: float | None = None) -> None:
        """``plan_id`` of ``epoch``, arrived at ``now`` (sent at ``sent_s``, the sender's clock),
        is the current plan."""
        self.plan_id = operator.index(plan_id)
        self.epoch = epoch
        self.last_heard_s = self._sent_at(float(now), sent_s, epoch)

    def heard(self, now: float, sent_s: float | None = None) -> None:
        """A keep-alive of the current plan, arrived at ``now`` (sent at ``sent_s``)."""
        self.last_heard_s = max(self.last_heard_s, self._sent_at(float(now), sent_s, self.epoch))

    def _sent_at(self, now: float, sent_s: float | None, epoch: str | None) -> float:
        """When a message arriving at ``now`` was sent, on this clock (``now`` without ``sent_s``)."""
        if sent_s is None or not math.isfinite(sent_s):
            return now
        if epoch != self._delays_epoch:
            self._delays.clear()
            self._delays_epoch = epoch
        delay = now - float(sent_s)
        self._delays.append(delay)
        return now - (delay - min(self._delays))

    def is_stale(self, now: float) -> bool:
        """A plan was taken and nothing of it has been heard for ``stale_plan_s``."""
        return self.plan_id is not None and float(now) - self.last_heard_s > self.stale_plan_s


def _clean_waypoints(waypoints) -> np.ndarray:
    """Waypoints as a float64 array of shape (n, 2), consecutive duplicates removed."""
    try:
        pts = np.asarray(waypoints, dtype=np.float64)
    except (TypeError, ValueError):
        raise MessageError("plan waypoints are not numbers") from None
    if pts.size == 0:
        return np.zeros((0, 2))
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise MessageError(f"plan waypoints must be [[x, y], ...], got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise MessageError("plan waypoints must be finite")
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.any(pts[1:] != pts[:-1], axis=1)
    return pts[keep]


def corner_speed_caps(points: np.ndarray, config: RobotConfig) -> np.ndarray:
    """Speed allowed when passing each waypoint of a path.

    Parameters
    ----------
    points : ndarray, shape (n, 2), float64
        Waypoints, metres, no two consecutive ones equal.
    config : RobotConfig
        Uses ``max_speed_mps``, ``max_accel_mps2`` and ``waypoint_tolerance_m``.

    Returns
    -------
    ndarray, shape (n,), float64
        m/s. The first waypoint gets ``max_speed_mps`` (the approach direction is unknown), the
        last 0 (stop there), the others ``sqrt(a * tol / 2) / sin(phi / 2)`` for a turn by
        ``phi``, clipped to ``max_speed_mps``.
    """
    n = len(points)
    caps = np.full(n, config.max_speed_mps)
    if n == 0:
        return caps
    if n > 2:
        seg = np.diff(points, axis=0)
        u = seg / np.linalg.norm(seg, axis=1)[:, None]
        cos_phi = np.clip(np.sum(u[:-1] * u[1:], axis=1), -1.0, 1.0)
        sin_half = np.sqrt(0.5 * (1.0 - cos_phi))
        budget = math.sqrt(config.max_accel_mps2 * config.waypoint_tolerance_m / 2.0)
        with np.errstate(divide="ignore"):
            caps[1:-1] = np.minimum(config.max_speed_mps, budget / sin_half)
    caps[-1] = 0.0
    return caps


def resume_index(points: np.ndarray, position: Sequence[float] | np.ndarray) -> int:
    """Index of the waypoint to head for when joining a path at ``position``.

    Parameters
    ----------
    points : ndarray, shape (n, 2), float64
        Waypoints, metres, ``n >= 1``.
    position : sequence of 2 floats
        Robot position, metres.

    Returns
    -------
    int
        The end of the segment closest to ``position`` (the earliest one on ties), or its start
        when the closest point is the start itself; 0 for a single waypoint.
    """
    if len(points) < 2:
        return 0
    p = np.asarray(position, dtype=np.float64)
    a, b = points[:-1], points[1:]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    closest = a + t[:, None] * ab
    k = int(np.argmin(np.sum((closest - p) ** 2, axis=1)))
    return k + 1 if t[k] > 0.0 else k


class PlanFollower:
    """Follows the CCD's plans; see the module docstring for the rules.

    Parameters
    ----------
    config : RobotConfig
        Uses ``max_speed_mps``, ``max_accel_mps2``, ``waypoint_tolerance_m``, ``stale_plan_s``.
    """

    def __init__(self, config: RobotConfig) -> None:
        self._cfg = config
        self._order = PlanOrder(config.stale_plan_s)
        self._points = np.zeros((0, 2))
        self._caps = np.zeros(0)
        self._arc = np.zeros(0)          # path length from waypoint 0 to each waypoint, metres
        self._reason: str | None = None
        self._final = True
        self._next = 0
        self._needs_sync = False
        self._arrived = False            # at the last waypoint (arrived, or holding when not final)
        self._last_command_s: float | None = None
        self._status = FollowerStatus.IDLE
        self.odometer = Odometer()

    # ---- input ---------------------------------------------------------------------------------
    def on_plan(self, plan_id: int, waypoints, reason: str, stamp_now: float,
                ccd_epoch: str | None = None, final: bool = True) -> bool:
        """Take a plan message received at ``stamp_now`` (seconds).

        Parameters
        ----------
        plan_id : int
            The CCD's plan counter.
        waypoints : array-like, shape (n, 2)
            ``[[x, y], ...]``, metres; empty means stop.
        reason : str
            Why the CCD sent it, a ``wsn_common.protocol.PlanReason`` value
            (``PlanReason.NO_PATH`` comes with no waypoints); kept, and read only to tell a
            ``cancelled`` stop from a ``no_path`` one.
        stamp_now : float
            Receive time, seconds, the clock of :meth:`command`.
        ccd_epoch : str or None
            The sending CCD's epoch; plan ids compare only within one.
        final : bool
            False when the last waypoint is a hold or retreat point, not the goal: the robot
            stops there (``holding``) instead of arriving.

        Returns
        -------
        bool
            True when the plan replaced the current one; False for an older or the same id
            (the same id still refreshes the plan's validity) of the current epoch while the
            current plan is not stale.

        Raises
        ------
        MessageError
            The waypoints are not a finite ``(n, 2)`` array (checked only for new plans).
        """
        verdict = self._order.judge(plan_id, ccd_epoch, stamp_now)
        if verdict == PlanVerdict.SAME:
            self._order.heard(stamp_now)
            return False
        if verdict == PlanVerdict.LATE:
            return False
        points = _clean_waypoints(waypoints)
        self._order.take(plan_id, ccd_epoch, stamp_now)
        self._reason = reason
        self._final = bool(final)
        self._points = points
        self._caps = corner_speed_caps(points, self._cfg)
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1) if len(points) else np.zeros(0)
        self._arc = np.concatenate(([0.0], np.cumsum(seg))) if len(points) else np.zeros(0)
        self._next = 0
        self._needs_sync = len(points) > 0
        self._arrived = False
        self._status = self._stopped_status() if len(points) == 0 else FollowerStatus.FOLLOWING
        return True

    def _stopped_status(self) -> FollowerStatus:
        """The status of a plan without waypoints."""
        return FollowerStatus.CANCELLED if self._reason == PlanReason.CANCELLED else FollowerStatus.STOPPED_NO_PATH

    def _end_status(self) -> FollowerStatus:
        """The status at the last waypoint: the goal, or a point to hold at."""
        return FollowerStatus.ARRIVED if self._final else FollowerStatus.HOLDING

    # ---- output --------------------------------------------------------------------------------
    def command(self, state: RobotState, now: float) -> tuple[float, float]:
        """Target velocity ``(vx, vy)``, m/s, for the robot in ``state`` at time ``now`` (s).

        Also updates :attr:`status` and the odometer. ``(0.0, 0.0)`` means brake to a stop.
        """
        self.odometer.update(state)
        now = float(now)
        tau = 0.0 if self._last_command_s is None else now - self._last_command_s
        tau = min(max(tau, 0.0), self._cfg.stale_plan_s)
        self._last_command_s = now
        if self._order.plan_id is None:
            self._status = FollowerStatus.IDLE
            return (0.0, 0.0)
        if len(self._points) == 0:
            self._status = self._stopped_status()
            return (0.0, 0.0)
        if self._arrived:
            self._status = self._end_status()
            return (0.0, 0.0)
        if self._order.is_stale(now):
            self._status = FollowerStatus.STOPPED_STALE
            return (0.0, 0.0)
        pos = np.array([state.x, state.y])
        if self._needs_sync:
            self._next = resume_index(self._points, pos)
            self._needs_sync = False
        self._advance(pos)
        to_next = self._points[self._next] - pos
        dist = math.hypot(to_next[0], to_next[1])
        last = len(self._points) - 1
        if self._next == last and dist <= self._cfg.waypoint_tolerance_m:
            self._arrived = True
            self._status = self._end_status()
            return (0.0, 0.0)
        self._status = FollowerStatus.FOLLOWING
        if dist == 0.0:
            return (0.0, 0.0)
        ahead = dist + self._arc[self._next:] - self._arc[self._next]
        ahead[:-1] -= self._cfg.waypoint_tolerance_m  # a turn starts within tolerance of its corner
        caps = self._caps[self._next:]
        # at or below a cap that cap needs no braking, hence the max
        limits = np.maximum(caps, stopping_speed(ahead, self._cfg.max_accel_mps2, tau, caps))
        speed = min(self._cfg.max_speed_mps, float(np.min(limits)))
        return (float(to_next[0] / dist * speed), float(to_next[1] / dist * speed))

    def _advance(self, pos: np.ndarray) -> None:
        """Move ``_next`` past waypoints that are reached or already passed (never the last)."""
        tol2 = self._cfg.waypoint_tolerance_m ** 2
        last = len(self._points) - 1
        while self._next < last:
            target = self._points[self._next]
            if np.sum((target - pos) ** 2) <= tol2:
                self._next += 1
                continue
            if self._next > 0:
                seg = target - self._points[self._next - 1]
                if np.dot(pos - self._points[self._next - 1], seg) >= np.dot(seg, seg):
                    self._next += 1
                    continue
            break

    # ---- read-only views -----------------------------------------------------------------------
    @property
    def status(self) -> FollowerStatus:
        """As of the last :meth:`on_plan` or :meth:`command` call."""
        return self._status

    def is_stale(self, now: float) -> bool:
        """Whether a plan was taken and nothing of it has been heard for ``stale_plan_s``
        (also a ``no_path`` plan or one already arrived at: the CCD keeps every plan alive)."""
        return self._order.is_stale(now)

    @property
    def plan_id(self) -> int | None:
        """Id of the current plan, None before the first one."""
        return self._order.plan_id

    @property
    def ccd_epoch(self) -> str | None:
        """The epoch of the CCD the current plan came from."""
        return self._order.epoch

    @property
    def final(self) -> bool:
        """Whether the current plan's last waypoint is the goal (else a point to hold at)."""
        return self._final

    @property
    def reason(self) -> str | None:
        """``reason`` of the current plan's first message."""
        return self._reason

    @property
    def waypoints(self) -> np.ndarray:
        """The current plan's waypoints, shape (n, 2), float64, metres (a copy)."""
        return self._points.copy()

    @property
    def next_index(self) -> int:
        """Index into :attr:`waypoints` of the waypoint being headed for."""
        return self._next

    @property
    def distance_travelled(self) -> float:
        """Path length driven over all :meth:`command` calls, metres."""
        return self.odometer.distance_m


__all__ = ["FollowerStatus", "PlanFollower", "PlanOrder", "PlanVerdict", "corner_speed_caps",
           "resume_index"]
