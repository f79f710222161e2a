"""Firing schedules (sensor_nodes.firing_schedule): DSatur colourings of the overlap graph."""

from __future__ import annotations

import numpy as np
import pytest

from sensor_nodes.crosstalk import ConeOverlaps
from sensor_nodes.firing_schedule import FiringSchedule, dsatur, is_proper
from wsn_common.config import load_config
from wsn_common.geometry import Grid, scenario_sensors


def csr(n, edges):
    src = [a for a, b in edges] + [b for a, b in edges]
    dst = [b for a, b in edges] + [a for a, b in edges]
    order = np.argsort(src, kind="stable")
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(np.asarray(src, dtype=np.int64), minlength=n), out=offsets[1:])
    return offsets, np.asarray(dst, dtype=np.int64)[order]


@pytest.mark.parametrize("n, edges, colours", [
    (5, [(i, (i + 1) % 5) for i in range(5)], 3),                     # odd cycle
    (6, [(i, (i + 1) % 6) for i in range(6)], 2),                     # even cycle
    (5, [(a, b) for a in range(5) for b in range(a + 1, 5)], 5),      # K5
    (4, [], 1),                                                       # no edges
    (7, [(0, k) for k in range(1, 7)], 2),                            # a star
])
def test_dsatur_colours_small_graphs_properly_and_optimally(n, edges, colours):
    colour = dsatur(*csr(n, edges))
    assert colour.min() == 0
    assert int(colour.max()) + 1 == colours
    assert is_proper(np.asarray(edges, dtype=np.int64).reshape(-1, 2), colour)


def test_is_proper_catches_a_clash():
    assert not is_proper(np.array([[0, 1]]), np.array([2, 2]))


@pytest.mark.parametrize("seed", range(5))
def test_random_graphs_get_proper_colourings_within_the_greedy_bound(seed):
    rng = np.random.default_rng(seed)
    n = 80
    edges = sorted({tuple(sorted(map(int, rng.choice(n, 2, replace=False)))) for _ in range(400)})
    offsets, neighbours = csr(n, edges)
    colour = dsatur(offsets, neighbours)
    assert (colour >= 0).all()
    assert is_proper(np.asarray(edges), colour)
    assert colour.max() <= np.diff(offsets).max()  # never more than max degree + 1 colours


def test_the_paper_layout_schedule_is_proper_and_its_slots_partition_the_sensors():
    cfg = load_config("configs/paper_static.toml")
    ov = ConeOverlaps.of(Grid.from_config(cfg.area), scenario_sensors(cfg))
    sched = FiringSchedule.of("colouring", ov, cfg.nodes.rate_hz)
    assert is_proper(ov.pairs, sched.slot_of)
    assert ov.max_cover <= sched.n_slots <= np.diff(ov.adjacency()[0]).max() + 1
    fired = np.sum([sched.firing(s) for s in range(sched.n_slots)], axis=0)
    assert (fired == 1).all()  # each sensor pings exactly once per cycle of slots
    assert sched.sensor_rate_hz == pytest.approx(cfg.nodes.rate_hz / sched.n_slots)
    again = FiringSchedule.of("colouring", ov, cfg.nodes.rate_hz)
    assert np.array_equal(again.slot_of, sched.slot_of)  # every node computes the same


def test_slots_follow_the_scenario_clock():
    cfg = load_config("configs/paper_static.toml")
    ov = ConeOverlaps.of(Grid.from_config(cfg.area), scenario_sensors(cfg))
    sched = FiringSchedule.of("colouring", ov, 20.0)
    slots = [sched.slot_at(k / 20.0) for k in range(3 * sched.n_slots)]
    assert slots == [k % sched.n_slots for k in range(3 * sched.n_slots)]
    assert sched.slot_at(0.5 / 20.0) == 0  # a tick late within its period: the same slot
    none = FiringSchedule.of("none", ov, 20.0)
    assert none.n_slots == 1 and none.firing(none.slot_at(12.3)).all()
