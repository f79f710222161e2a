"""The occupancy baselines as the planning map: pure conversions, the navigator on them, and the
live map service handing them to the navigation (``planner.map.kind``)."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.mapping.baselines import LogOddsGrid, binary_occupancy, logit
from ccd_server.mapping.fuzzy_map import FuzzyMap
from ccd_server.planning.baseline_costs import PlanningMap, binary_sets, cell_aligned, logodds_sets
from ccd_server.planning.navigation import Navigator
from ccd_server.service.map_service import MapService
from sensor_nodes.sonar import SonarSimulator
from wsn_common.config import config_from_dict
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.protocol import Goal, Pose
from wsn_common.regions import DirtyRegion
from wsn_common.world import World

from conftest import wait_for
from memory_ccd import PlayedNode
from test_map_service import small_cfg

# 2 m x 1 m, 8 x 4 cells of 0.25 m, 80 x 40 raster points; a box in the middle of the floor
FLOOR = {"area": {"width_m": 2.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
         "world": {"obstacles": [{"id": "box", "shape": {"type": "rect", "min": [0.9, 0.3], "max": [1.05, 0.7]}}]},
         "aggregation": {"window_s": 30.0}}


def floor_cfg(kind: str = "fuzzy", **map_fields):
    return config_from_dict({**FLOOR, "planner": {"map": {"kind": kind, **map_fields}}})


def built_maps(cfg, rounds: int = 30):
    """The fuzzy and log-odds maps of ``rounds`` simulated rounds of every sensor."""
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    lo = LogOddsGrid(grid, sensors, cfg.sensor_model, cfg.baselines, cones=fmap.cones)
    world = World(cfg.world, grid)
    sonar = SonarSimulator(sensors, cfg.sensor_model, 0)
    for k in range(rounds):
        r = sonar.read(world.geometry(), 0.05 * k)
        idx = np.flatnonzero(r.sent)
        fmap.apply(idx, r.ranges[idx], np.full(idx.size, 0.05 * k))
        lo.apply(idx, r.ranges[idx])
    return grid, fmap, lo, world.rasterize()


# ---- pure conversions ----------------------------------------------------------------------------------
def test_logodds_sets_block_above_the_threshold_and_weight_by_probability():
    lo = np.array([[-3.0, 0.0, float(logit(0.6)) - 1e-9, float(logit(0.6)) + 1e-6, 5.0]])
    sets = logodds_sets(lo, occupied_probability=0.6, unknown_free=True)
    np.testing.assert_array_equal(sets.S, [[1, 1, 1, 0, 0]])
    np.testing.assert_allclose(sets.U, 1 / (1 + np.exp(-lo)))
    pessimistic = logodds_sets(lo, occupied_probability=0.6, unknown_free=False)
    np.testing.assert_array_equal(pessimistic.S, [[1, 0, 1, 0, 0]])  # never seen: blocked


def test_cell_aligned_grows_to_whole_cells_and_stays_inside():
    grid = Grid.from_config(floor_cfg().area)  # 10 points per cell
    assert cell_aligned(grid, DirtyRegion(3, 12, 25, 26)) == DirtyRegion(0, 20, 20, 30)
    assert cell_aligned(grid, DirtyRegion(30, 40, 79, 80)) == DirtyRegion(30, 40, 70, 80)
    assert cell_aligned(grid, DirtyRegion.none()).is_empty


def test_binary_sets_of_any_region_are_the_papers_grid_cut_to_it():
    cfg = floor_cfg()
    grid, _fmap, lo, _truth = built_maps(cfg)
    p = cfg.baselines.occupied_probability
    full = binary_occupancy(grid, lo.logodds, p).astype(float)
    assert 0 < full.mean() < 1  # some cells blocked, not all
    whole = binary_sets(grid, lo.logodds, p)
    np.testing.assert_array_equal(whole.S, 1.0 - full)
    np.testing.assert_array_equal(whole.U, full)
    region = DirtyRegion(7, 23, 31, 58)  # not on cell boundaries
    part = binary_sets(grid, lo.logodds, p, region)
    np.testing.assert_array_equal(part.S, 1.0 - full[region.slices])
    # every cell is all blocked or all free
    cells = whole.S.reshape(4, 10, 8, 10)
    assert np.all(cells.min(axis=(1, 3)) == cells.max(axis=(1, 3)))


def test_planning_map_needs_the_logodds_grid_for_a_baseline():
    cfg = floor_cfg("binary")
    grid, fmap, lo, _ = built_maps(cfg, rounds=2)
    with pytest.raises(ConfigError, match="log-odds"):
        PlanningMap(cfg, grid, fmap, None)
    fuzzy = PlanningMap(floor_cfg("fuzzy"), grid, fmap, None)
    region = DirtyRegion(0, 10, 0, 10)
    np.testing.assert_array_equal(fuzzy.sets(region).S, fmap.sets(region).S)
    assert fuzzy.widen(DirtyRegion(3, 4, 3, 4)) == DirtyRegion(3, 4, 3, 4)
    assert PlanningMap(cfg, grid, fmap, lo).widen(DirtyRegion(3, 4, 3, 4)) == DirtyRegion(0, 10, 0, 10)


def test_config_refuses_an_unknown_map_kind():
    with pytest.raises(ConfigError):
        floor_cfg("sonar")


# ---- the navigator on the baselines --------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["binary", "logodds"])
def test_the_navigator_plans_around_what_the_baseline_marks_occupied(kind):
    cfg = floor_cfg(kind)
    grid, fmap, lo, truth = built_maps(cfg)
    planning = PlanningMap(cfg, grid, fmap, lo)
    sets = planning.sets(DirtyRegion.full(grid.shape))
    nav = Navigator(cfg, grid)
    nav.map_changed(DirtyRegion.full(grid.shape), sets.S, sets.U)
    nav.set_pose("r", Pose(x=0.3, y=0.5, theta=0.0, stamp=0.0), 0.0)
    nav.set_goal("r", Goal(x=1.7, y=0.5), 0.0)
    msgs = dict(nav.due(0.0, 1))
    assert msgs["r"].waypoints, "a plan around the box"
    path = nav.robots["r"].plan_path
    blocked = sets.S < cfg.planner.safe_threshold
    assert blocked[truth > 0].any(), "the baseline saw the box"  # its faces (the sonars never see inside)
    r_pts = cfg.robot.radius_m / grid.resolution_m

    def clearance_pts(mask: np.ndarray) -> float:
        ii, jj = np.nonzero(mask)
        return float(np.hypot(path[:, None, 0] - ii[None, :], path[:, None, 1] - jj[None, :]).min())

    assert clearance_pts(blocked) > r_pts - 1e-9, "the footprint never touches a blocked point"
    assert clearance_pts(truth > 0) > r_pts - 1.0, "nor the box (one raster point of slack)"
    if kind == "binary":  # whole cells: the robot keeps off the box's cells, not just the box
        cells = np.unique(grid.cell_id_raster()[truth > 0])
        on_path = np.unique(grid.cell_id_raster()[path[:, 0], path[:, 1]])
        assert not set(cells) & set(on_path)


# ---- the live map service hands the baseline to the navigation -----------------------------------------
async def test_map_service_gives_the_navigation_the_binary_grid_in_whole_cells(network):
    cfg = small_cfg(planner={"map": {"kind": "binary"}})
    service = MapService(cfg, network.bus())
    regions: list[DirtyRegion] = []
    service.map_listeners.append(regions.append)
    await service.start()
    node = PlayedNode(cfg, network)
    node.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        import time

        now = time.time()
        for k in range(10):
            node.put(node.round(now + 0.05 * k, range_m=0.1))
        network.settle()
        await wait_for(lambda: service.status().readings_applied == 640, what="readings applied")
        await wait_for(lambda: regions, what="the navigation told of a change")
        k = service.grid.points_per_cell
        for r in regions:
            assert r.row0 % k == 0 and r.col0 % k == 0 and r.row1 % k == 0 and r.col1 % k == 0
        full = DirtyRegion.full(service.grid.shape)
        got = service.sets(full)
        want = binary_sets(service.grid, service.core.logodds.logodds, cfg.baselines.occupied_probability)
        np.testing.assert_array_equal(got.S, want.S)
        assert (got.S == 0).any() and not hasattr(got, "E")  # the grid, not the fuzzy sets
    finally:
        await service.stop()


async def test_map_service_default_still_gives_the_fuzzy_sets(network):
    cfg = small_cfg()
    service = MapService(cfg, network.bus())
    await service.start()
    try:
        region = DirtyRegion(0, 5, 0, 5)
        np.testing.assert_array_equal(service.sets(region).S, service.core.map.sets(region).S)
    finally:
        await service.stop()
