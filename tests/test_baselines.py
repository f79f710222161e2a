"""The occupancy baselines: Elfes' log-odds grid and the paper's binary cell grid."""

import math

import numpy as np
import pytest
from wsn_common.errors import ConfigError

from ccd_server.mapping.baselines import OCCUPIED, LogOddsGrid, binary_occupancy, binary_occupancy_cells, logit
from ccd_server.mapping.cones import ConeTable
from wsn_common.config import AreaConfig, BaselineConfig, SensorLayoutConfig, SensorModelConfig, SensorPlacement
from wsn_common.geometry import Grid, build_sensor_array

MODEL = SensorModelConfig(delta_r_m=0.05, max_range_m=0.3)
GRID = Grid.from_config(AreaConfig(width_m=1.0, height_m=1.0))  # 4 x 4 cells of 10 x 10 points
BASE = BaselineConfig(p_occupied=0.7, p_free=0.35, logodds_clamp=3.0)
# one sensor at the left edge, mid-height, facing +x (right)
ONE = build_sensor_array(GRID, SensorLayoutConfig(kind="explicit", sensors=[
    SensorPlacement(id=0, x_m=0.0, y_m=0.5, heading_rad=0.0)]), MODEL)


def one_sensor_grid():
    cones = ConeTable.build(GRID, ONE, MODEL)
    return LogOddsGrid(GRID, ONE, MODEL, BASE, cones=cones), cones


def rho_raster(cones):
    rho = np.full(GRID.shape, np.nan)
    sl = cones.sensor_slice(0)
    rho.ravel()[cones.points[sl]] = cones.rho[sl]
    return rho


def test_one_echo_front_band_behind():
    g, cones = one_sensor_grid()
    g.apply([0], [0.2])
    rho = rho_raster(cones)
    lo = g.logodds
    l_free, l_occ = logit(0.35), logit(0.7)
    front = rho < 0.15
    band = (rho > 0.15) & (rho < 0.25)
    behind = rho >= 0.25
    assert front.any() and band.any() and behind.any()
    np.testing.assert_allclose(lo[front], l_free)
    np.testing.assert_allclose(lo[band], l_occ)
    assert np.all(lo[behind] == 0.0)
    assert np.all(lo[np.isnan(rho)] == 0.0)  # outside the cone
    np.testing.assert_allclose(g.probability()[band], 0.7)
    assert np.all(g.probability()[np.isnan(rho)] == 0.5)


def test_no_echo_is_free_up_to_max_range():
    g, cones = one_sensor_grid()
    g.apply([0], [math.nan])
    rho = rho_raster(cones)
    np.testing.assert_allclose(g.logodds[rho < 0.3], logit(0.35))
    assert np.all(g.logodds[rho >= 0.3] == 0.0)
    assert g.logodds.max() == 0.0  # never any occupied evidence


def test_accumulates_and_clamps():
    g, cones = one_sensor_grid()
    g.apply([0, 0], [0.2, 0.2])
    rho = rho_raster(cones)
    np.testing.assert_allclose(g.logodds[(rho > 0.15) & (rho < 0.25)], 2 * logit(0.7))
    g.apply(np.zeros(50, int), np.full(50, 0.2))
    assert g.logodds.max() == pytest.approx(3.0) and g.logodds.min() == pytest.approx(-3.0)
    with pytest.raises(ConfigError):
        g.apply([1], [0.2])


def test_binary_grid_marks_whole_cells():
    # log-odds raster with one probably-occupied point in cell 2 (top row, second column)
    # and one barely-free point in cell 16 (bottom-right)
    lo = np.zeros(GRID.shape)
    lo[3, 14] = logit(0.9)
    lo[-1, -1] = logit(0.45)
    cells = binary_occupancy_cells(GRID, lo, 0.5)
    want = np.zeros((4, 4), np.uint8)
    want[0, 1] = OCCUPIED
    np.testing.assert_array_equal(cells, want)
    fine = binary_occupancy(GRID, lo, 0.5)
    assert fine.dtype == np.uint8 and fine.shape == GRID.shape
    rows, cols = GRID.cell_slice(2)
    assert np.all(fine[rows, cols] == OCCUPIED) and fine.sum() == 100  # all 10 x 10 points of cell 2
    assert binary_occupancy_cells(GRID, lo, 0.95).sum() == 0  # threshold above every point


def test_paper_layout_sees_an_obstacle_edge_as_whole_cells():
    sensors = build_sensor_array(GRID, SensorLayoutConfig(), MODEL)
    g = LogOddsGrid(GRID, sensors, MODEL, BASE)
    # sensor ids 4*(c-1)+k: the top-left corner sensor of cell 6 (k = 0) sees an echo at 0.1 m
    for _ in range(5):
        g.apply([20], [0.1])
    cells = binary_occupancy_cells(GRID, g.logodds, 0.5)
    assert cells[1, 1] == OCCUPIED  # cell 6: second row, second column
    assert cells.sum() == 1
