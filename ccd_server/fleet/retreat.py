"""Where a robot yields to: the nearest point of its free raster clear of the others' sweep.

Theory of operation: a breadth-first search over the robot's free raster (its configuration
space: True where its centre may be), 8-connected without cutting corners (a diagonal step
needs both orthogonal neighbours free, the planners' rule), from the robot's raster point (which
may itself be unfree: a robot pushed into its inflation still gets out). A point is *clear*
when it keeps its distance from every point to avoid (the positions of the reserved schedules,
and the paths of the robots yielded to): ``|p - q_k| >= clear_m[k]``. The answer is, among the
clear points of the first BFS layer that has any, the one nearest (Euclidean) to the robot; or
a target kept from an earlier round, when it is still clear and reachable (no jitter). The path
to it is the BFS path cut to its string-pulled turning points
(:func:`wsn_common.gridsearch.waypoints` on unit weights), starting at the robot's exact xy.
The search stops after ``max_radius_m`` of layers: a retreat farther away is none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid
from wsn_common.gridsearch import rc_to_xy, waypoints

_DR = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
_DC = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)


@njit(cache=True)
def _point_clear(x, y, Q, lim2):
    for k in range(Q.shape[0]):
        dx = x - Q[k, 0]
        dy = y - Q[k, 1]
        if dx * dx + dy * dy < lim2[k]:
            return False
    return True


@njit(cache=True)
def _bfs(free, start_r, start_c, target, Q, lim2, res, height, max_layers, dr, dc):
    """BFS (module docstring). Returns (chosen flat index or -1, parent array (flat, -1 unseen,
    the start is its own parent)). ``target`` >= 0: stop there if reached (and clear), -1: the
    nearest clear point."""
    rows, cols = free.shape
    n = rows * cols
    parent = np.full(n, -1, dtype=np.int64)
    layer = np.zeros(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    start = start_r * cols + start_c
    parent[start] = start
    queue[0] = start
    head = 0
    tail = 1
    best = -1
    best_d2 = np.inf
    best_layer = -1
    while head < tail:
        u = queue[head]
        head += 1
        if best_layer >= 0 and layer[u] > best_layer:
            break
        r = u // cols
        c = u % cols
        x = (c + 0.5) * res
        y = height - (r + 0.5) * res
        if target >= 0:
            if u == target:
                return u, parent
        elif _point_clear(x, y, Q, lim2):
            sx = (start_c + 0.5) * res
            sy = height - (start_r + 0.5) * res
            d2 = (x - sx) ** 2 + (y - sy) ** 2
            if d2 < best_d2:
                best = u
                best_d2 = d2
                best_layer = layer[u]
        if layer[u] >= max_layers:
            continue
        for d in range(8):
            r2 = r + dr[d]
            c2 = c + dc[d]
            if r2 < 0 or r2 >= rows or c2 < 0 or c2 >= cols or not free[r2, c2]:
                continue
            if d % 2 == 1 and not (free[r + dr[d], c] and free[r, c + dc[d]]):
                continue  # no corner cutting
            v = r2 * cols + c2
            if parent[v] >= 0:
                continue
            parent[v] = u
            layer[v] = layer[u] + 1
            queue[tail] = v
            tail += 1
    return best, parent


@dataclass(frozen=True)
class Retreat:
    """A retreat: ``target_xy`` (a raster point's centre) and the polyline from the robot to it."""

    target_xy: tuple[float, float]
    path_xy: np.ndarray


def find_retreat(free: np.ndarray, grid: Grid, xy: tuple[float, float], avoid_xy: np.ndarray,
                 clear_m: np.ndarray, max_radius_m: float,
                 keep_target_xy: tuple[float, float] | None = None) -> Retreat | None:
    """The retreat of a robot at ``xy`` (module docstring), or None when there is none.

    Parameters
    ----------
    free : np.ndarray
        (rows, cols) bool, True where the robot's centre may be.
    grid : Grid
        Raster <-> metres.
    avoid_xy, clear_m : np.ndarray
        (m, 2) points to stay away from and (m,) the distance to keep from each, metres.
    max_radius_m : float
        How far (in BFS layers of one raster spacing) the search goes.
    keep_target_xy : (float, float) | None
        A target from an earlier round: kept when it is still clear and reachable.
    """
    free_b = np.ascontiguousarray(free, dtype=np.bool_)
    if free_b.shape != grid.shape:
        raise PlanningError(f"free raster has shape {free_b.shape}, the grid {grid.shape}")
    Q = np.ascontiguousarray(np.asarray(avoid_xy, dtype=np.float64).reshape(-1, 2))
    lim = np.asarray(clear_m, dtype=np.float64).reshape(-1)
    if len(lim) != len(Q):
        raise PlanningError("one clearance per avoided point")
    lim2 = np.ascontiguousarray(np.maximum(lim, 0.0) ** 2)
    res = float(grid.resolution_m)
    sr, sc = grid.point_index(xy[0], xy[1])
    layers = max(int(np.ceil(max_radius_m / res)), 1)
    found = -1
    parent = np.zeros(0, dtype=np.int64)
    if keep_target_xy is not None:
        tx, ty = keep_target_xy
        if bool(_point_clear(tx, ty, Q, lim2)):
            tr, tc = grid.point_index(tx, ty)
            found, parent = _bfs(free_b, int(sr), int(sc), int(tr) * grid.shape[1] + int(tc), Q, lim2,
                                 res, float(grid.height_m), layers, _DR, _DC)
    if found < 0:
        found, parent = _bfs(free_b, int(sr), int(sc), -1, Q, lim2, res, float(grid.height_m), layers, _DR, _DC)
    if found < 0:
        return None
    cols = grid.shape[1]
    chain = [int(found)]
    while parent[chain[-1]] != chain[-1]:
        chain.append(int(parent[chain[-1]]))
    path_rc = np.array([(v // cols, v % cols) for v in reversed(chain)], dtype=np.int64)
    keep_rc = waypoints(path_rc, np.ones(grid.shape), ~free_b, res)
    pts = rc_to_xy(grid, keep_rc)
    target = (float(pts[-1, 0]), float(pts[-1, 1]))
    start = np.asarray(xy, dtype=np.float64).reshape(1, 2)
    path = np.vstack([start, pts[1:]]) if len(pts) > 1 else np.vstack([start, pts])
    step = np.hypot(*np.diff(path, axis=0).T)
    path = path[np.concatenate([[True], step > 1e-9])]
    return Retreat(target, path)


__all__ = ["Retreat", "find_retreat"]
