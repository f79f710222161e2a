"""Geometry conventions: the paper's cell IDs, the fine raster (row 0 = top), sensor layouts."""

from __future__ import annotations

import numpy as np
import pytest

from wsn_common.config import AreaConfig, SensorLayoutConfig, SensorModelConfig, SensorPlacement, config_from_dict
from wsn_common.errors import ConfigError, PlanningError
from wsn_common.geometry import Grid, SensorArray, build_sensor_array, scenario_sensors

PAPER = Grid.from_config(AreaConfig())  # 5 m x 5 m, 20 x 20 cells of 0.25 m, 200 x 200 points
SMALL = Grid.from_config(AreaConfig(width_m=1.0, height_m=0.5))  # 4 cols x 2 rows of cells, 20 x 40 points
MODEL = SensorModelConfig()


# ---- sizes and cell IDs -------------------------------------------------------------------------------


def test_sizes():
    assert (PAPER.n_cell_cols, PAPER.n_cell_rows, PAPER.n_cells) == (20, 20, 400)
    assert PAPER.points_per_cell == 10 and PAPER.shape == (200, 200)
    assert (SMALL.n_cell_cols, SMALL.n_cell_rows, SMALL.shape) == (4, 2, (20, 40))


@pytest.mark.parametrize("cell,xy", [
    (1, (0.125, 4.875)),      # top-left
    (20, (4.875, 4.875)),     # top-right
    (381, (0.125, 0.125)),    # bottom-left
    (400, (4.875, 0.125)),    # bottom-right
    (22, (0.375, 4.625)),     # second row, second column
])
def test_paper_cell_ids(cell, xy):
    assert PAPER.cell_center(cell) == pytest.approx(xy)
    assert PAPER.cell_at(*xy) == cell


def test_cell_row_col_round_trip_vectorised():
    cells = np.arange(1, PAPER.n_cells + 1)
    r, c = PAPER.cell_row_col(cells)
    assert (r[0], c[0], r[19], c[19], r[380], c[380]) == (0, 0, 0, 19, 19, 0)
    np.testing.assert_array_equal(PAPER.cell_from_row_col(r, c), cells)
    x, y = PAPER.cell_center(cells)
    np.testing.assert_array_equal(PAPER.cell_at(x, y), cells)


@pytest.mark.parametrize("bad", [0, 401, -3])
def test_cell_out_of_range(bad):
    with pytest.raises(PlanningError, match="1..400"):
        PAPER.cell_center(bad)


def test_cell_bounds():
    assert PAPER.cell_bounds(1) == pytest.approx((0.0, 4.75, 0.25, 5.0))
    assert PAPER.cell_bounds(400) == pytest.approx((4.75, 0.0, 5.0, 0.25))


def test_cell_at_edges_belong_inside():
    # the far edges (x = width, y = 0) belong to the last column / bottom row
    assert PAPER.cell_at(5.0, 5.0) == 20
    assert PAPER.cell_at(0.0, 0.0) == 381
    assert PAPER.cell_at(5.0, 0.0) == 400
    # an inner edge belongs to the cell right of / below it
    assert PAPER.cell_at(0.25, 4.9) == 2
    assert PAPER.cell_at(0.1, 4.75) == 21
    with pytest.raises(PlanningError, match="outside"):
        PAPER.cell_at(5.01, 1.0)
    with pytest.raises(PlanningError, match="outside"):
        PAPER.cell_at(1.0, -0.01)


def test_contains():
    assert SMALL.contains(0.0, 0.0) and SMALL.contains(1.0, 0.5)
    assert not SMALL.contains(1.0001, 0.2) and not SMALL.contains(0.2, 0.5001)


# ---- fine raster ------------------------------------------------------------------------------------


def test_point_centres_row_zero_is_top():
    res = SMALL.resolution_m
    assert SMALL.point_xy(0, 0) == pytest.approx((0.5 * res, 0.5 - 0.5 * res))  # top-left point
    assert SMALL.point_xy(19, 39) == pytest.approx((1.0 - 0.5 * res, 0.5 * res))  # bottom-right
    assert SMALL.x_m[0] == pytest.approx(0.5 * res) and np.all(np.diff(SMALL.x_m) > 0)
    assert SMALL.y_m[0] == pytest.approx(0.5 - 0.5 * res) and np.all(np.diff(SMALL.y_m) < 0)
    X, Y = SMALL.world_points()
    assert X.shape == Y.shape == SMALL.shape
    assert (X[3, 7], Y[3, 7]) == pytest.approx(SMALL.point_xy(3, 7))


def test_point_index_point_xy_round_trip_every_point():
    rows, cols = PAPER.shape
    ii, jj = np.mgrid[0:rows, 0:cols]
    x, y = PAPER.point_xy(ii, jj)
    i2, j2 = PAPER.point_index(x, y)
    np.testing.assert_array_equal(i2, ii)
    np.testing.assert_array_equal(j2, jj)


def test_point_index_scalar_and_clipping():
    assert SMALL.point_index(0.0, 0.5) == (0, 0)  # top-left corner
    assert SMALL.point_index(1.0, 0.0) == (19, 39)  # bottom-right corner, clipped in
    assert SMALL.point_index(-5.0, 9.0) == (0, 0)
    i, j = SMALL.point_index(0.26, 0.24)
    assert isinstance(i, int) and (i, j) == (10, 10)


def test_cell_id_raster():
    ids = PAPER.cell_id_raster()
    assert ids.shape == (200, 200) and ids.dtype == np.int32
    assert (ids[0, 0], ids[0, -1], ids[-1, 0], ids[-1, -1]) == (1, 20, 381, 400)
    assert ids[9, 9] == 1 and ids[9, 10] == 2 and ids[10, 9] == 21  # 10 points per cell
    # agrees with cell_at at every point centre
    x, y = PAPER.world_points()
    np.testing.assert_array_equal(PAPER.cell_at(x, y), ids)
    # and cell_slice covers exactly the points of that cell
    sl = PAPER.cell_slice(22)
    assert np.all(ids[sl] == 22) and (ids == 22).sum() == ids[sl].size == 100


# ---- cell_corners layout -----------------------------------------------------------------------------


def test_cell_corners_ids_and_positions():
    s = build_sensor_array(SMALL, SensorLayoutConfig(), MODEL)
    assert len(s) == 4 * SMALL.n_cells == 32
    np.testing.assert_array_equal(s.ids, np.arange(32))
    # cell 6 = row 1 (bottom), col 1: x 0.25..0.5, y 0..0.25; ids 20..23 = TL, TR, BL, BR
    i = s.index_of([20, 21, 22, 23])
    np.testing.assert_allclose(s.x_m[i], [0.25, 0.5, 0.25, 0.5])
    np.testing.assert_allclose(s.y_m[i], [0.25, 0.25, 0.0, 0.0])
    np.testing.assert_allclose(s.heading_rad[i], [-np.pi / 4, -3 * np.pi / 4, np.pi / 4, 3 * np.pi / 4])
    np.testing.assert_allclose(s.aperture_rad, np.deg2rad(MODEL.aperture_deg))
    np.testing.assert_allclose(s.max_range_m, MODEL.max_range_m)


def test_cell_corners_headings_point_into_their_cell():
    s = build_sensor_array(PAPER, SensorLayoutConfig(), MODEL)
    cells = s.ids // 4 + 1
    step = 0.01  # a centimetre along the heading
    px = s.x_m + step * np.cos(s.heading_rad)
    py = s.y_m + step * np.sin(s.heading_rad)
    np.testing.assert_array_equal(PAPER.cell_at(px, py), cells)
    # and the heading is the diagonal: it points at the cell centre
    cx, cy = PAPER.cell_center(cells)
    np.testing.assert_allclose(np.arctan2(cy - s.y_m, cx - s.x_m), s.heading_rad, atol=1e-12)


def test_vertex_stride_keeps_every_nth_vertex():
    # 1 m x 1 m: 4 x 4 cells, vertices 0..4 each way; stride 2 keeps vertex rows/cols 0, 2, 4
    grid = Grid.from_config(AreaConfig(width_m=1.0, height_m=1.0))
    full = build_sensor_array(grid, SensorLayoutConfig(), MODEL)
    sparse = build_sensor_array(grid, SensorLayoutConfig(vertex_stride=2), MODEL)
    assert len(full) == 64
    # 4 area corners x 1 cell + 4 edge midpoints x 2 cells + 1 centre x 4 cells
    assert len(sparse) == 16
    assert np.all(np.isin(np.round(sparse.x_m, 9), [0.0, 0.5, 1.0]))
    assert np.all(np.isin(np.round(sparse.y_m, 9), [0.0, 0.5, 1.0]))
    assert np.all(np.isin(sparse.ids, full.ids)) and np.all(np.diff(sparse.ids) > 0)
    # the kept sensors keep the placement they have in the full layout
    i = full.index_of(sparse.ids)
    np.testing.assert_array_equal(full.x_m[i], sparse.x_m)
    np.testing.assert_array_equal(full.heading_rad[i], sparse.heading_rad)
    # cell 1 (top-left) keeps only its top-left corner sensor (id 0)
    assert sparse.ids[sparse.ids < 4].tolist() == [0]


def test_scenario_sensors_from_config():
    cfg = config_from_dict({"area": {"width_m": 1.0, "height_m": 0.5}, "sensor_model": {"max_range_m": 0.4}})
    s = scenario_sensors(cfg)
    assert len(s) == 32 and np.all(s.max_range_m == 0.4)


# ---- explicit layout -----------------------------------------------------------------------------------


def test_explicit_layout_sorted_with_defaults_and_overrides():
    layout = SensorLayoutConfig(kind="explicit", sensors=[
        SensorPlacement(id=9, x_m=0.5, y_m=0.25, heading_rad=0.0),
        SensorPlacement(id=2, x_m=0.1, y_m=0.1, heading_rad=np.pi, aperture_deg=30.0, max_range_m=1.0),
    ])
    s = build_sensor_array(SMALL, layout, MODEL)
    np.testing.assert_array_equal(s.ids, [2, 9])  # sorted by id
    np.testing.assert_allclose(s.x_m, [0.1, 0.5])
    np.testing.assert_allclose(s.heading_rad, [np.pi, 0.0])
    np.testing.assert_allclose(s.aperture_rad, [np.deg2rad(30.0), np.deg2rad(MODEL.aperture_deg)])
    np.testing.assert_allclose(s.max_range_m, [1.0, MODEL.max_range_m])


def test_explicit_sensor_outside_the_area():
    layout = SensorLayoutConfig(kind="explicit", sensors=[SensorPlacement(id=1, x_m=1.5, y_m=0.2, heading_rad=0.0)])
    with pytest.raises(ConfigError, match="sensor 1 .* outside"):
        build_sensor_array(SMALL, layout, MODEL)


# ---- SensorArray ----------------------------------------------------------------------------------------


def _array(ids):
    n = len(ids)
    z = np.zeros(n)
    return SensorArray(np.asarray(ids, dtype=np.int64), z, z, z, z, z)


def test_index_of_unsorted_ids():
    s = _array([40, 7, 12, 3])
    np.testing.assert_array_equal(s.index_of([3, 40, 12, 7, 5, 99, 0]), [3, 0, 2, 1, -1, -1, -1])
    assert s.index_of(np.zeros(0, dtype=np.int64)).shape == (0,)
    assert s.index_of(np.array([12, 12])).dtype == np.int64


def test_index_of_empty_array():
    np.testing.assert_array_equal(_array([]).index_of([0, 1]), [-1, -1])


def test_subset():
    s = build_sensor_array(SMALL, SensorLayoutConfig(), MODEL)
    sub = s.subset([5, 2])
    np.testing.assert_array_equal(sub.ids, [5, 2])
    np.testing.assert_array_equal(sub.x_m, s.x_m[[5, 2]])
    assert len(sub) == 2
