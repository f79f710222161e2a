"""The graph every planner searches: 8-connected raster points, one edge-cost rule, one heuristic.

The edge between 8-neighbours a and b costs ``length * (weight[a] + weight[b]) / 2`` with
``length = res`` (orthogonal) or ``res * sqrt(2)`` (diagonal). No edge touches a lethal point,
and a diagonal edge exists only when both points orthogonally adjacent to it (its *sides*) are
non-lethal: no corner cutting. The graph is undirected.

:func:`edge_cost` is that rule, and the only place it is written: D* Lite, A*, the path
read-out, the waypoint cost prefix and :func:`path_cost` all call it (numba compiles it into
the kernels; from Python it is an ordinary call). Lethal points enter as weight ``inf``.
:func:`octile` is the distance both searches use as their heuristic.

Caching caveat: numba's on-disk cache (``cache=True``) keys a kernel on its own source file only.
The kernels in the sibling modules compile these functions into themselves, so after editing
this file delete the package's ``__pycache__/*.nbi`` and ``*.nbc`` files, or the other modules'
cached kernels keep the old rule.
"""

from __future__ import annotations

import numpy as np
from numba import njit

SQRT2 = 1.4142135623730951  # length of a diagonal step, in raster spacings
_SQRT2_MINUS_1 = 0.41421356237309515

DIR_ROW = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
"""Row step of the 8 directions, clockwise from up; odd directions are the diagonals."""
DIR_COL = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
"""Column step of the 8 directions (see :data:`DIR_ROW`)."""


@njit(cache=True)
def edge_cost(w_a, w_b, w_side_a, w_side_b, diagonal, resolution_m):
    """Cost of the edge between 8-neighbours a and b; inf when there is no such edge.

    Parameters
    ----------
    w_a, w_b : float
        Weights of the two end points, inf for a lethal point.
    w_side_a, w_side_b : float
        Weights of the two side points of a diagonal step (inf for lethal: the step would cut
        that corner). For an orthogonal step pass the end points' weights (the "sides" of an
        orthogonal step are its ends), likewise for a path already known to be passable.
    diagonal : bool
        Whether a and b differ in both row and column.
    resolution_m : float
        Raster spacing, metres.

    Returns
    -------
    float
        Metres x weight.
    """
    if w_a == np.inf or w_b == np.inf or w_side_a == np.inf or w_side_b == np.inf:
        return np.inf
    if diagonal:
        return resolution_m * SQRT2 * (w_a + w_b) * 0.5
    return resolution_m * (w_a + w_b) * 0.5


@njit(cache=True)
def octile(d_row, d_col, scale):
    """Octile distance of a raster offset (rows, cols) times ``scale``.

    The length of the shortest 8-connected walk over ``d_row`` rows and ``d_col`` columns, in
    raster spacings: ``max + (sqrt(2) - 1) * min`` of the absolute offsets.
    """
    dr = abs(d_row)
    dc = abs(d_col)
    if dr < dc:
        return scale * (dc + _SQRT2_MINUS_1 * dr)
    return scale * (dr + _SQRT2_MINUS_1 * dc)


@njit(cache=True)
def _step_costs(w, diagonal, resolution_m):
    """Edge costs along a passable path: ``w`` (k,) weights of its points, ``diagonal`` (k-1,)."""
    out = np.empty(len(diagonal))
    for i in range(len(diagonal)):
        out[i] = edge_cost(w[i], w[i + 1], w[i], w[i + 1], diagonal[i], resolution_m)
    return out


def path_cost(path_rc: np.ndarray, weight: np.ndarray, lethal: np.ndarray, resolution_m: float) -> float:
    """Cost of a raster path on given costs, by :func:`edge_cost` (inf if it crosses a lethal point).

    Parameters
    ----------
    path_rc : np.ndarray
        (k, 2) int raster (row, col). Consecutive points are meant to be 8-neighbours; a step
        changing row and column by 2 in total counts as diagonal, any other as orthogonal. The
        corner rule is not checked (only the path's own points).
    weight, lethal : np.ndarray
        (rows, cols) float weights and bool lethal flags.
    resolution_m : float
        Raster spacing, metres.

    Returns
    -------
    float
        Metres x weight; 0 for fewer than 2 points.
    """
    p = np.asarray(path_rc, dtype=np.int64).reshape(-1, 2)
    if p.shape[0] == 0:
        return 0.0
    if lethal[p[:, 0], p[:, 1]].any():
        return float("inf")
    if p.shape[0] == 1:
        return 0.0
    diagonal = np.abs(np.diff(p, axis=0)).sum(axis=1) == 2
    w = np.ascontiguousarray(weight[p[:, 0], p[:, 1]], dtype=np.float64)
    return float(np.sum(_step_costs(w, diagonal, float(resolution_m))))
