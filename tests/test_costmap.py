"""Cost field: footprint erosion, quantised weights, changed-index diffing, robot overlays.

Arrays are written as the raster reads: row 0 is the TOP of the area, column 0 the left.
"""

from __future__ import annotations

import numpy as np
import pytest

from wsn_common.config import PlannerConfig
from ccd_server.planning.costmap import CostField, raster_position
from wsn_common.discs import dilate_disc, disc_half_widths, disc_offsets
from wsn_common.errors import ConfigError, PlanningError
from wsn_common.geometry import Grid
from wsn_common.regions import DirtyRegion

CFG = PlannerConfig(safe_threshold=0.5, risk_weight=2.0, cost_step=0.05)


def brute_lethal(s: np.ndarray, radius_pts: float, thr: float) -> np.ndarray:
    """Definition: lethal where S < thr, or outside, anywhere within the disc."""
    rows, cols = s.shape
    r = int(np.floor(radius_pts + 1e-9))
    out = np.zeros(s.shape, dtype=bool)
    for i in range(rows):
        for j in range(cols):
            for di in range(-r, r + 1):
                for dj in range(-r, r + 1):
                    if di * di + dj * dj > radius_pts**2 + 1e-9:
                        continue
                    a, b = i + di, j + dj
                    if not (0 <= a < rows and 0 <= b < cols) or not s[a, b] >= thr:
                        out[i, j] = True
    return out


def test_disc_half_widths():
    assert disc_half_widths(2.0).tolist() == [0, 1, 2, 1, 0]
    assert disc_half_widths(1.5).tolist() == [1, 1, 1]
    assert disc_half_widths(0.4).tolist() == [0]
    # radius 3.2 points (0.08 m robot on a 0.025 m raster)
    assert disc_half_widths(3.2).tolist() == [1, 2, 3, 3, 3, 2, 1]


@pytest.mark.parametrize("radius_pts", [0.0, 0.5, 1.0, 2.2, 3.0, 0.075 / 0.025 - 1.0, 4.7])
def test_disc_offsets_are_the_dilation_of_one_point(radius_pts):
    offs = disc_offsets(radius_pts)
    k = int(np.abs(offs).max()) if offs.size else 0
    one = np.zeros((2 * k + 3, 2 * k + 3), dtype=bool)
    one[k + 1, k + 1] = True
    expected = np.argwhere(dilate_disc(one, radius_pts)) - (k + 1)
    np.testing.assert_array_equal(offs, expected)  # both sorted by row, then column
    assert (np.hypot(offs[:, 0], offs[:, 1]) <= radius_pts + 1e-9).all()


def test_dilate_disc_single_point_and_outside():
    bad = np.zeros((5, 6), dtype=bool)
    bad[2, 2] = True
    expected = np.array([      # row 0 = top
        [0, 0, 0, 0, 0, 0],
        [0, 0, 1, 0, 0, 0],
        [0, 1, 1, 1, 0, 0],
        [0, 0, 1, 0, 0, 0],
        [0, 0, 0, 0, 0, 0],
    ], dtype=bool)
    np.testing.assert_array_equal(dilate_disc(bad, 1.0), expected)
    edge = np.ones((5, 6), dtype=bool)  # outside=True: a 1-point band along every edge
    edge[1:-1, 1:-1] = False
    np.testing.assert_array_equal(dilate_disc(bad, 1.0, outside=True), expected | edge)
    np.testing.assert_array_equal(dilate_disc(bad, 0.0), bad)


def test_lethal_hand_made_with_border():
    # 7x7 raster, res 0.1 m, robot radius 0.1 m (1 point). One unsafe point in the middle.
    s = np.ones((7, 7))
    s[3, 3] = 0.2
    f = CostField((7, 7), 0.1, CFG, 0.1)
    f.update(s, 1 - s, None)
    expected = np.array([      # row 0 = top; the outer ring touches outside the raster
        [1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, 0, 0, 0, 1],
        [1, 0, 0, 1, 0, 0, 1],
        [1, 0, 1, 1, 1, 0, 1],
        [1, 0, 0, 1, 0, 0, 1],
        [1, 0, 0, 0, 0, 0, 1],
        [1, 1, 1, 1, 1, 1, 1],
    ], dtype=bool)
    np.testing.assert_array_equal(f.lethal, expected)


@pytest.mark.parametrize("radius_m", [0.0, 0.05, 0.1, 0.15, 0.23, 0.3])
def test_lethal_equals_brute_force_erosion(radius_m):
    rng = np.random.default_rng(int(radius_m * 100))
    s = rng.random((13, 17))
    s[s < 0.1] = np.nan  # NaN = unknown: never safe
    f = CostField(s.shape, 0.1, CFG, radius_m)
    f.update(s, np.zeros_like(s), None)
    np.testing.assert_array_equal(f.lethal, brute_lethal(s, radius_m / 0.1, CFG.safe_threshold))


@pytest.mark.parametrize("radius_m", [0.0, 0.12, 0.32])
def test_compiled_window_equals_numpy_formulas(radius_m):
    # CostField runs the footprint test, the weights and the diff in one compiled pass; it must
    # give exactly dilate_disc (outside = unsafe) of ~(S >= thr) minus the own body, and
    # quantised_weight of U (NaN, below 0 and above 1 included).
    rng = np.random.default_rng(3)
    shape, res = (23, 31), 0.04
    f = CostField(shape, res, CFG, radius_m)
    for k in range(6):
        s = rng.uniform(0.3, 1.0, shape)
        s[rng.random(shape) < 0.05] = np.nan
        u = rng.uniform(-0.2, 1.2, shape)
        u[rng.random(shape) < 0.05] = np.nan
        if k == 3:
            f.set_own_body((11.0, 15.0), 0.1, s)
        f.update(s, u, DirtyRegion(2, 20, 5, 29) if k else None)
        if k:  # a window first (test_region_update_... checks windows), then the whole raster
            f.update(s, u, DirtyRegion.full(shape))
        want = dilate_disc(~(s >= CFG.safe_threshold) & ~f.body_mask, radius_m / res, outside=True)
        np.testing.assert_array_equal(f.lethal, want)
        np.testing.assert_array_equal(f.weight, f.quantised_weight(u))


def test_quantised_weight():
    f = CostField((1, 5), 0.1, CFG, 0.0)
    u = np.array([[0.0, 0.024, 0.026, 0.5, np.nan]])
    np.testing.assert_allclose(f.quantised_weight(u), [[1.0, 1.0, 1.1, 2.0, 3.0]])


def test_weight_noise_below_step_changes_nothing():
    s = np.ones((6, 6))
    u = np.full((6, 6), 0.20)
    f = CostField((6, 6), 0.1, CFG, 0.0)
    first = f.update(s, u, None)
    assert first.size == 36  # everything was lethal with U = 1 before the first map
    u2 = u + np.random.default_rng(1).uniform(-0.02, 0.02, u.shape)  # noise < step / 2
    assert f.update(s, u2, DirtyRegion.full((6, 6))).size == 0
    u2[2, 4] = 0.31  # rounds to 0.30: a real change
    np.testing.assert_array_equal(f.update(s, u2, DirtyRegion(2, 3, 4, 5)), [2 * 6 + 4])
    assert f.weight[2, 4] == pytest.approx(1.6)


def test_first_update_fills_everything_even_with_a_region():
    s = np.ones((5, 5))
    f = CostField((5, 5), 0.1, CFG, 0.0)
    assert f.lethal.all()
    f.update(s, np.zeros_like(s), DirtyRegion(0, 1, 0, 1))
    assert not f.lethal.any() and np.all(f.weight == 1.0)


def test_region_update_equals_full_recompute_and_reports_exact_diff():
    rng = np.random.default_rng(7)
    shape, res, radius = (30, 40), 0.05, 0.12  # footprint 2.4 points
    s = rng.uniform(0.4, 1.0, shape)
    u = rng.random(shape)
    f = CostField(shape, res, CFG, radius)
    f.update(s, u, None)
    for _ in range(20):
        r0, c0 = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        reg = DirtyRegion(r0, min(r0 + rng.integers(1, 6), shape[0]), c0,
                          min(c0 + rng.integers(1, 6), shape[1]))
        s[reg.slices] = rng.uniform(0.0, 1.0, (reg.row1 - reg.row0, reg.col1 - reg.col0))
        u[reg.slices] = rng.random((reg.row1 - reg.row0, reg.col1 - reg.col0))
        before_l, before_w = f.lethal.copy(), f.weight.copy()
        changed = f.update(s, u, reg)
        fresh = CostField(shape, res, CFG, radius)
        fresh.update(s, u, None)
        np.testing.assert_array_equal(f.lethal, fresh.lethal)
        np.testing.assert_array_equal(f.weight, fresh.weight)
        diff = np.flatnonzero((before_l != f.lethal) | (before_w != f.weight))
        np.testing.assert_array_equal(changed, diff)


def test_change_reaches_beyond_region_by_the_footprint():
    # 9x9 all safe, robot radius 2 points: one unsafe point makes a disc of radius 2 lethal.
    s = np.ones((9, 9))
    f = CostField((9, 9), 0.1, CFG, 0.2)
    f.update(s, np.zeros_like(s), None)
    s[4, 4] = 0.0
    changed = f.update(s, np.zeros_like(s), DirtyRegion(4, 5, 4, 5))
    rr, cc = np.divmod(changed, 9)
    assert set(zip(rr.tolist(), cc.tolist())) == {
        (i, j) for i in range(2, 7) for j in range(2, 7) if (i - 4) ** 2 + (j - 4) ** 2 <= 4}


def test_other_robots_discs_and_cleared_disc():
    shape = (20, 20)
    s = np.ones(shape)
    f = CostField(shape, 0.1, CFG, 0.1)  # own radius 1 point
    f.update(s, np.zeros(shape), None)
    base = f.lethal.copy()  # just the border ring
    # another robot of radius 0.2 m at (10, 10): lethal disc of 0.3 m = 3 points
    ch = f.set_lethal_discs([(10.0, 10.0)], [0.2])
    disc = np.zeros(shape, dtype=bool)
    ii, jj = np.mgrid[0:20, 0:20]
    disc[(ii - 10) ** 2 + (jj - 10) ** 2 <= 9] = True
    np.testing.assert_array_equal(f.lethal, base | disc)
    np.testing.assert_array_equal(ch, np.flatnonzero(disc & ~base))
    # it moves 5 columns right: old disc freed, new disc lethal, both reported
    before = f.lethal.copy()
    ch = f.set_lethal_discs(np.array([[10.0, 15.0]]), np.array([0.2]))
    disc2 = (ii - 10) ** 2 + (jj - 15) ** 2 <= 9
    np.testing.assert_array_equal(f.lethal, base | disc2)
    np.testing.assert_array_equal(ch, np.flatnonzero(before != f.lethal))
    # own footprint overlapping it is cleared (own wins), and the unsafe map under it too
    s[10, 13] = 0.0
    f.update(s, np.zeros(shape), DirtyRegion(10, 11, 13, 14))
    assert f.lethal[10, 13]
    before = f.lethal.copy()
    ch = f.set_cleared_disc((10.2, 12.9))
    assert not f.lethal[10, 13] and not f.lethal[10, 12] and not f.lethal[11, 13]
    np.testing.assert_array_equal(ch, np.flatnonzero(before != f.lethal))
    # removing all overlays gives back the plain footprint test
    f.set_cleared_disc(None)
    f.set_lethal_discs(np.zeros((0, 2)), np.zeros(0))
    fresh = CostField(shape, 0.1, CFG, 0.1)
    fresh.update(s, np.zeros(shape), None)
    np.testing.assert_array_equal(f.lethal, fresh.lethal)


def test_cleared_disc_always_clears_nearest_point():
    f = CostField((5, 5), 0.1, CFG, 0.1)
    f.update(np.zeros((5, 5)), np.ones((5, 5)), None)  # all unsafe
    f.set_cleared_disc((2.4, 2.4), radius_m=0.01)
    assert f.lethal.sum() == 24 and not f.lethal[2, 2]


def test_views_are_read_only_and_shapes_checked():
    f = CostField((4, 4), 0.1, CFG, 0.1)
    with pytest.raises(ValueError):
        f.lethal[0, 0] = False
    with pytest.raises(ValueError):
        f.weight[0, 0] = 1.0
    with pytest.raises(PlanningError):
        f.update(np.ones((4, 5)), np.ones((4, 5)), None)
    with pytest.raises(PlanningError):
        f.set_lethal_discs([(1.0, 1.0)], [0.1, 0.2])
    with pytest.raises(ConfigError):
        CostField((4, 4), 0.0, CFG, 0.1)
    with pytest.raises(ConfigError):
        CostField((4, 4), 0.1, CFG, -0.1)


def test_raster_position_matches_grid_convention():
    g = Grid(1.0, 0.5, 0.25, 0.05)  # 10 rows x 20 cols
    x, y = g.point_xy(3, 7)
    r, c = raster_position(g, x, y)
    assert (r, c) == pytest.approx((3.0, 7.0))
