"""The fuzzy map: windows, expiry, jumps, forgetting, merging, and the kernel against the reference."""

import math

import numpy as np
import pytest
from wsn_common.errors import ConfigError

from ccd_server.mapping.cones import ConeTable
from wsn_common.config import AggregationConfig, AreaConfig, SensorLayoutConfig, SensorModelConfig, SensorPlacement
from ccd_server.mapping.fuzzy_map import FuzzyMap, ReferenceFuzzyMap
from ccd_server.mapping.fuzzy_model import f_radial
from wsn_common.geometry import Grid, build_sensor_array
from wsn_common.regions import DirtyRegion

MODEL = SensorModelConfig()
GRID = Grid.from_config(AreaConfig(width_m=1.0, height_m=1.0))  # 4 x 4 cells, 40 x 40 points
SENSORS = build_sensor_array(GRID, SensorLayoutConfig(), MODEL)  # 64 sensors, 4 per cell
CONES = ConeTable.build(GRID, SENSORS, MODEL)
UNIONS = [("dombi", 1.0), ("dombi", 2.5), ("algebraic_sum", 1.0), ("max", 1.0)]


def make(union="dombi", lam=1.0, cls=FuzzyMap, **agg):
    return cls(GRID, SENSORS, MODEL, AggregationConfig(union=union, dombi_lambda=lam, **agg), cones=CONES)


def stream(rng, n, n_sensors=len(SENSORS), t0=0.0, rate=200.0):
    """Readings around a per-sensor range with noise, some no-echo, some jumps; stamps ascending."""
    base = rng.uniform(0.03, 0.33, n_sensors)
    base[rng.random(n_sensors) < 0.3] = np.nan
    idx = rng.integers(0, n_sensors, n)
    r = base[idx] + rng.normal(0.0, 0.01, n)
    jump = rng.random(n) < 0.05
    r[jump] = rng.uniform(0.03, 0.33, jump.sum())
    r[rng.random(n) < 0.05] = np.nan
    return idx, r, t0 + np.arange(n) / rate


def assert_same(fast, ref, atol):
    for a, b in zip(fast.memberships(), ref.memberships()):
        np.testing.assert_allclose(a, b, rtol=0, atol=atol)
    np.testing.assert_array_equal(fast.window_fill(), ref.window_fill())


def assert_bounds(fast_dirty, ref_dirty, before, after):
    """The fast map's dirty rectangle holds every change and lies inside the reference's (which
    covers every sensor read; the fast one may leave out a sonar whose reading changed nothing)."""
    changed = np.argwhere((after.S != before.S) | (after.U != before.U))
    if changed.size:
        assert not fast_dirty.is_empty
        assert np.all((changed[:, 0] >= fast_dirty.row0) & (changed[:, 0] < fast_dirty.row1))
        assert np.all((changed[:, 1] >= fast_dirty.col0) & (changed[:, 1] < fast_dirty.col1))
    if not fast_dirty.is_empty:
        assert ref_dirty.union(fast_dirty) == ref_dirty


@pytest.mark.parametrize("union,lam", UNIONS)
def test_kernel_equals_reference(union, lam):
    rng = np.random.default_rng(7)
    agg = dict(window_readings=6, window_s=1.0, drop_on_jump_m=0.08)
    fast, ref = make(union, lam, **agg), make(union, lam, ReferenceFuzzyMap, **agg)
    idx, r, t = stream(rng, 900)
    for a in range(0, idx.size, 150):  # several batches, a sensor appears several times in each
        sl = slice(a, a + 150)
        before = fast.sets()
        assert_bounds(fast.apply(idx[sl], r[sl], t[sl]), ref.apply(idx[sl], r[sl], t[sl]), before, fast.sets())
        assert_same(fast, ref, atol=1e-9)
    assert fast.expire(t[-1] - 0.3) == ref.expire(t[-1] - 0.3)
    assert_same(fast, ref, atol=1e-9)
    assert fast.forget([0, 5, 17]) == ref.forget([0, 5, 17])
    assert_same(fast, ref, atol=1e-9)
    assert fast.memberships()[1].max() > 0.2  # the comparison saw real evidence


@pytest.mark.parametrize("union,lam", UNIONS)
def test_free_up_to_readings_equal_reference_and_give_no_occupied_evidence(union, lam):
    """-r (a robot-explained echo, ``map_core``): the E of an echo at r, no O; -0.0 gives nothing."""
    rng = np.random.default_rng(11)
    agg = dict(window_readings=6, window_s=1.0, drop_on_jump_m=0.08)
    fast, ref = make(union, lam, **agg), make(union, lam, ReferenceFuzzyMap, **agg)
    idx, r, t = stream(rng, 600)
    free = rng.random(r.size) < 0.5
    r = np.where(free & ~np.isnan(r), -r, r)
    r[rng.random(r.size) < 0.02] = -0.0
    for a in range(0, idx.size, 150):
        sl = slice(a, a + 150)
        before = fast.sets()
        assert_bounds(fast.apply(idx[sl], r[sl], t[sl]), ref.apply(idx[sl], r[sl], t[sl]), before, fast.sets())
        assert_same(fast, ref, atol=1e-9)
    assert fast.forget(np.arange(len(SENSORS))) == ref.forget(np.arange(len(SENSORS)))
    assert_same(fast, ref, atol=1e-9)
    # one sensor: -r gives exactly the empty evidence of an echo at r and none occupied
    echo, free_only = make(union, lam), make(union, lam)
    echo.apply([9], [0.2], [0.0])
    free_only.apply([9], [-0.2], [0.0])
    (e1, o1), (e2, o2) = echo.memberships(), free_only.memberships()
    np.testing.assert_array_equal(e1, e2)
    assert o1.max() > 0.1 and o2.max() == 0.0
    assert free_only.latest([9, 10]).tolist()[0] == -0.2 and np.isnan(free_only.latest([10]))[0]
    touching = make(union, lam)
    touching.apply([9], [-0.0], [0.0])
    assert touching.window_fill([9])[0] == 1 and not touching.memberships()[0].any()
    assert not touching.memberships()[1].any()


@pytest.mark.parametrize("union,lam", UNIONS)
def test_sums_are_exactly_those_of_the_readings_in_the_windows(union, lam):
    """A reading that pushes an older one out of its window replaces it in the sums (the fast
    kernel walks only the part of the cone where the two differ, and nothing for an equal one):
    after every batch the fixed-point sums must equal, bit for bit, those of a fresh map fed only
    what each window now holds. Rounds mix runs of no echo, exactly repeated echoes, noisy ones,
    moves and free-up-to ranges (-r, -0.0)."""
    rng = np.random.default_rng(5)
    w = 5
    agg = dict(window_readings=w, window_s=1e9, drop_on_jump_m=None)
    fast = make(union, lam, **agg)
    n = len(SENSORS)
    kind = rng.integers(0, 4, n)  # 0 no echo, 1 an exact repeat, 2 noisy, 3 moving
    base = rng.uniform(0.03, 0.33, n)
    windows = [[] for _ in range(n)]
    for k in range(4 * w):
        r = np.where(kind == 0, np.nan, base)
        r = np.where(kind == 2, base + rng.normal(0.0, 0.01, n), r)
        r = np.where(kind == 3, rng.uniform(0.03, 0.33, n), r)
        r = np.where(rng.random(n) < 0.1, np.nan, r)  # a missed echo now and then
        r = np.where(rng.random(n) < 0.1, -np.abs(r), r)
        r[rng.random(n) < 0.02] = -0.0
        idx = rng.permutation(n)[: n - 5]  # a few sensors miss a round
        fast.apply(idx, r[idx], np.full(idx.size, float(k)))
        for s in idx:
            windows[s] = (windows[s] + [r[s]])[-w:]
        fresh = make(union, lam, **agg)
        for slot in range(w):  # each window's readings, oldest first
            sel = np.array([s for s in range(n) if len(windows[s]) > slot], dtype=np.int64)
            fresh.apply(sel, np.array([windows[s][slot] for s in sel]), np.full(sel.size, float(slot)))
        np.testing.assert_array_equal(fast.sums(), fresh.sums())
    assert fast.sums()[..., 1].max() > 0  # real occupied evidence was compared


def test_a_sonar_that_goes_on_seeing_the_same_changes_nothing():
    """A full window and a reading equal to the one it pushes out (no echo again; the same echo
    again): the sums are unchanged, and no region is dirty, so nothing downstream looks."""
    m = make(window_readings=3, window_s=1e9)
    for k in range(3):
        m.apply([4, 9], [np.nan, 0.2], [float(k), float(k)])
    sums = m.sums().copy()
    assert m.apply([4, 9], [np.nan, 0.2], [3.0, 3.0]) == DirtyRegion.none()
    np.testing.assert_array_equal(m.sums(), sums)
    assert m.apply([9], [0.25], [4.0]) == CONES.region_of([9])  # a changed echo: its cone
    assert not np.array_equal(m.sums(), sums)


@pytest.mark.parametrize("n", [12, 1024])  # 1024 = the largest window: no fixed-point overflow
def test_one_sensor_n_equal_readings_follow_dombi_closed_form(n):
    # a single sensor in the middle of the area, facing +x (right)
    layout = SensorLayoutConfig(kind="explicit", sensors=[SensorPlacement(id=9, x_m=0.5, y_m=0.5, heading_rad=0.0)])
    sensors = build_sensor_array(GRID, layout, MODEL)
    for lam in (0.5, 1.0, 2.0):
        m = FuzzyMap(GRID, sensors, MODEL, AggregationConfig(dombi_lambda=lam, window_readings=1024, window_s=100.0))
        m.apply(np.zeros(n, int), np.full(n, np.nan), np.arange(n) * 0.01)
        row, col = GRID.point_index(0.6, 0.5)  # 0.1 m in front, inside the cone
        rho = math.hypot(GRID.point_xy(row, col)[0] - 0.5, GRID.point_xy(row, col)[1] - 0.5)
        mu = MODEL.k_e * f_radial(rho, MODEL.d_v_m)
        E, O = m.memberships()
        assert E[row, col] == pytest.approx(1.0 / (1.0 + (1.0 / mu - 1.0) * n ** (-1.0 / lam)), rel=1e-12)
        assert O.max() == 0.0  # no echo gives no occupied evidence
        behind = GRID.point_index(0.4, 0.5)
        assert E[behind] == 0.0  # outside the cone


@pytest.mark.parametrize("union,lam", UNIONS)
def test_merge_of_per_cell_local_maps_equals_global_in_any_order(union, lam):
    rng = np.random.default_rng(3)
    idx, r, t = stream(rng, 1500)
    agg = dict(window_readings=8, window_s=2.0)
    glob = make(union, lam, **agg)
    glob.apply(idx, r, t)
    cell_of = SENSORS.ids // 4  # cell_corners: ids 4*(c-1)+k, 4 sensors per cell
    locals_ = []
    for cell in np.unique(cell_of):
        local = make(union, lam, **agg)
        mine = np.isin(idx, np.flatnonzero(cell_of == cell))
        local.apply(idx[mine], r[mine], t[mine])
        locals_.append(local)
    for order in (range(len(locals_)), reversed(range(len(locals_))), rng.permutation(len(locals_))):
        merged = FuzzyMap.merge([locals_[i] for i in order])
        for a, b in zip(merged.memberships(), glob.memberships()):
            np.testing.assert_array_equal(a, b)  # fixed-point sums: bit for bit
        np.testing.assert_array_equal(merged.window_fill(), glob.window_fill())
    # the merged map keeps working: expiring it equals expiring the global map
    assert merged.expire(t[-1] - 1.0) == glob.expire(t[-1] - 1.0)
    np.testing.assert_array_equal(merged.memberships()[0], glob.memberships()[0])


def test_merging_maps_sharing_a_sensor_is_refused():
    a, b = make(), make()
    a.apply([3], [0.2], [0.0])
    b.apply([3], [0.2], [0.0])
    with pytest.raises(ConfigError):
        a.merge_from(b)


@pytest.mark.parametrize("union,lam", UNIONS)
def test_expiry_returns_points_to_indeterminate(union, lam):
    rng = np.random.default_rng(5)
    m = make(union, lam, window_s=1.0)
    idx, r, t = stream(rng, 600)
    m.apply(idx, r, t)
    assert m.sets().E.max() > 0.14 and m.sets().O.max() > 0.2
    v = m.version
    dirty = m.expire(t[-1] + 1.01)
    assert m.version == v + 1 and dirty == CONES.region_of(np.unique(idx))
    s = m.sets()
    assert np.all(s.E == 0.0) and np.all(s.O == 0.0)
    assert np.all(s.I == 1.0) and np.all(s.S == 0.0) and np.all(s.U == 1.0)
    assert m.window_fill().sum() == 0
    assert m.expire(t[-1] + 5.0).is_empty and m.version == v + 1  # nothing left: no change


def test_old_readings_expire_by_age_inside_apply():
    m = make(window_s=1.0, window_readings=20)
    m.apply([0, 0, 0], [np.nan] * 3, [0.0, 0.5, 0.9])
    assert m.window_fill([0])[0] == 3
    m.apply([0], [np.nan], [1.6])  # the readings of t=0.0 and 0.5 are older than 1.6 - 1.0
    assert m.window_fill([0])[0] == 2


def test_window_is_capped_at_window_readings():
    m, n = make(window_readings=5, window_s=100.0), 12
    m.apply(np.full(n, 10), np.full(n, 0.2), np.arange(n) * 0.01)
    assert m.window_fill([10])[0] == 5
    once = make(window_readings=5, window_s=100.0)
    once.apply(np.full(5, 10), np.full(5, 0.2), np.arange(5) * 0.01)
    np.testing.assert_array_equal(m.memberships()[0], once.memberships()[0])


def _single_sensor_map(drop_on_jump_m):
    # one sensor at the left edge, mid-height, facing +x (right)
    layout = SensorLayoutConfig(kind="explicit", sensors=[SensorPlacement(id=0, x_m=0.0, y_m=0.5, heading_rad=0.0)])
    sensors = build_sensor_array(GRID, layout, MODEL)
    return FuzzyMap(GRID, sensors, MODEL, AggregationConfig(window_readings=20, drop_on_jump_m=drop_on_jump_m))


@pytest.mark.parametrize("drop", [0.1, None])
def test_a_new_obstacle_turns_safe_area_unsafe_at_once_with_drop_on_jump(drop):
    m = _single_sensor_map(drop)
    m.apply(np.zeros(20, int), np.full(20, np.nan), np.arange(20) * 0.05)  # free space, full window
    p = GRID.point_index(0.11, 0.5)  # ~0.1 m in front of the sensor
    assert m.sets().S[p] > 0.5
    m.apply([0], [0.11], [1.0])  # an obstacle appears 0.11 m away
    s = m.sets()
    if drop is None:  # the 19 older free readings still vouch for the point
        assert s.S[p] > 0.5 and m.window_fill([0])[0] == 20
    else:
        assert s.S[p] == 0.0 and s.U[p] == 1.0 and s.O[p] > 0.2 and m.window_fill([0])[0] == 1


def test_an_echo_flickering_at_the_edge_of_the_range_is_no_jump():
    m = _single_sensor_map(0.1)  # max range 0.3 m, delta_r 0.05 m
    m.apply([0] * 4, [0.29, np.nan, 0.295, np.nan], np.arange(4) * 0.05)  # a wall at the range's edge
    assert m.window_fill([0])[0] == 4
    m.apply([0], [0.2], [0.25])  # an echo well inside the range: a new obstacle, the window drops
    assert m.window_fill([0])[0] == 1
    m.apply([0], [np.nan], [0.3])  # it vanishes again: a jump too
    assert m.window_fill([0])[0] == 1


def test_hold_keeps_a_blinded_sensor_from_expiring():
    m = _single_sensor_map(0.1)
    m.apply(np.zeros(5, int), np.full(5, np.nan), np.arange(5) * 0.05)
    E_before = m.memberships()[0].copy()
    window = m.aggregation.window_s
    m.hold([0], [0.2 + window])  # a robot blinded the sensor until then
    assert m.expire(0.2 + window + 0.01).is_empty  # the held readings are still in the window
    np.testing.assert_array_equal(m.memberships()[0], E_before)
    assert not m.expire(0.2 + 2 * window + 0.01).is_empty  # once the hold is over they expire
    assert m.window_fill([0])[0] == 0


def test_forget_equals_never_having_heard_the_sensors():
    rng = np.random.default_rng(11)
    idx, r, t = stream(rng, 800)
    dead = np.array([4, 5, 6, 7, 40])
    m, clean = make(), make()
    m.apply(idx, r, t)
    keep = ~np.isin(idx, dead)
    clean.apply(idx[keep], r[keep], t[keep])
    dirty = m.forget(dead)
    assert dirty == CONES.region_of(dead[np.isin(dead, idx)])
    np.testing.assert_array_equal(m.memberships()[0], clean.memberships()[0])
    np.testing.assert_array_equal(m.memberships()[1], clean.memberships()[1])
    assert np.all(m.window_fill(dead) == 0)
    assert m.forget(dead).is_empty


def test_dirty_region_bounds_every_change_and_sets_crop():
    rng = np.random.default_rng(2)
    m = make()
    m.apply(*stream(rng, 300))
    before = m.sets()
    v = m.version
    dirty = m.apply([21, 22], [0.15, np.nan], [10.0, 10.0])
    assert m.version == v + 1 and dirty == CONES.region_of([21, 22])
    after = m.sets()
    changed = np.argwhere(after.S != before.S)
    assert changed.size > 0
    assert np.all((changed[:, 0] >= dirty.row0) & (changed[:, 0] < dirty.row1))
    assert np.all((changed[:, 1] >= dirty.col0) & (changed[:, 1] < dirty.col1))
    crop = m.sets(dirty)
    assert crop.S.shape == (dirty.row1 - dirty.row0, dirty.col1 - dirty.col0)
    np.testing.assert_array_equal(crop.U, after.U[dirty.slices])
    assert m.apply([], [], []) == DirtyRegion.none() and m.version == v + 1


def test_bad_input_is_refused():
    m = make()
    with pytest.raises(ConfigError):
        m.apply([len(SENSORS)], [0.1], [0.0])
    with pytest.raises(ConfigError):
        m.apply([1, 2], [0.1], [0.0, 0.0])
    with pytest.raises(ConfigError):
        m.forget([-1])
