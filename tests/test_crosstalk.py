"""The overlap graph and the crosstalk effect (sensor_nodes.crosstalk), with arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensor_nodes.crosstalk import ConeOverlaps, Crosstalk
from sensor_nodes.firing_schedule import FiringSchedule
from wsn_common.config import AreaConfig
from wsn_common.geometry import Grid, SensorArray

GRID = Grid.from_config(AreaConfig(width_m=2.0, height_m=2.0, cell_m=0.25, resolution_m=0.025))


def sensors(xyh, aperture_deg=90.0, range_m=0.3) -> SensorArray:
    a = np.asarray(xyh, dtype=float).reshape(-1, 3)
    n = a.shape[0]
    return SensorArray(np.arange(n, dtype=np.int64), a[:, 0], a[:, 1], a[:, 2],
                       np.full(n, np.deg2rad(aperture_deg)), np.full(n, range_m))


def brute_force(grid: Grid, s: SensorArray):
    """Per sensor, the raster points in its cone (centre within range and aperture), by loops
    over plain numpy: the reference the vectorised scan must match."""
    x, y = grid.world_points()
    x, y = x.reshape(-1), y.reshape(-1)
    masks, dists = [], []
    for i in range(len(s)):
        dx, dy = x - s.x_m[i], y - s.y_m[i]
        d = np.hypot(dx, dy)
        off = (np.arctan2(dy, dx) - s.heading_rad[i] + math.pi) % (2 * math.pi) - math.pi
        masks.append((d <= s.max_range_m[i]) & (np.abs(off) <= s.aperture_rad[i] / 2 + 1e-9))
        dists.append(d)
    return masks, dists


def test_facing_sensors_overlap_and_hear_each_other_directly():
    s = sensors([(0.5, 1.0, 0.0), (0.9, 1.0, math.pi)])  # 0.4 m apart, facing
    ov = ConeOverlaps.of(GRID, s)
    assert ov.pairs.tolist() == [[0, 1]]
    assert ov.direct_m[0] == pytest.approx(0.2)


def test_back_to_back_and_distant_sensors_do_not_overlap():
    s = sensors([(0.5, 1.0, math.pi), (0.6, 1.0, 0.0), (1.5, 1.5, 0.0)])
    ov = ConeOverlaps.of(GRID, s)
    assert ov.n_pairs == 0
    offsets, neighbours = ov.adjacency()
    assert offsets.tolist() == [0, 0, 0, 0] and neighbours.size == 0


def test_side_by_side_sensors_overlap_but_do_not_face():
    s = sensors([(0.5, 1.0, -math.pi / 2), (0.7, 1.0, -math.pi / 2)])  # both look down, 0.2 m apart
    ov = ConeOverlaps.of(GRID, s)
    assert ov.pairs.tolist() == [[0, 1]]
    assert np.isinf(ov.direct_m[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pairs_shared_points_and_reflector_ranges_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 30
    s = sensors(np.column_stack([rng.uniform(0.2, 1.8, n), rng.uniform(0.2, 1.8, n),
                                 rng.uniform(-math.pi, math.pi, n)]))
    ov = ConeOverlaps.of(GRID, s)
    masks, dists = brute_force(GRID, s)
    expected = {(a, b) for a in range(n) for b in range(a + 1, n) if np.any(masks[a] & masks[b])}
    assert {tuple(p) for p in ov.pairs.tolist()} == expected
    assert ov.max_cover == int(np.sum(masks, axis=0).max())
    occupied = rng.random(GRID.shape) < 0.05
    reflect = ov.reflect_m(occupied)
    flat = occupied.reshape(-1)
    for k, (a, b) in enumerate(ov.pairs.tolist()):
        shared = masks[a] & masks[b]
        pts = ov.points[ov.point_offsets[k]:ov.point_offsets[k + 1]]
        assert np.array_equal(np.sort(pts), np.flatnonzero(shared))
        hit = shared & flat
        want = 0.5 * (dists[a][hit] + dists[b][hit]).min() if hit.any() else np.inf
        assert reflect[k] == pytest.approx(want)


def crossfire_layout() -> SensorArray:
    """Two facing sensors (0, 1), one looking down beside them (2, overlaps both), one far away."""
    return sensors([(0.5, 1.0, 0.0), (0.9, 1.0, math.pi), (0.7, 1.15, -math.pi / 2), (1.8, 0.2, 0.0)])


def test_only_co_firing_overlapping_sensors_are_affected():
    s = crossfire_layout()
    ov = ConeOverlaps.of(GRID, s)
    assert {tuple(p) for p in ov.pairs.tolist()} == {(0, 1), (0, 2), (1, 2)}
    xt = Crosstalk(ov, np.arange(4), 1.0, seed=0)
    xt.set_reflectors(np.zeros(GRID.shape, dtype=bool))  # no obstacles: direct paths only
    true_m = np.full(4, np.inf)
    heard = xt.first_echo_m(true_m, np.ones(4, dtype=bool))
    assert heard[0] == pytest.approx(0.2) and heard[1] == pytest.approx(0.2)
    assert np.isinf(heard[2]) and np.isinf(heard[3])  # 2 overlaps but faces no one; 3 is alone
    # 1 does not fire: 0 hears nobody directly
    heard = xt.first_echo_m(true_m, np.array([True, False, True, True]))
    assert np.isinf(heard).all()
    # a nearer own echo comes first
    heard = xt.first_echo_m(np.array([0.1, 0.25, np.inf, np.inf]), np.ones(4, dtype=bool))
    assert heard[0] == pytest.approx(0.1) and heard[1] == pytest.approx(0.2)


def test_a_reflector_in_the_overlap_gives_the_half_path():
    s = crossfire_layout()
    ov = ConeOverlaps.of(GRID, s)
    occ = np.zeros(GRID.shape, dtype=bool)
    r, c = GRID.point_index(0.7, 0.95)  # below sensor 2, in all three cones
    occ[r, c] = True
    xt = Crosstalk(ov, np.arange(4), 1.0, direct=False, seed=0)
    xt.set_reflectors(occ)
    px, py = GRID.point_xy(r, c)
    heard = xt.first_echo_m(np.full(4, np.inf), np.ones(4, dtype=bool))
    d = np.hypot(s.x_m - px, s.y_m - py)
    assert heard[2] == pytest.approx(min(d[0] + d[2], d[1] + d[2]) / 2)
    assert heard[0] == pytest.approx(min(d[0] + d[1], d[0] + d[2]) / 2)
    assert np.isinf(heard[3])


def test_with_the_colouring_schedule_no_reading_is_affected():
    rng = np.random.default_rng(5)
    n = 60
    s = sensors(np.column_stack([rng.uniform(0.2, 1.8, n), rng.uniform(0.2, 1.8, n),
                                 rng.uniform(-math.pi, math.pi, n)]))
    ov = ConeOverlaps.of(GRID, s)
    assert ov.n_pairs > 0
    xt = Crosstalk(ov, np.arange(n), 1.0, seed=1)
    xt.set_reflectors(rng.random(GRID.shape) < 0.1)
    true_m = rng.uniform(0.05, 0.5, n)
    sched = FiringSchedule.of("colouring", ov, 20.0)
    for slot in range(sched.n_slots):
        assert np.array_equal(xt.first_echo_m(true_m, sched.firing(slot)), true_m)
    assert xt.heard == 0
    everyone = xt.first_echo_m(true_m, FiringSchedule.of("none", ov, 20.0).firing(0))
    assert np.any(everyone < true_m) and np.all(everyone <= true_m)


def test_receivers_are_a_node_share_and_a_subset_read():
    s = crossfire_layout()
    ov = ConeOverlaps.of(GRID, s)
    xt = Crosstalk(ov, np.array([1, 3]), 1.0, seed=0)  # this node hosts sensors 1 and 3
    xt.set_reflectors(np.zeros(GRID.shape, dtype=bool))
    heard = xt.first_echo_m(np.full(2, np.inf), np.ones(4, dtype=bool))
    assert heard[0] == pytest.approx(0.2) and np.isinf(heard[1])
    heard = xt.first_echo_m(np.full(1, np.inf), np.ones(4, dtype=bool), receivers=np.array([0]))
    assert heard[0] == pytest.approx(0.2)


def test_probability_and_seed():
    s = crossfire_layout()
    ov = ConeOverlaps.of(GRID, s)
    runs = []
    for _ in range(2):
        xt = Crosstalk(ov, np.arange(4), 0.3, seed=[7, 1])
        xt.set_reflectors(np.zeros(GRID.shape, dtype=bool))
        runs.append(np.array([xt.first_echo_m(np.full(4, np.inf), np.ones(4, dtype=bool))[0]
                              for _ in range(2000)]))
    assert np.array_equal(runs[0], runs[1])
    share = np.isfinite(runs[0]).mean()
    assert abs(share - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 2000)
    xt = Crosstalk(ov, np.arange(4), 0.0, seed=0)
    xt.set_reflectors(np.zeros(GRID.shape, dtype=bool))
    assert np.isinf(xt.first_echo_m(np.full(4, np.inf), np.ones(4, dtype=bool))).all()
