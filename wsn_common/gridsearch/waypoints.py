"""Waypoints: the few points of a raster path a robot steers between.

Theory of operation: the raster path is cut at its turning points, then turning points are
dropped greedily (string pulling) from the current anchor a: turning point ``t_k`` is dropped
when the straight segment from a to ``t_{k+1}`` (i) has a supercover (every raster point the
segment touches, both points at an exact corner crossing) with no lethal point and (ii) costs at
most ``(1 + cost_tolerance)`` times the raster path from a to ``t_{k+1}``, where the segment's
cost is its Euclidean length times the mean weight of its supercover points. The tolerance
comes from ``cfg.planner.waypoint_cost_tolerance``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from wsn_common.config import PlannerConfig
from wsn_common.gridsearch.edges import edge_cost
from wsn_common.gridsearch.plans import Plan
from wsn_common.gridsearch.raster import writable

DEFAULT_COST_TOLERANCE: float = PlannerConfig.model_fields["waypoint_cost_tolerance"].default
"""``cfg.planner.waypoint_cost_tolerance``'s default, for callers without a config."""


@njit(cache=True)
def _walk_step(r, c, ir, ic, nr, nc, sr, sc):
    """One step of the supercover walk from (r, c), ``ir``/``ic`` of ``nr``/``nc`` row/column
    steps taken: (exact corner, next r, next c, ir, ic). Through an exact corner the side points
    (r + sr, c) and (r, c + sc) are touched too, and the walk moves diagonally."""
    dec = (1 + 2 * ic) * nr - (1 + 2 * ir) * nc
    if dec == 0:
        return True, r + sr, c + sc, ir + 1, ic + 1
    if dec < 0:
        return False, r, c + sc, ir, ic + 1
    return False, r + sr, c, ir + 1, ic


@njit(cache=True)
def _segment(r0, c0, r1, c1, w, lethal, cols):
    """Supercover walk from point (r0, c0) to (r1, c1): (touches a lethal point, mean weight)."""
    nr = abs(r1 - r0)
    nc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    r = r0
    c = c0
    total = w[r * cols + c]
    count = 1
    if lethal[r * cols + c]:
        return True, 0.0
    ir = 0
    ic = 0
    while ir < nr or ic < nc:
        corner, r2, c2, ir, ic = _walk_step(r, c, ir, ic, nr, nc, sr, sc)
        if corner:
            a = (r + sr) * cols + c
            b = r * cols + c + sc
            if lethal[a] or lethal[b]:
                return True, 0.0
            total += w[a] + w[b]
            count += 2
        r = r2
        c = c2
        p = r * cols + c
        if lethal[p]:
            return True, 0.0
        total += w[p]
        count += 1
    return False, total / count


@njit(cache=True)
def _waypoints(path_rc, w, lethal, cols, off, res, tol):
    """Indices into ``path_rc`` of the kept waypoints (see the module docstring).

    ``path_rc``: (k, 2) raster (row, col); point (r, c) is ``(r + off) * cols + c + off`` in the
    flat ``w`` and ``lethal`` (off = 1 and cols = the padded width for the planner's state).
    """
    k = len(path_rc)
    rr = np.empty(k, dtype=np.int64)
    cc = np.empty(k, dtype=np.int64)
    for i in range(k):
        rr[i] = path_rc[i, 0] + off
        cc[i] = path_rc[i, 1] + off
    prefix = np.zeros(k)  # raster path cost from the start to each point
    for i in range(1, k):
        wa = w[rr[i - 1] * cols + cc[i - 1]]
        wb = w[rr[i] * cols + cc[i]]
        diagonal = rr[i] != rr[i - 1] and cc[i] != cc[i - 1]
        prefix[i] = prefix[i - 1] + edge_cost(wa, wb, wa, wb, diagonal, res)  # a passable path
    turns = np.empty(k, dtype=np.int64)
    nt = 0
    turns[nt] = 0
    nt += 1
    for i in range(1, k - 1):
        if rr[i] - rr[i - 1] != rr[i + 1] - rr[i] or cc[i] - cc[i - 1] != cc[i + 1] - cc[i]:
            turns[nt] = i
            nt += 1
    if k > 1:
        turns[nt] = k - 1
        nt += 1
    keep = np.empty(nt, dtype=np.int64)
    nk = 0
    keep[nk] = 0
    nk += 1
    a = 0
    t = 1
    while t < nt - 1:
        ia = turns[a]
        ib = turns[t + 1]
        hit, mean_w = _segment(rr[ia], cc[ia], rr[ib], cc[ib], w, lethal, cols)
        length = res * np.sqrt(float((rr[ib] - rr[ia]) ** 2 + (cc[ib] - cc[ia]) ** 2))
        if hit or length * mean_w > (1.0 + tol) * (prefix[ib] - prefix[ia]):
            keep[nk] = turns[t]
            nk += 1
            a = t
        t += 1
    if nt > 1:
        keep[nk] = turns[nt - 1]
        nk += 1
    return keep[:nk].copy()


def waypoints(path_rc: np.ndarray, weight: np.ndarray, lethal: np.ndarray, resolution_m: float = 1.0,
              cost_tolerance: float = DEFAULT_COST_TOLERANCE) -> np.ndarray:
    """Turning points of a raster path kept by the shortcut rule (module docstring).

    Parameters
    ----------
    path_rc : np.ndarray
        (k, 2) int raster path, 8-connected, k >= 1.
    weight, lethal : np.ndarray
        The costs the path was planned on, shape (rows, cols).
    resolution_m : float
        Raster spacing, metres.
    cost_tolerance : float
        Allowed relative cost increase of a shortcut (``cfg.planner.waypoint_cost_tolerance``).

    Returns
    -------
    np.ndarray
        (m, 2) int64 rows of ``path_rc``, first the start, last the goal.
    """
    path_rc = np.ascontiguousarray(path_rc, dtype=np.int64)
    keep = _waypoints(path_rc, writable(weight, np.float64).ravel(), writable(lethal, bool).ravel(),
                      weight.shape[1], 0, float(resolution_m), float(cost_tolerance))
    return path_rc[keep]


@njit(cache=True)
def _polyline_supercover(wp_rc):
    """The walk of ``_segment`` along every segment of ``wp_rc``, each point once per visit."""
    n = len(wp_rc)
    bound = 1
    for i in range(1, n):
        bound += 2 * (abs(wp_rc[i, 0] - wp_rc[i - 1, 0]) + abs(wp_rc[i, 1] - wp_rc[i - 1, 1]))
    out = np.empty((bound, 2), dtype=np.int64)
    out[0, 0] = wp_rc[0, 0]
    out[0, 1] = wp_rc[0, 1]
    m = 1
    for i in range(1, n):
        r = wp_rc[i - 1, 0]
        c = wp_rc[i - 1, 1]
        nr = abs(wp_rc[i, 0] - r)
        nc = abs(wp_rc[i, 1] - c)
        sr = 1 if wp_rc[i, 0] > r else -1
        sc = 1 if wp_rc[i, 1] > c else -1
        ir = 0
        ic = 0
        while ir < nr or ic < nc:
            corner, r2, c2, ir, ic = _walk_step(r, c, ir, ic, nr, nc, sr, sc)
            if corner:
                out[m, 0] = r + sr
                out[m, 1] = c
                out[m + 1, 0] = r
                out[m + 1, 1] = c + sc
                m += 2
            r = r2
            c = c2
            out[m, 0] = r
            out[m, 1] = c
            m += 1
    return out[:m].copy()


def polyline_supercover(waypoints_rc: np.ndarray) -> np.ndarray:
    """Every raster point the straight segments between consecutive waypoints touch, in order
    from the first waypoint: what a robot steering between the waypoints drives over, which can
    lie metres from the raster path they were cut from (a long segment at a slant replaces a
    diagonal run and a straight run). The waypoint rule kept each segment clear of lethal points
    (both side points of an exact corner crossing included); an obstacle that appears later is
    on the robot's way exactly when it is on these points. (k, 2) int64."""
    return _polyline_supercover(np.ascontiguousarray(np.asarray(waypoints_rc).reshape(-1, 2), dtype=np.int64))


def make_plan(path_rc, cost, expanded, w, lethal, cols, off, res, tol) -> Plan:
    """Waypoints (``w``, ``lethal`` flat, point (r, c) at ``(r + off) * cols + c + off``) and the Plan."""
    keep = _waypoints(path_rc, w, lethal, cols, off, res, tol)
    return Plan(path_rc=path_rc, cost=float(cost), waypoints_rc=path_rc[keep], expanded=int(expanded))
