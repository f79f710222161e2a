"""Distances between robots: the hard separation guard on a plan, and the separation of schedules.

The guard is the last line of defence, independent of the reservations: whatever the schedule
said, a plan sent never takes a robot, within its first ``lookahead_m``, closer to another
robot's *current* disc than ``r + r_other + margin``, and never closer than it is now to a robot
already nearer than that (so a robot too close may back away, never approach). It is exact on
the polyline's segments (a quadratic per segment and robot), not sampled.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import combinations

import numpy as np

from wsn_common.errors import PlanningError

_EPS_M = 1e-9


def _first_entry(a: np.ndarray, b: np.ndarray, o: np.ndarray, limit: float) -> float | None:
    """Smallest u in [0, 1] where the point a + u (b - a) gets strictly inside the disc
    ``|p - o| < limit``, or None. ``a`` itself is at least ``limit`` away (up to rounding)."""
    v = b - a
    w = a - o
    vv = float(v @ v)
    if vv <= 0.0:
        return None
    wv = float(w @ v)
    if float(np.sqrt(w @ w)) - limit <= _EPS_M:  # starts on the boundary: enters iff it heads in
        return 0.0 if wv < -_EPS_M * np.sqrt(vv) else None
    c = float(w @ w) - limit * limit
    disc = wv * wv - vv * c
    if disc <= 0.0:
        return None  # the segment's line misses the open disc (or only touches it)
    root = np.sqrt(disc)
    u1 = (-wv - root) / vv
    u2 = (-wv + root) / vv
    if u2 <= 0.0 or u1 >= 1.0:
        return None
    return max(u1, 0.0)


def guard_path(xy: tuple[float, float], path_xy: np.ndarray, radius_m: float,
               others: Sequence[tuple[tuple[float, float], float]], margin_m: float,
               lookahead_m: float) -> np.ndarray:
    """The hard safety rule (module docstring): ``path_xy`` cut where it first breaks it.

    Parameters
    ----------
    xy : (float, float)
        The robot's position now; the path is driven from here (prepended when the path starts
        elsewhere).
    path_xy : np.ndarray
        (k, 2) polyline, metres.
    radius_m : float
        The robot's radius.
    others : sequence of ((x, y), radius_m)
        The other robots' current discs.
    margin_m, lookahead_m : float
        ``fleet.guard_margin_m`` and ``fleet.guard_lookahead_m``.

    Returns
    -------
    np.ndarray
        The path up to the first point (within ``lookahead_m`` of arc length) where the disc
        would enter the forbidden zone of another robot; the whole path when there is none;
        ``[xy]`` alone when its first move already does.
    """
    p = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    start = np.asarray(xy, dtype=np.float64)
    if len(p) == 0 or np.hypot(*(p[0] - start)) > _EPS_M:
        p = np.vstack([start, p])
    if not others or len(p) < 2:
        return p.copy()
    centres = np.array([o[0] for o in others], dtype=np.float64).reshape(-1, 2)
    need = radius_m + np.array([o[1] for o in others], dtype=np.float64) + margin_m
    now = np.hypot(centres[:, 0] - start[0], centres[:, 1] - start[1])
    limit = np.minimum(need, now)  # a robot already too close: only not closer than now
    s0 = 0.0
    for k in range(len(p) - 1):
        a, b = p[k], p[k + 1]
        seg = float(np.hypot(*(b - a)))
        if s0 > lookahead_m:
            break
        first: float | None = None
        for j in range(len(centres)):
            u = _first_entry(a, b, centres[j], float(limit[j]))
            if u is not None and (first is None or u < first):
                first = u
        if first is not None and s0 + first * seg <= lookahead_m:
            if s0 + first * seg <= _EPS_M:
                return start.reshape(1, 2).copy()
            return np.vstack([p[:k + 1], a + first * (b - a)])
        s0 += seg
    return p.copy()


def min_separation(schedules: Mapping[str, np.ndarray], radii: Mapping[str, float]) -> float:
    """Smallest ``distance - r_i - r_j`` over pairs, steps and half-steps (linear between
    steps) of schedules of equal length (n, 2); +inf for fewer than two robots."""
    ids = sorted(schedules)
    if len(ids) < 2:
        return float("inf")
    arrs = [np.asarray(schedules[i], dtype=np.float64).reshape(-1, 2) for i in ids]
    if len({len(a) for a in arrs}) != 1:
        raise PlanningError("schedules of different lengths")
    x = np.stack(arrs)  # (n, T, 2)
    mid = 0.5 * (x[:, 1:] + x[:, :-1])
    both = np.concatenate([x, mid], axis=1)
    best = float("inf")
    for a, b in combinations(range(len(ids)), 2):
        d = np.hypot(*(both[a] - both[b]).T)
        best = min(best, float(d.min()) - radii[ids[a]] - radii[ids[b]])
    return best


__all__ = ["guard_path", "min_separation"]
