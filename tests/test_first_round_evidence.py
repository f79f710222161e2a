"""Issue 14: a new obstacle is unsafe after its first sensor round, and noise raises no false alarm.

The evidence rule (``AggregationConfig.drop_on_closer_m``, docs/MODEL.md "Drop on jump"): an
echo nearer than every range in its sensor's window drops the window at once; a farther jump
drops it only when the next reading confirms it. Against the old rule (every jump at once, an
echo appearing within delta_r of the maximum range no jump, ``drop_on_closer_m=None``) on the
paper's scenarios with their simulated sonars.
"""

import copy
from pathlib import Path

import numpy as np
import pytest

from ccd_server.mapping.cones import ConeTable
from ccd_server.mapping.fuzzy_map import FuzzyMap, ReferenceFuzzyMap
from sensor_nodes.sonar import SonarSimulator
from wsn_common.config import (AggregationConfig, AreaConfig, SensorLayoutConfig, SensorModelConfig, SensorPlacement,
                               load_config)
from wsn_common.geometry import Grid, build_sensor_array, scenario_sensors
from wsn_common.world import World

CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
PERIOD_S = 0.05
OLD_RULE = {"drop_on_closer_m": None}


class Scene:
    """A scenario's sensors, cone table and simulated sonars (one per test, built once)."""

    def __init__(self, name: str) -> None:
        self.cfg = load_config(CONFIGS_DIR / f"{name}.toml")
        self.grid = Grid.from_config(self.cfg.area)
        self.sensors = scenario_sensors(self.cfg)
        self.cones = ConeTable.build(self.grid, self.sensors, self.cfg.sensor_model)
        self.idx = np.arange(len(self.sensors))
        self.X, self.Y = self.grid.world_points()

    def fuzzy_map(self, **agg) -> FuzzyMap:
        return FuzzyMap(self.grid, self.sensors, self.cfg.sensor_model,
                        self.cfg.aggregation.model_copy(update=agg), cones=self.cones)

    def world(self, boxes=()) -> World:
        w = World(self.cfg.world, self.grid)
        for i, (lo, hi) in enumerate(boxes):
            w.add(f"t{i}", {"type": "rect", "min": list(lo), "max": list(hi)})
        return w


@pytest.fixture(scope="module", params=["paper_dynamic", "paper_static"])
def scene(request) -> Scene:
    return Scene(request.param)


def _rounds_until_unsafe(scene: Scene, boxes, seed: int, max_rounds: int = 8, **agg) -> list[int | None]:
    """Node rounds each box needs until every raster point inside it has S < safe_threshold."""
    sim = SonarSimulator(scene.sensors, scene.cfg.sensor_model, seed)
    warm = scene.fuzzy_map(**agg)
    geo0 = scene.world().geometry()
    for k in range(scene.cfg.aggregation.window_readings):
        warm.apply(scene.idx, sim.read(geo0).ranges, np.full(scene.idx.size, k * PERIOD_S))
    out = []
    for lo, hi in boxes:
        m = copy.deepcopy(warm)
        geo = scene.world([(lo, hi)]).geometry()
        inside = (scene.X >= lo[0]) & (scene.X <= hi[0]) & (scene.Y >= lo[1]) & (scene.Y <= hi[1])
        got = None
        for r in range(1, max_rounds + 1):
            m.apply(scene.idx, sim.read(geo).ranges, np.full(scene.idx.size, (20 + r) * PERIOD_S))
            if m.sets().S[inside].max() < scene.cfg.planner.safe_threshold:
                got = r
                break
        out.append(got)
    return out


def _boxes(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """0.1 m boxes and 0.8 m walls at random places of the 5 m area, away from its edges."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        c = rng.uniform(0.6, 4.4, 2)
        half = np.array([0.05, 0.05]) if i % 2 else (np.array([0.4, 0.05]) if rng.random() < 0.5 else np.array([0.05, 0.4]))
        out.append((c - half, c + half))
    return out


def test_new_obstacles_are_unsafe_after_their_first_round(scene):
    """All but at most one of 40 (the residue: a sensor that sees the new face within
    ``drop_on_closer_m`` of its maximum range, which one reading cannot tell from noise), and
    none later than the second round; the old rule left parts of several safe for up to 14."""
    boxes = _boxes(40, seed=3)
    now = _rounds_until_unsafe(scene, boxes, seed=1)
    old = _rounds_until_unsafe(scene, boxes, seed=1, **OLD_RULE)
    first_now, first_old = sum(r == 1 for r in now), sum(r == 1 for r in old)
    assert first_now >= len(boxes) - 1 and all(r is not None and r <= 2 for r in now)
    assert first_now > first_old  # the old rule kept part of some of them safe for more rounds


def _false_alarms(scene: Scene, seeds, rounds: int, **agg) -> tuple[int, int, int]:
    """A static scene (the scenario's world plus boxes and walls) read with noise, 5 % multipath
    and 5 % dropout: (point-rounds unsafe where the noise-free map is safe, the same where it is
    safe by the planner's block hysteresis more, window drops), after the windows filled."""
    model = scene.cfg.sensor_model.model_copy(update={"multipath_prob": 0.05, "dropout_prob": 0.05})
    clean_model = model.model_copy(update={"noise_std_m": 0.0, "multipath_prob": 0.0, "dropout_prob": 0.0})
    thr = scene.cfg.planner.safe_threshold
    false_unsafe = clear_false = drops = 0
    for seed in seeds:
        geo = scene.world(_boxes(18, seed=100 + seed)).geometry()
        ref = scene.fuzzy_map()
        clean = SonarSimulator(scene.sensors, clean_model, seed)
        for k in range(scene.cfg.aggregation.window_readings):
            ref.apply(scene.idx, clean.read(geo).ranges, np.full(scene.idx.size, k * PERIOD_S))
        S_ref = ref.sets().S
        m = scene.fuzzy_map(**agg)
        sim = SonarSimulator(scene.sensors, model, [seed, 7])
        for k in range(rounds):
            rd = sim.read(geo)
            before = m.window_fill()
            m.apply(scene.idx[rd.sent], rd.ranges[rd.sent], np.full(int(rd.sent.sum()), k * PERIOD_S))
            m.expire(k * PERIOD_S)
            if k >= 2 * scene.cfg.aggregation.window_readings:
                S = m.sets().S
                false_unsafe += int(np.count_nonzero((S_ref >= thr) & (S < thr)))
                clear_false += int(np.count_nonzero((S_ref >= thr + scene.cfg.planner.block_hysteresis) & (S < thr)))
                drops += int(np.count_nonzero(rd.sent & (m.window_fill() == 1) & (before >= 2)))
    return false_unsafe, clear_false, drops


def test_noise_raises_fewer_false_alarms_than_the_old_rule(scene):
    """Multipath made the old rule drop a window twice (too long, then normal again); the new
    one drops ~6x less often and so keeps more of the noise-free map's safe points safe."""
    seeds, rounds = (0,), 100
    now = _false_alarms(scene, seeds, rounds)
    old = _false_alarms(scene, seeds, rounds, **OLD_RULE)
    assert now[0] < old[0] and now[1] < old[1] and now[2] < old[2] / 3


# ---- the rule, one sensor at a time ---------------------------------------------------------------
MODEL = SensorModelConfig()  # max range 0.3 m, delta_r 0.05 m
GRID = Grid.from_config(AreaConfig(width_m=1.0, height_m=1.0))
ONE = build_sensor_array(GRID, SensorLayoutConfig(kind="explicit", sensors=[
    SensorPlacement(id=0, x_m=0.0, y_m=0.5, heading_rad=0.0)]), MODEL)


@pytest.fixture(params=[FuzzyMap, ReferenceFuzzyMap])
def one(request):
    return request.param(GRID, ONE, MODEL, AggregationConfig(window_readings=20, drop_on_jump_m=0.1,
                                                             drop_on_closer_m=0.02))


def _feed(m, ranges, t0=0.0):
    m.apply(np.zeros(len(ranges), int), np.asarray(ranges, float), t0 + np.arange(len(ranges)) * PERIOD_S)
    return int(m.window_fill([0])[0])


def test_an_echo_appearing_near_the_maximum_range_is_a_new_obstacle(one):
    assert _feed(one, [np.nan] * 10) == 10
    assert _feed(one, [0.275], 1.0) == 1  # 0.025 m inside the range: not the flicker of a far wall


def test_an_echo_within_the_margin_of_the_window_is_noise(one):
    assert _feed(one, [0.2, 0.21, 0.195, 0.205]) == 4
    assert _feed(one, [0.18], 1.0) == 5  # 0.015 m below the nearest: kept
    assert _feed(one, [0.155], 1.1) == 1  # 0.025 m below it: a new obstacle


def test_one_multipath_echo_costs_no_history_but_a_confirmed_departure_does(one):
    assert _feed(one, [0.2] * 8) == 8
    assert _feed(one, [np.nan, 0.2], 1.0) == 10  # one echo too long (beyond the range: lost), then normal
    assert _feed(one, [0.28, 0.2], 1.2) == 12  # one 0.08 m too long: within drop_on_jump_m anyway
    assert _feed(one, [np.nan], 1.4) == 13  # the obstacle may be gone ...
    assert _feed(one, [np.nan], 1.5) == 1  # ... and the next reading confirms it
