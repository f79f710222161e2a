"""Cone table against a brute-force scan of every raster point."""

import math

import numpy as np
import pytest

from ccd_server.mapping.cones import ConeTable
from wsn_common.cone_footprints import ANGLE_TOLERANCE_RAD
from wsn_common.config import AreaConfig, SensorLayoutConfig, SensorModelConfig, SensorPlacement
from ccd_server.mapping.fuzzy_model import angular_modulation, f_radial
from wsn_common.geometry import Grid, build_sensor_array
from wsn_common.regions import DirtyRegion

GRID = Grid.from_config(AreaConfig(width_m=1.0, height_m=1.0, cell_m=0.25, resolution_m=0.025))


def brute_force(grid, sensors, model, s):
    """Flat indices, rho, bearing offset of the points in sensor s's cone (numpy, independent)."""
    X, Y = grid.world_points()
    dx, dy = X.ravel() - sensors.x_m[s], Y.ravel() - sensors.y_m[s]
    rho = np.hypot(dx, dy)
    off = np.angle(np.exp(1j * (np.arctan2(dy, dx) - sensors.heading_rad[s])))
    off[rho == 0] = 0.0
    inside = (rho <= sensors.max_range_m[s] + model.delta_r_m) & (
        np.abs(off) <= sensors.aperture_rad[s] / 2 + ANGLE_TOLERANCE_RAD)
    idx = np.flatnonzero(inside)
    return idx, rho[idx], off[idx]


def check_against_brute_force(grid, sensors, model):
    table = ConeTable.build(grid, sensors, model)
    assert table.offsets.shape == (len(sensors) + 1,) and table.offsets[0] == 0
    for s in range(len(sensors)):
        sl = table.sensor_slice(s)
        pts, rho = table.points[sl], table.rho[sl]
        want_idx, want_rho, want_off = brute_force(grid, sensors, model, s)
        order = np.argsort(pts)
        np.testing.assert_array_equal(pts[order], want_idx)
        np.testing.assert_allclose(rho[order], want_rho, atol=1e-12)
        np.testing.assert_allclose(table.theta_off[sl][order], want_off, atol=1e-9)
        assert np.all(np.diff(rho) >= 0), "points must be sorted by distance"
        w = f_radial(want_rho, model.d_v_m)
        if model.angular_modulation:
            w = w * angular_modulation(want_off, sensors.aperture_rad[s] / 2)
        np.testing.assert_allclose(table.weight[sl][order], w, atol=1e-12)
        rows, cols = np.divmod(want_idx, grid.shape[1])
        b = table.bbox[s]
        if want_idx.size:
            assert list(b) == [rows.min(), rows.max() + 1, cols.min(), cols.max() + 1]
        else:
            assert list(b) == [0, 0, 0, 0]
    return table


@pytest.mark.parametrize("modulated", [False, True])
def test_cell_corner_layout_matches_brute_force(modulated):
    model = SensorModelConfig(angular_modulation=modulated)
    sensors = build_sensor_array(GRID, SensorLayoutConfig(), model)
    table = check_against_brute_force(GRID, sensors, model)
    # the top-left sensor of cell 1 (id 0) looks down-right into cell 1 only: with a 90 degree cone
    # its points lie right of and below the area's top-left corner
    sl = table.sensor_slice(0)
    rows, cols = np.divmod(table.points[sl], GRID.shape[1])
    assert rows.min() == 0 and cols.min() == 0
    assert table.rho[sl].max() <= 0.3 + 0.05


def test_explicit_odd_sensors_match_brute_force():
    model = SensorModelConfig(aperture_deg=30.0, delta_r_m=0.05, angular_modulation=True)
    layout = SensorLayoutConfig(kind="explicit", sensors=[
        SensorPlacement(id=0, x_m=0.5, y_m=0.5, heading_rad=0.0),                      # facing +x
        SensorPlacement(id=1, x_m=0.0125, y_m=0.9875, heading_rad=math.pi / 2,        # on a point centre,
                        aperture_deg=360.0),                                           # all round
        SensorPlacement(id=2, x_m=1.0, y_m=0.0, heading_rad=math.pi, max_range_m=0.1),  # corner, short
        SensorPlacement(id=3, x_m=0.3, y_m=0.6, heading_rad=-3.0, aperture_deg=120.0),  # near the wrap
        SensorPlacement(id=4, x_m=0.0, y_m=0.5, heading_rad=math.pi),                  # looks outside
    ])
    sensors = build_sensor_array(GRID, layout, model)
    table = check_against_brute_force(GRID, sensors, model)
    assert table.sensor_slice(4).stop == table.sensor_slice(4).start  # sees no raster point
    assert table.region_of([4]).is_empty


def test_region_and_inverse_index():
    model = SensorModelConfig()
    sensors = build_sensor_array(GRID, SensorLayoutConfig(), model)
    table = ConeTable.build(GRID, sensors, model)
    b0, b5 = table.bbox[0], table.bbox[5]
    r = table.region_of([5, 0, 5])
    assert r == DirtyRegion(min(b0[0], b5[0]), max(b0[1], b5[1]), min(b0[2], b5[2]), max(b0[3], b5[3]))
    assert table.region_of([]).is_empty
    inv_off, inv_ent = table.inverse
    owner = table.entry_sensor
    p = 7 * GRID.shape[1] + 12  # an interior point: the entries covering it all name it
    covering = inv_ent[inv_off[p]:inv_off[p + 1]]
    assert covering.size > 0 and np.all(table.points[covering] == p)
    want = {s for s in range(len(sensors)) if p in set(table.points[table.sensor_slice(s)].tolist())}
    assert set(owner[covering].tolist()) == want
    assert inv_off[-1] == table.points.size
