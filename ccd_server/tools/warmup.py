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

from ccd_server.fleet.retreat import find_retreat
from ccd_server.fleet.schedule import ReservationTable, conflicts, stationary, tune
from ccd_server.mapping.baselines import LogOddsGrid
from ccd_server.mapping.tile_update import changed_points
from wsn_common.config import ScenarioConfig
from ccd_server.planning.costmap import CostField
from ccd_server.planning.footprint_layer import FootprintLayer
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, build_sensor_array
from wsn_common.gridsearch import IncrementalPlanner, Plan, polyline_supercover
from wsn_common.gridsearch.edges import path_cost
from wsn_common.regions import DirtyRegion


def compile_kernels(cfg: ScenarioConfig) -> None:
    """Exercise the map, baseline, robot-filter, tile-update, cost-field, planner and fleet
    kernels once."""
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
    path_cost(first.path_rc, cost.weight, np.zeros(grid.shape, dtype=bool), grid.resolution_m)  # a kept plan's cost
    polyline_supercover(second.waypoints_rc)  # a plan's way
    _cost_layers_and_tiles(cfg, grid, blocked, radius)
    _fleet(cfg, grid, free.astype(bool), radius)


def _cost_layers_and_tiles(cfg: ScenarioConfig, grid: Grid, s: np.ndarray, radius: float) -> None:
    """A shared footprint layer and a robot's field following it (the navigation's map path),
    and a tile worker's changed points."""
    layer = FootprintLayer(grid.shape, grid.resolution_m, cfg.planner, radius)
    u = np.full(grid.shape, 0.5)
    layer.update(s, u, None)
    cost = CostField(grid.shape, grid.resolution_m, cfg.planner, radius)
    cost.update(s, u, None)
    cost.set_own_body((grid.shape[0] / 2, grid.shape[1] / 2), radius, s)
    region = DirtyRegion.full(grid.shape)
    s2 = s.copy()
    s2[: grid.shape[0] // 2] = 1.0
    cost.follow(layer.base, layer.weight, layer.update(s2, u, region), s2, region)
    sums = np.zeros(grid.shape + (2,), dtype=np.int64)
    sent = sums.copy()
    sums[0, 0] = 1
    changed_points(sums, sent)
    changed_points(sums, sent, DirtyRegion(0, 1, 0, 1))


def _fleet(cfg: ScenarioConfig, grid: Grid, free: np.ndarray, radius: float) -> None:
    """The fleet coordinator's kernels: velocity tuning against a reservation, conflicts and a
    retreat search (none runs until two robots meet, which is mid-service)."""
    fc = cfg.fleet
    n_steps = max(1, int(round(fc.horizon_s / fc.step_s)))  # FleetCoordinator's
    table = ReservationTable(n_steps)
    middle = (grid.width_m / 2, grid.height_m / 2)
    table.add("other", stationary(middle, n_steps), radius)
    path = np.array([[radius, middle[1]], [grid.width_m - radius, middle[1]]])
    tune(path, radius, cfg.robot.max_speed_mps, fc.step_s, table, fc.separation_margin_m)
    conflicts(stationary(path[0], n_steps), radius, table, fc.separation_margin_m)
    avoid = np.array([middle])
    clear = np.array([2 * radius])
    first = find_retreat(free, grid, (middle[0] + radius / 2, middle[1]), avoid, clear, grid.width_m)
    if first is not None:
        find_retreat(free, grid, (middle[0] + radius / 2, middle[1]), avoid, clear, grid.width_m,
                     keep_target_xy=first.target_xy)
