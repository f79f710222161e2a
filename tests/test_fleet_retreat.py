"""Where a robot yields to (ccd_server.fleet.retreat)."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.fleet.retreat import find_retreat
from wsn_common.discs import dilate_disc
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid

R = 0.08
RES = 0.02
CLEAR = 2 * R + 0.06 + 0.05  # sum of radii + separation margin + retreat clearance


def _free(grid: Grid, boxes: list[tuple[float, float, float, float]], radius_m: float = R) -> np.ndarray:
    """Configuration space of a disc in the union of boxes (x0, y0, x1, y1): True where its centre fits."""
    X, Y = grid.world_points()
    room = np.zeros(grid.shape, dtype=bool)
    for x0, y0, x1, y1 in boxes:
        room |= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    return ~dilate_disc(~room, radius_m / grid.resolution_m, outside=True)


def _sweep(a: tuple[float, float], b: tuple[float, float], n: int = 81) -> np.ndarray:
    f = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(a) * (1 - f) + np.asarray(b) * f


def _on_free(free: np.ndarray, grid: Grid, path: np.ndarray) -> bool:
    """Every point along the polyline (after its first) lies on the free raster."""
    for a, b in zip(path[:-1], path[1:]):
        for f in np.linspace(0.0, 1.0, 50)[1:]:
            r, c = grid.point_index(*(a * (1 - f) + b * f))
            if not free[r, c]:
                return False
    return True


GRID = Grid(width_m=6.0, height_m=1.6, cell_m=0.2, resolution_m=RES)
CORRIDOR = (0.1, 0.4, 5.9, 0.88)   # 0.48 m wide: three robot widths
POCKET = (3.0, 0.88, 3.44, 1.5)    # a side bay above it


def test_retreat_goes_into_the_side_pocket() -> None:
    free = _free(GRID, [CORRIDOR, POCKET])
    other_path = _sweep((0.5, 0.64), (5.5, 0.64))  # the robot yielded to drives the whole corridor
    xy = (4.2, 0.64)
    ret = find_retreat(free, GRID, xy, other_path, np.full(len(other_path), CLEAR), 4.0)
    assert ret is not None
    tx, ty = ret.target_xy
    assert POCKET[0] < tx < POCKET[2] and ty > POCKET[1], "the only clear place is the pocket"
    assert np.hypot(*(other_path - ret.target_xy).T).min() >= CLEAR
    np.testing.assert_allclose(ret.path_xy[0], xy)
    np.testing.assert_allclose(ret.path_xy[-1], ret.target_xy)
    assert _on_free(free, GRID, ret.path_xy)
    assert 2 <= len(ret.path_xy) <= 5, "the BFS path is cut to its turning points"
    # the nearest clear point: just as deep into the pocket as the clearance needs
    assert ty - 0.64 == pytest.approx(CLEAR, abs=2 * RES)


def test_kept_target_is_reused_while_clear() -> None:
    free = _free(GRID, [CORRIDOR, POCKET])
    other_path = _sweep((0.5, 0.64), (5.5, 0.64))
    lim = np.full(len(other_path), CLEAR)
    first = find_retreat(free, GRID, (4.2, 0.64), other_path, lim, 4.0)
    assert first is not None
    deeper = (3.22, 1.3)  # a clear point farther than the nearest one
    kept = find_retreat(free, GRID, (3.9, 0.64), other_path, lim, 4.0, keep_target_xy=deeper)
    assert kept is not None and np.allclose(kept.target_xy, deeper, atol=RES)
    # a kept target that is no longer clear is replaced by the nearest clear point
    blocked = np.vstack([other_path, [deeper]])
    moved = find_retreat(free, GRID, (3.9, 0.64), blocked, np.full(len(blocked), CLEAR), 4.0,
                         keep_target_xy=deeper)
    assert moved is not None and np.hypot(*np.subtract(moved.target_xy, deeper)) >= CLEAR


def test_no_retreat_in_a_narrow_dead_end() -> None:
    grid = Grid(width_m=4.0, height_m=1.0, cell_m=0.2, resolution_m=RES)
    free = _free(grid, [(0.1, 0.4, 3.9, 0.6)])  # 0.2 m wide: a disc of radius 0.08 barely fits
    assert free.any()
    rows = np.flatnonzero(free.any(axis=1))
    assert len(rows) <= 2
    other_path = _sweep((0.3, 0.5), (3.7, 0.5))
    ret = find_retreat(free, grid, (2.0, 0.5), other_path, np.full(len(other_path), CLEAR), 4.0)
    assert ret is None


def test_search_radius_bounds_the_retreat() -> None:
    free = _free(GRID, [CORRIDOR, POCKET])
    other_path = _sweep((0.5, 0.64), (5.8, 0.64))  # to the corridor's end: only the pocket is clear
    lim = np.full(len(other_path), CLEAR)
    assert find_retreat(free, GRID, (5.5, 0.64), other_path, lim, 4.0) is not None
    assert find_retreat(free, GRID, (5.5, 0.64), other_path, lim, 1.0) is None  # the pocket is 2.3 m away


def test_bad_input_is_refused() -> None:
    free = _free(GRID, [CORRIDOR])
    with pytest.raises(PlanningError):
        find_retreat(free[:, :-1], GRID, (1.0, 0.64), np.zeros((1, 2)), np.ones(1), 1.0)
    with pytest.raises(PlanningError):
        find_retreat(free, GRID, (1.0, 0.64), np.zeros((2, 2)), np.ones(1), 1.0)
