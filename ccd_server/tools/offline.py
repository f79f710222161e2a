"""The paper's first experiment, offline: simulate N rounds of every sensor, build the maps.

One process, no network: the same ``World`` and ``SonarSimulator`` the sensor nodes run, the
same ``FuzzyMap`` and baselines the CCD runs. Rounds are ``1 / nodes.rate_hz`` apart in
scenario time, so the time window behaves as it does live.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from sensor_nodes.sonar import SonarSimulator
from wsn_common.world import World

from ccd_server.mapping.baselines import LogOddsGrid
from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, scenario_sensors
from ccd_server.mapping.map_core import map_arrays


def build_map(
    cfg: ScenarioConfig,
    rounds: int,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Arrays of the map file after ``rounds`` rounds, and timings in seconds."""
    if rounds < 1:
        raise ConfigError("rounds must be >= 1")
    t0 = time.perf_counter()
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    world = World(cfg.world, grid)
    sonar = SonarSimulator(sensors, cfg.sensor_model, cfg.world.seed)
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    logodds = LogOddsGrid(grid, sensors, cfg.sensor_model, cfg.baselines, cones=fmap.cones)
    t_setup = time.perf_counter() - t0
    period = 1.0 / cfg.nodes.rate_hz
    t_sim = t_map = 0.0
    for k in range(rounds):
        t = k * period
        a = time.perf_counter()
        world.advance(t)
        readings = sonar.read(world.geometry(), t)
        idx = np.flatnonzero(readings.sent)
        b = time.perf_counter()
        fmap.expire(t)
        fmap.apply(idx, readings.ranges[idx], np.full(idx.size, t))
        logodds.apply(idx, readings.ranges[idx])
        c = time.perf_counter()
        t_sim += b - a
        t_map += c - b
        if progress is not None:
            progress(k + 1, rounds)
    arrays = map_arrays(cfg, grid, fmap, logodds, world.rasterize())
    timings = {"setup_s": t_setup, "simulate_s": t_sim, "map_update_s": t_map,
               "total_s": time.perf_counter() - t0, "readings": float(rounds * len(sensors))}
    return arrays, timings
