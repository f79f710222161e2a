"""Keep clear of the other robots: the client's own hard safety check, pure.

The CCD plans every robot clear of the others, and its separation guard checks the start of
each plan it sends (``fleet.guard_lookahead_m``). But a plan is a network trip and a planning
step late, and another robot may not be where its plan says (stopped by its own check, slowed,
or driven by software of its own). So before each drive step the robot checks its own next
motion against where the others are *now*:

- the motion is the path it will drive next, ``fleet.guard_lookahead_m`` of it along its plan
  (``path_ahead``); at the default 0.3 m that is more than the 0.125 m a robot at 0.5 m/s needs
  to brake at 1 m/s^2, so a stop in time is a stop short of the other disc;
- it conflicts with another robot's disc when some point of it comes within
  ``r_self + r_other + fleet.guard_margin_m`` of that disc's centre **and** closer than the
  robot is now (``first_conflict``). The second condition lets a robot that is already too
  close move away or sideways: two robots that met never lock each other in place, and the
  CCD's ``yield`` plans (retreats) are always driven.

On a conflict the robot brakes for this step and goes on once the motion is clear (the other
moved, or a new plan leads elsewhere). Where the discs come from (the others' poses, their
radii from ``{p}/ccd/fleet``) is the caller's business (``robot_client.api.LinkCore.others``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

#: A motion whose closest approach is less than this much nearer than now is not "closer"
#: (rounding in the projection must not stop a robot that drives at right angles away).
CLOSER_EPS_M = 1e-6


@dataclass(frozen=True)
class Disc:
    """Another robot where it is now: centre (metres, world frame) and radius."""

    x: float
    y: float
    radius_m: float
    robot_id: str = ""


def path_ahead(position: Sequence[float], waypoints: np.ndarray | Sequence[Sequence[float]],
               next_index: int, lookahead_m: float) -> np.ndarray:
    """The polyline the robot drives next: from ``position`` through ``waypoints[next_index:]``,
    cut at ``lookahead_m`` of path length.

    Returns
    -------
    ndarray, shape (k, 2), float64
        ``k >= 1``; the first point is ``position``. Just ``position`` when no waypoint is ahead.
    """
    pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)[max(int(next_index), 0):]
    out = [np.asarray(position, dtype=np.float64).reshape(2)]
    left = float(lookahead_m)
    for p in pts:
        seg = p - out[-1]
        length = math.hypot(seg[0], seg[1])
        if length == 0.0:
            continue
        if length >= left:
            out.append(out[-1] + seg * (left / length))
            break
        out.append(p)
        left -= length
        if left <= 1e-12:  # the lookahead ends at this waypoint (up to rounding)
            break
    return np.array(out)


def closest_approach_m(polyline: np.ndarray, x: float, y: float) -> float:
    """The smallest distance from ``(x, y)`` to a polyline of shape (k, 2), metres."""
    c = np.array([x, y], dtype=np.float64)
    if len(polyline) == 1:
        return float(np.linalg.norm(polyline[0] - c))
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    den = np.sum(ab * ab, axis=1)
    t = np.clip(np.sum((c - a) * ab, axis=1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - c, axis=1)))


def first_conflict(ahead: np.ndarray, radius_m: float, others: Iterable[Disc],
                   margin_m: float) -> Disc | None:
    """The disc that the motion along ``ahead`` (``path_ahead``) comes too close to, nearest
    first, or None when the motion is clear.

    Too close: within ``radius_m + disc.radius_m + margin_m`` at some point of ``ahead`` and
    closer than at ``ahead[0]`` (where the robot is now).
    """
    here = ahead[0]
    # every point of the motion lies within its path length of here: a disc farther than
    # that plus ``need`` cannot be reached (20 robots on a floor: most of them, every step)
    reach_m = float(np.sum(np.hypot(*np.diff(ahead, axis=0).T))) if len(ahead) > 1 else 0.0
    worst: tuple[float, Disc] | None = None
    for d in others:
        need = radius_m + d.radius_m + margin_m
        now_m = math.hypot(here[0] - d.x, here[1] - d.y)
        if now_m - reach_m >= need:
            continue
        closest = closest_approach_m(ahead, d.x, d.y)
        if closest < need and closest < now_m - CLOSER_EPS_M:
            if worst is None or closest < worst[0]:
                worst = (closest, d)
    return None if worst is None else worst[1]


__all__ = ["CLOSER_EPS_M", "Disc", "closest_approach_m", "first_conflict", "path_ahead"]
