"""Sonar simulation: noise statistics, clipping, dropouts, multipath, seeding, speed."""

import math
import time

import numpy as np
import pytest

from wsn_common.config import AreaConfig, SensorLayoutConfig, SensorModelConfig, WorldConfig
from wsn_common.geometry import Grid, SensorArray, build_sensor_array
from wsn_common.cone_geometry import WorldGeometry
from sensor_nodes.sonar import SonarSimulator
from wsn_common.world import World

N = 20_000  # identical sensors: one read() gives N independent samples


def facing_wall(distance, n=N, max_range=0.3) -> tuple[SensorArray, WorldGeometry]:
    """n sensors at the origin heading +x; a wall (long thin box) at x = distance."""
    sensors = SensorArray(np.arange(n, dtype=np.int64), np.zeros(n), np.zeros(n), np.zeros(n),
                          np.full(n, math.pi / 2), np.full(n, max_range))
    wall = [(distance, -1.0), (distance + 0.1, -1.0), (distance + 0.1, 1.0), (distance, 1.0)]
    return sensors, WorldGeometry.from_primitives(polygons=[wall])


def model(**kw) -> SensorModelConfig:
    base = dict(noise_std_m=0.0, dropout_prob=0.0, multipath_prob=0.0)
    return SensorModelConfig(**(base | kw))


def sigma(p, n=N):
    return math.sqrt(p * (1 - p) / n)


def test_gaussian_noise_mean_and_std():
    s, g = facing_wall(0.15)
    r = SonarSimulator(s, model(noise_std_m=0.01), seed=1).read(g, t=2.5)
    assert r.t == 2.5 and r.sent.all()
    np.testing.assert_allclose(r.true_m, 0.15)
    assert r.ranges.mean() == pytest.approx(0.15, abs=4 * 0.01 / math.sqrt(N))
    assert r.ranges.std() == pytest.approx(0.01, rel=0.03)


def test_noisy_echo_beyond_range_is_no_echo_and_clipped_at_zero():
    s, g = facing_wall(0.295)
    r = SonarSimulator(s, model(noise_std_m=0.01), seed=2).read(g)
    lost = np.isnan(r.ranges)
    p = 0.5 * math.erfc(0.5 / math.sqrt(2))  # P(noise > 0.005 m) with sigma 0.01 m
    assert lost.mean() == pytest.approx(p, abs=4 * sigma(p))
    assert np.nanmax(r.ranges) <= 0.3
    # a sensor inside an obstacle reads 0; noise never makes a range negative
    s, g = facing_wall(-0.05)
    r = SonarSimulator(s, model(noise_std_m=0.01), seed=3).read(g)
    assert np.all(r.ranges >= 0.0)
    assert np.mean(r.ranges == 0.0) == pytest.approx(0.5, abs=4 * sigma(0.5))


def test_nothing_in_range_is_always_no_echo_even_with_multipath():
    s, g = facing_wall(0.5)
    r = SonarSimulator(s, model(noise_std_m=0.01, multipath_prob=1.0), seed=4).read(g)
    assert np.isnan(r.ranges).all() and np.isinf(r.true_m).all() and r.sent.all()


def test_dropout_rate_and_unsent_ranges():
    s, g = facing_wall(0.2)
    r = SonarSimulator(s, model(dropout_prob=0.2), seed=5).read(g)
    assert (~r.sent).mean() == pytest.approx(0.2, abs=4 * sigma(0.2))
    assert np.isnan(r.ranges[~r.sent]).all()
    np.testing.assert_allclose(r.ranges[r.sent], 0.2)


def test_multipath_rate_extra_length_and_loss_beyond_range():
    s, g = facing_wall(0.1)
    r = SonarSimulator(s, model(multipath_prob=0.3, multipath_extra_m=0.1), seed=6).read(g)
    long = r.ranges > 0.1 + 1e-12
    assert long.mean() == pytest.approx(0.3, abs=4 * sigma(0.3))
    extra = r.ranges[long] - 0.1
    assert extra.max() <= 0.1 and extra.mean() == pytest.approx(0.05, abs=0.003)  # U(0, 0.1)
    np.testing.assert_allclose(r.ranges[~long], 0.1)
    # true 0.25 m, range 0.3 m: an extra above 0.05 m carries the echo out of range -> lost
    s, g = facing_wall(0.25)
    r = SonarSimulator(s, model(multipath_prob=0.3, multipath_extra_m=0.1), seed=7).read(g)
    assert np.isnan(r.ranges).mean() == pytest.approx(0.15, abs=4 * sigma(0.15))


def test_same_seed_same_readings_other_seed_differs():
    s, g = facing_wall(0.2, n=500)
    m = model(noise_std_m=0.01, dropout_prob=0.1, multipath_prob=0.1)
    a, b, c = (SonarSimulator(s, m, seed=k) for k in (11, 11, 12))
    for _ in range(3):
        ra, rb, rc = a.read(g), b.read(g), c.read(g)
        np.testing.assert_array_equal(ra.ranges, rb.ranges)
        np.testing.assert_array_equal(ra.sent, rb.sent)
        assert not np.array_equal(ra.ranges, rc.ranges, equal_nan=True)
    # readings differ from round to round
    assert not np.array_equal(a.read(g).ranges, a.read(g).ranges, equal_nan=True)


def test_read_a_subset_by_position():
    s, g = facing_wall(0.2, n=10)
    s = SensorArray(s.ids + 100, s.x_m, s.y_m, s.heading_rad, s.aperture_rad, s.max_range_m)
    r = SonarSimulator(s, model(), seed=0).read(g, index=[7, 2])
    np.testing.assert_array_equal(r.ids, [107, 102])
    np.testing.assert_allclose(r.ranges, [0.2, 0.2])
    assert len(r) == 2


def test_paper_setup_read_is_light():
    # 1600 corner sensors of the paper's area and 5 boxes (20 edges)
    grid = Grid.from_config(AreaConfig())
    m = SensorModelConfig(dropout_prob=0.05, multipath_prob=0.05)
    sensors = build_sensor_array(grid, SensorLayoutConfig(), m)
    boxes = [{"id": f"b{k}", "shape": {"type": "rect", "min": [0.5 + k, 1.0],
                                       "max": [1.0 + k, 1.25]}} for k in range(5)]
    geometry = World(WorldConfig(obstacles=boxes), grid).geometry()
    sim = SonarSimulator(sensors, m, seed=0)
    r = sim.read(geometry)  # compile
    assert len(sensors) == 1600 and np.isfinite(r.true_m).sum() > 50
    t0 = time.perf_counter()
    for _ in range(20):
        sim.read(geometry)
    per_read = (time.perf_counter() - t0) / 20
    assert per_read < 0.005  # 20 Hz leaves 50 ms per round
