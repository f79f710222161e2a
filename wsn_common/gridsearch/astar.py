"""Plain A* from scratch on the planners' graph (:mod:`wsn_common.gridsearch.edges`): the
reference that D* Lite must agree with, and a baseline in the benchmarks."""

from __future__ import annotations

import numpy as np
from numba import njit

from wsn_common.gridsearch.edges import DIR_COL, DIR_ROW, edge_cost, octile
from wsn_common.gridsearch.plans import NoPath, Plan
from wsn_common.gridsearch.raster import as_flat_costs, inside
from wsn_common.gridsearch.waypoints import DEFAULT_COST_TOLERANCE, make_plan
from wsn_common.protocol import NoPathDetail

# ---- binary heap of (key1, key2, point) rows, lazy deletion ---------------------------------


@njit(cache=True)
def _heap_less(heap, i, j):
    return heap[i, 0] < heap[j, 0] or (heap[i, 0] == heap[j, 0] and heap[i, 1] < heap[j, 1])


@njit(cache=True)
def _heap_swap(heap, i, j):
    for k in range(3):
        t = heap[i, k]
        heap[i, k] = heap[j, k]
        heap[j, k] = t


@njit(cache=True)
def _sift_up(heap, i):
    while i > 0:
        p = (i - 1) >> 1
        if _heap_less(heap, i, p):
            _heap_swap(heap, i, p)
            i = p
        else:
            break


@njit(cache=True)
def _sift_down(heap, i, size):
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        m = left
        if left + 1 < size and _heap_less(heap, left + 1, left):
            m = left + 1
        if _heap_less(heap, m, i):
            _heap_swap(heap, i, m)
            i = m
        else:
            break


@njit(cache=True)
def _heap_push(heap, size, k1, k2, node):
    """Push; returns the (possibly reallocated) heap. The caller increments its size."""
    if size >= heap.shape[0]:
        bigger = np.empty((2 * heap.shape[0], 3))
        bigger[:size] = heap[:size]
        heap = bigger
    heap[size, 0] = k1
    heap[size, 1] = k2
    heap[size, 2] = node
    _sift_up(heap, size)
    return heap


@njit(cache=True)
def _heap_pop(heap, size):
    """Drop the root; returns the new size."""
    size -= 1
    if size > 0:
        for k in range(3):
            heap[0, k] = heap[size, k]
        _sift_down(heap, 0, size)
    return size


# ---- the search ------------------------------------------------------------------------------


@njit(cache=True)
def _astar(w, lethal, start, goal, rows, cols, res, hscale):
    """Plain A* from scratch on flat ``w``, ``lethal``. Returns (flat path, cost, expanded, found)."""
    n = rows * cols
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.uint8)
    heap = np.empty((1024, 3))
    size = 0
    g[start] = 0.0
    goal_r = goal // cols
    goal_c = goal % cols
    heap = _heap_push(heap, size, octile(start // cols - goal_r, start % cols - goal_c, hscale), 0.0, start)
    size += 1
    expanded = 0
    found = False
    while size > 0:
        u = int(heap[0, 2])
        size = _heap_pop(heap, size)
        if closed[u]:
            continue
        closed[u] = 1
        expanded += 1
        if u == goal:
            found = True
            break
        ru = u // cols
        cu = u % cols
        wu = np.inf if lethal[u] else w[u]
        for d in range(8):
            rv = ru + DIR_ROW[d]
            cv = cu + DIR_COL[d]
            if rv < 0 or rv >= rows or cv < 0 or cv >= cols:
                continue
            v = rv * cols + cv
            if closed[v]:
                continue
            side_a = ru * cols + cv  # for an orthogonal step these are v and u themselves
            side_b = rv * cols + cu
            c = edge_cost(wu, np.inf if lethal[v] else w[v], np.inf if lethal[side_a] else w[side_a],
                          np.inf if lethal[side_b] else w[side_b], (d & 1) == 1, res)
            if c == np.inf:
                continue
            gv = g[u] + c
            if gv < g[v]:
                g[v] = gv
                parent[v] = u
                h = octile(rv - goal_r, cv - goal_c, hscale)
                heap = _heap_push(heap, size, gv + h, h, v)
                size += 1
    if not found:
        return np.empty(0, dtype=np.int64), np.inf, expanded, False
    k = 1
    v = goal
    while v != start:
        v = parent[v]
        k += 1
    path = np.empty(k, dtype=np.int64)
    v = goal
    for i in range(k - 1, -1, -1):
        path[i] = v
        v = parent[v]
    return path, g[goal], expanded, True


def astar(weight: np.ndarray, lethal: np.ndarray, start_rc: tuple[int, int], goal_rc: tuple[int, int],
          resolution_m: float = 1.0, cost_tolerance: float = DEFAULT_COST_TOLERANCE) -> Plan | NoPath:
    """Plain A* from scratch on the same graph as :class:`~wsn_common.gridsearch.IncrementalPlanner`.

    Parameters
    ----------
    weight : np.ndarray
        (rows, cols) float64 node weights, > 0.
    lethal : np.ndarray
        (rows, cols) bool.
    start_rc, goal_rc : (int, int)
        Raster (row, col), row 0 = top.
    resolution_m : float
        Raster spacing, metres (edge lengths).
    cost_tolerance : float
        Waypoint shortcut tolerance (``cfg.planner.waypoint_cost_tolerance``).

    Raises
    ------
    PlanningError
        Bad cost arrays (see :func:`~wsn_common.gridsearch.raster.as_flat_costs`).
    """
    w, leth, shape = as_flat_costs(weight, lethal)
    start_rc = (int(start_rc[0]), int(start_rc[1]))
    goal_rc = (int(goal_rc[0]), int(goal_rc[1]))
    if not (inside(start_rc, shape) and inside(goal_rc, shape)):
        return NoPath(NoPathDetail.OUTSIDE)
    s = start_rc[0] * shape[1] + start_rc[1]
    t = goal_rc[0] * shape[1] + goal_rc[1]
    if leth[s]:
        return NoPath(NoPathDetail.START_LETHAL)
    if leth[t]:
        return NoPath(NoPathDetail.GOAL_LETHAL)
    hscale = float(resolution_m) * float(w.min())
    path, cost, expanded, found = _astar(w, leth, s, t, shape[0], shape[1], float(resolution_m), hscale)
    if not found:
        return NoPath(NoPathDetail.UNREACHABLE, int(expanded))
    path_rc = np.stack([path // shape[1], path % shape[1]], axis=1).astype(np.int64)
    return make_plan(path_rc, cost, expanded, w, leth, shape[1], 0, float(resolution_m), cost_tolerance)
