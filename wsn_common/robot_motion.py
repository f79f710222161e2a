"""Where a robot is between its poses (pure: time only as arguments).

A robot reports its pose at ``robot.pose_rate_hz`` and then drives on. The map's echo filter
(``ccd_server.mapping.robot_filter``) hears of the pose later still: a tiled CCD's workers get
it from the coordinator, one more hop. A robot at 1 m/s is 5-20 cm past the newest pose the
filter has when a sonar sees it. Beyond ``ccd.robot_echo_margin_m``, its echo is taken for an
obstacle and drops that sonar's window (``drop_on_jump_m``). The result was a dark trail of
unsafe points up to 1.5 m around every moving robot, and the other robots' plans were rerouted
around it (docs/WAREHOUSE.md, finding 11).

So a robot's disc is carried to the time of each reading at the velocity of its last two poses.
The sensor-node simulator moves its robots the same way between poses, as a real robot moves.

- A velocity needs two poses at most ``max_gap_s`` apart and at most ``max_speed_mps``
  (callers pass ``JUMP_SPEED_FACTOR`` times the robot's speed). Otherwise it is zero: a robot
  heard again after a silence, or one that jumped, is not assumed to move.
- A disc is carried at most ``horizon_s`` either way from its pose's stamp.
- Stamps are the robots' clocks (poses) and the nodes' (readings). The protocol already
  requires both to agree with the CCD's (docs/PROTOCOL.md §4 and §7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

JUMP_SPEED_FACTOR = 2.0
"""Two poses further apart than this many times the robot's speed allows are a jump, not motion."""


@dataclass(frozen=True)
class Motion:
    """A robot's newest pose (metres, robot clock seconds) and its velocity (m/s) there."""

    x_m: float
    y_m: float
    stamp: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0

    def at(self, t: float, horizon_s: float) -> tuple[float, float]:
        """Where the robot is at ``t``: carried from its pose at its velocity, by at most
        ``horizon_s`` seconds either way."""
        dt = min(max(t - self.stamp, -horizon_s), horizon_s)
        return self.x_m + self.vx_mps * dt, self.y_m + self.vy_mps * dt


def next_motion(prev: Motion | None, x_m: float, y_m: float, stamp: float, *,
                max_gap_s: float, max_speed_mps: float) -> Motion:
    """The motion after a new pose. A pose no newer than ``prev`` (a duplicate, or one that
    arrived out of order) keeps the velocity it had; the pose itself is taken, as the rest of
    the system takes it."""
    if prev is None:
        return Motion(x_m, y_m, stamp)
    dt = stamp - prev.stamp
    if dt <= 0:
        return Motion(x_m, y_m, stamp, prev.vx_mps, prev.vy_mps)
    if dt > max_gap_s:
        return Motion(x_m, y_m, stamp)
    vx, vy = (x_m - prev.x_m) / dt, (y_m - prev.y_m) / dt
    if math.hypot(vx, vy) > max_speed_mps:
        return Motion(x_m, y_m, stamp)  # a jump (a reset, a retreat teleported in a test), not motion
    return Motion(x_m, y_m, stamp, vx, vy)


def carried_centres(discs: np.ndarray, t: np.ndarray, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Disc centres at times ``t``, broadcast: ``discs`` rows ``(x, y, radius, vx, vy, stamp)``
    (one row, or as many as ``t``)."""
    d = np.asarray(discs, dtype=np.float64)
    dt = np.clip(np.asarray(t, dtype=np.float64) - d[..., 5], -horizon_s, horizon_s)
    return d[..., 0] + d[..., 3] * dt, d[..., 1] + d[..., 4] * dt


def as_moving_discs(discs: np.ndarray) -> np.ndarray:
    """``(m, 6)`` rows ``(x, y, radius, vx, vy, stamp)``; ``(m, 3)`` discs stand still."""
    d = np.asarray(discs, dtype=np.float64)
    if d.size == 0:
        return np.zeros((0, 6))
    if d.ndim == 2 and d.shape[1] == 6:
        return d
    d = d.reshape(-1, 3)
    return np.hstack([d, np.zeros((len(d), 3))])


__all__ = ["JUMP_SPEED_FACTOR", "Motion", "next_motion", "carried_centres", "as_moving_discs"]
