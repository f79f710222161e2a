"""Compile the numba kernels before a service goes live (pure).

numba compiles a kernel on its first call (seconds per kernel on a cold machine; later runs
load the on-disk cache). A CCD that compiled while serving would stall its event loop at the
first reading burst or the first robot goal, and a robot would see its plans go stale. So the
services call ``compile_kernels`` at start-up: it runs every kernel the live path uses once, on
a tiny scenario with the same settings (so the same compiled signatures), and touches nothing
of the real map.
"""

from __future__ import annotations

import numpy as np

from wsn_common.cone_geometry import first_hit_circles

from ccd_server.mapping.baselines import LogOddsGrid
from wsn_common.config import ScenarioConfig
from ccd_server.planning.costmap import CostField
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, build_sensor_array
from wsn_common.gridsearch import IncrementalPlanner, Plan
from wsn_common.regions import DirtyRegion


def compile_kernels(cfg: ScenarioConfig) -> None:
    """Exercise the map, baseline, robot-filter and planner kernels once."""
    area = cfg.area.model_copy(update={
        "width_m": cfg.area.cell_m * 4, "height_m": cfg.area.cell_m * 4})
    grid = Grid.from_config(area)
    layout = cfg.sensors.model_copy(update={"kind": "cell_corners", "vertex_stride": 1, "sensors": []})
    sensors = build_sensor_array(grid, layout, cfg.sensor_model)
    n = len(sensors)
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    idx = np.arange(n, dtype=np.int64)
    ranges = np.where(idx % 2 == 0, 0.1, np.nan)
    for t in (0.0, 0.05):
        fmap.apply(idx, ranges, np.full(n, t))
    fmap.apply(idx, np.full(n, 0.2), np.full(n, 0.1))  # jumps drop windows
    fmap.hold(idx[:2], np.full(2, 0.2))
    fmap.expire(10.0)
    fmap.forget(idx[:1])
    fmap.sets()
    LogOddsGrid(grid, sensors, cfg.sensor_model, cfg.baselines, cones=fmap.cones).apply(idx, ranges)
    first_hit_circles(sensors.x_m, sensors.y_m, sensors.heading_rad, sensors.aperture_rad,
                      sensors.max_range_m, 0.25, 0.25, 0.05)
    radius = min(cfg.robot.radius_m, grid.width_m / 8)
    cost = CostField(grid.shape, grid.resolution_m, cfg.planner, radius)
    free = np.ones(grid.shape)
    cost.update(free, np.zeros(grid.shape), None)
    k = cost.margin + 2  # start and goal clear of the border's footprint band
    rows, cols = grid.shape
    planner = IncrementalPlanner(cost.weight, cost.lethal, (rows - 1 - k, cols - 1 - k),
                                 resolution_m=grid.resolution_m)
    first = planner.plan((k, k))
    blocked = free.copy()
    blocked[rows // 2, : cols // 2] = 0.0  # a wall half across: the repair must go around it
    changed = cost.update(blocked, np.full(grid.shape, 0.5), DirtyRegion.full(grid.shape))
    planner.update(changed, cost.weight, cost.lethal)
    second = planner.plan((k + 1, k))
    if not (isinstance(first, Plan) and isinstance(second, Plan)):
        raise RuntimeError(f"kernel warm-up did not plan: {first}, {second}")
