"""Kinematics of the simulated disc robot: a holonomic point mass with speed and accel limits.

Theory of operation
-------------------
The robot is a disc of radius ``RobotConfig.radius_m``. Its centre moves like a point mass that
can accelerate in any direction (holonomic). Each control step asks for a target velocity and the
robot gets as close to it as the limits of ``RobotConfig`` allow:

1. the target is scaled down to a norm of at most ``max_speed_mps``;
2. the velocity change is clipped in norm to ``max_accel_mps2 * dt``, keeping its direction, so
   the velocity walks along the straight line towards the target;
3. the position advances by the mean of the old and the new velocity times ``dt``: exact for the
   constant acceleration held within the step.

The heading ``theta`` is bookkeeping for a holonomic robot: it points along the velocity and keeps
its last value while the robot is (nearly) at rest.

Stopping from speed ``v`` at deceleration ``a`` takes ``v**2 / (2a)`` metres
(:func:`braking_distance`). The fastest speed that still reaches a point ``d`` metres ahead at
speed ``c`` or less, when a command takes effect only after a delay ``tau`` (one control period),
solves ``v*tau + (v**2 - c**2) / (2a) = d`` (:func:`stopping_speed`). With ``tau = c = 0`` this is
the textbook ``sqrt(2 a d)``.

Everything here is deterministic: time enters only through the ``dt`` argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from wsn_common.config import RobotConfig
from wsn_common.errors import ConfigError

#: Below this speed (m/s) the heading is left unchanged: the direction of a ~zero velocity is noise.
HEADING_MIN_SPEED_MPS = 1e-9


@dataclass(frozen=True)
class RobotState:
    """Pose and velocity of the robot's centre in the world frame.

    Attributes
    ----------
    x, y : float
        Position, metres (origin bottom-left of the area, x right, y up).
    theta : float
        Heading, radians counter-clockwise from +x, in ``(-pi, pi]``.
    vx, vy : float
        Velocity, m/s.
    """

    x: float
    y: float
    theta: float = 0.0
    vx: float = 0.0
    vy: float = 0.0

    @classmethod
    def at_rest(cls, x: float, y: float, theta: float = 0.0) -> "RobotState":
        """A robot standing still at ``(x, y)``, metres, facing ``theta``, radians."""
        return cls(float(x), float(y), float(theta), 0.0, 0.0)

    @property
    def position(self) -> tuple[float, float]:
        """``(x, y)``, metres."""
        return (self.x, self.y)

    @property
    def velocity(self) -> tuple[float, float]:
        """``(vx, vy)``, m/s."""
        return (self.vx, self.vy)

    @property
    def speed(self) -> float:
        """Norm of the velocity, m/s."""
        return math.hypot(self.vx, self.vy)


def _clip_norm(vx: float, vy: float, limit: float) -> tuple[float, float]:
    """The vector ``(vx, vy)`` scaled down (direction kept) to a norm of at most ``limit``."""
    n = math.hypot(vx, vy)
    if n <= limit or n == 0.0:
        return vx, vy
    s = limit / n
    return vx * s, vy * s


def step(state: RobotState, target_velocity: Sequence[float], dt: float,
         limits: RobotConfig) -> RobotState:
    """Advance the robot by ``dt`` seconds towards a target velocity.

    Parameters
    ----------
    state : RobotState
        The state at the start of the step.
    target_velocity : sequence of 2 floats
        Wanted ``(vx, vy)``, m/s. Its norm is first clipped to ``limits.max_speed_mps``.
    dt : float
        Step length, seconds, ``>= 0`` (``0`` returns ``state`` unchanged).
    limits : RobotConfig
        Uses ``max_speed_mps`` and ``max_accel_mps2``.

    Returns
    -------
    RobotState
        The state after the step: ``|v_new - v_old| <= max_accel_mps2 * dt`` and
        ``|v_new| <= max_speed_mps`` (when ``|v_old|`` was within the limit).
    """
    if not dt >= 0.0:  # also rejects NaN
        raise ConfigError(f"dt must be >= 0 seconds, got {dt}")
    if dt == 0.0:
        return state
    tx, ty = (float(target_velocity[0]), float(target_velocity[1]))
    if not (math.isfinite(tx) and math.isfinite(ty)):
        raise ConfigError(f"target velocity must be finite, got {(tx, ty)}")
    tx, ty = _clip_norm(tx, ty, limits.max_speed_mps)
    dvx, dvy = _clip_norm(tx - state.vx, ty - state.vy, limits.max_accel_mps2 * dt)
    vx, vy = state.vx + dvx, state.vy + dvy
    x = state.x + 0.5 * (state.vx + vx) * dt
    y = state.y + 0.5 * (state.vy + vy) * dt
    theta = math.atan2(vy, vx) if math.hypot(vx, vy) > HEADING_MIN_SPEED_MPS else state.theta
    return RobotState(x, y, theta, vx, vy)


def braking_distance(speed, accel):
    """Distance needed to stop from ``speed`` at constant deceleration ``accel``.

    Parameters
    ----------
    speed : float or ndarray
        m/s (the sign is ignored).
    accel : float
        Deceleration, m/s^2, ``> 0``.

    Returns
    -------
    float or ndarray
        ``speed**2 / (2 accel)``, metres, same shape as ``speed``.
    """
    if not accel > 0:
        raise ConfigError(f"accel must be > 0 m/s^2, got {accel}")
    return np.square(speed) / (2.0 * accel)


def stopping_speed(distance, accel, latency_s=0.0, final_speed=0.0):
    """Largest speed from which a point ``distance`` ahead is reached at ``final_speed`` or less.

    The robot keeps its speed for ``latency_s`` and then decelerates at ``accel``:
    ``v*latency + (v**2 - final_speed**2) / (2 accel) <= distance``. Negative distances count as 0.

    Parameters
    ----------
    distance : float or ndarray
        Metres along the path to the point.
    accel : float
        Deceleration, m/s^2, ``> 0``.
    latency_s : float
        Delay before braking starts, seconds, ``>= 0`` (one control period).
    final_speed : float or ndarray
        Speed allowed at the point, m/s, ``>= 0`` (broadcasts with ``distance``).

    Returns
    -------
    float or ndarray
        m/s, ``>= 0``; never more than ``sqrt(final_speed**2 + 2 accel distance)``.
    """
    if not accel > 0:
        raise ConfigError(f"accel must be > 0 m/s^2, got {accel}")
    d = np.maximum(distance, 0.0)
    at = accel * max(float(latency_s), 0.0)
    return np.sqrt(at * at + np.square(final_speed) + 2.0 * accel * d) - at


class Odometer:
    """Distance travelled along a sequence of states (sum of straight hops, metres)."""

    def __init__(self) -> None:
        self._last: tuple[float, float] | None = None
        self._distance_m = 0.0

    def update(self, state: RobotState) -> float:
        """Add the hop from the last position seen to ``state``'s; return the total, metres."""
        if self._last is not None:
            self._distance_m += math.hypot(state.x - self._last[0], state.y - self._last[1])
        self._last = (state.x, state.y)
        return self._distance_m

    @property
    def distance_m(self) -> float:
        """Total distance so far, metres."""
        return self._distance_m

    def reset(self) -> None:
        """Forget the total and the last position."""
        self._last = None
        self._distance_m = 0.0


__all__ = ["HEADING_MIN_SPEED_MPS", "RobotState", "step", "braking_distance", "stopping_speed",
           "Odometer"]
