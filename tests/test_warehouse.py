"""configs/warehouse.toml and the pure side of its live run (ccd_server/tools/warehouse_trips.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ccd_server.tools.warehouse_trips import (DEPOT_XY, DOCK_XY, allowed_raster, home_spots, pick_spots,
                                              reachable, robot_legs)
from wsn_common.polylines import path_clearance, point_ahead
from wsn_common.config import load_config
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.gridsearch import xy_to_rc
from wsn_common.tiling import TileLayout

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "warehouse.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


def test_the_file_says_everything_the_live_run_needs(cfg):
    assert (cfg.area.width_m, cfg.area.height_m) == (50.0, 50.0)
    assert len(scenario_sensors(cfg)) >= 10_000
    assert cfg.ccd.tiles is not None
    layout = TileLayout.of(Grid.from_config(cfg.area), cfg.ccd.tiles)
    assert len(layout.tiles) >= 2
    assert cfg.nodes.count == 2
    kinds = {o.id.split("_")[0] for o in cfg.world.obstacles}
    assert {"rack", "pallet", "person"} <= kinds
    assert any(o.appear_s for o in cfg.world.obstacles if o.id.startswith("person"))
    assert any(o.disappear_s for o in cfg.world.obstacles if o.id.startswith("person"))


def test_depot_and_dock_are_free_and_joined(cfg):
    grid = Grid.from_config(cfg.area)
    clear = allowed_raster(cfg, grid, 1.0)  # a metre around them, every obstacle (timed too) counted
    for xy in (DEPOT_XY, DOCK_XY):
        assert clear[xy_to_rc(grid, *xy)]
    assert reachable(cfg, cfg.robot.radius_m, DEPOT_XY, [DOCK_XY]) == [True]


def test_home_spots_start_at_the_centre_and_keep_apart(cfg):
    spots = home_spots(cfg, DEPOT_XY, 20, 1.5, cfg.robot.radius_m + 0.15)
    assert spots[0] == DEPOT_XY and len(set(spots)) == 20
    d = np.hypot(*(np.asarray(spots)[:, None, :] - np.asarray(spots)[None, :, :]).transpose(2, 0, 1))
    assert d[np.triu_indices(20, 1)].min() >= 1.5 - 1e-9
    assert home_spots(cfg, DOCK_XY, 20, 1.5, cfg.robot.radius_m + 0.15)[0] == DOCK_XY
    with pytest.raises(ValueError):
        home_spots(cfg, DEPOT_XY, 10, 20.0, 0.45)  # a 20 m lattice holds 9 spots on the floor


def test_every_pick_spot_is_in_an_aisle_and_reachable(cfg):
    picks = pick_spots(cfg, 1.2, 1.6)
    assert len(picks) > 100
    grid = Grid.from_config(cfg.area)
    free = allowed_raster(cfg, grid, 1.2)
    assert all(free[xy_to_rc(grid, *p)] for p in picks)
    assert all(reachable(cfg, cfg.robot.radius_m, DEPOT_XY, picks))


def test_legs_cycle_picks_dock_and_depot():
    picks = [(1.0, 1.0), (2.0, 2.0), (3.0, 3.0)]
    legs = robot_legs(0, picks, (5.0, 5.0), (45.0, 45.0), 12, np.random.default_rng(1))
    assert [leg.kind for leg in legs[:6]] == ["pick", "pick", "dock", "pick", "pick", "depot"]
    assert legs[2].xy == (45.0, 45.0) and legs[5].xy == (5.0, 5.0)
    assert all(leg.xy in picks for leg in legs if leg.kind == "pick")


def test_point_ahead_and_clearance():
    wps = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    p, left = point_ahead(wps, np.array([0.5, 0.1]), 2.0)
    assert np.allclose(p, [2.0, 0.5]) and left == pytest.approx(3.5)
    assert point_ahead(wps, np.array([0.5, 0.0]), 4.0)[0] is None
    assert path_clearance(wps, np.array([0.9, -0.1]), np.array([1.1, 0.1])) == 0.0
    assert path_clearance(wps, np.array([0.9, 0.5]), np.array([1.1, 0.7])) == pytest.approx(0.5, abs=1e-6)


def test_the_static_fuzzy_map_leaves_every_aisle_open(cfg):
    """Built from the scenario's readings (10,000 sonars, 15 rounds, racks only): every point
    where the robot's disc clears the racks is safe on the fuzzy map for that disc, and every
    pick spot is. With the longer 1.0 m range this fails: a sonar then sees the rack face one
    cell away and its echo arc closes parts of the cross aisles (docs/WAREHOUSE.md)."""
    from ccd_server.tools.offline import build_map
    from wsn_common.discs import dilate_disc

    racks_only = cfg.model_copy(update={"world": cfg.world.model_copy(update={"obstacles": [
        o for o in cfg.world.obstacles if o.appear_s is None]})})
    arrays, _ = build_map(racks_only, cfg.aggregation.window_readings)
    grid = Grid.from_config(cfg.area)
    pts = cfg.robot.radius_m / grid.resolution_m
    unsafe = dilate_disc(~(arrays["S"] >= cfg.planner.safe_threshold), pts)
    drivable = ~dilate_disc(arrays["truth"].astype(bool), pts, outside=True)
    assert drivable.sum() > 100_000
    assert not np.any(unsafe & drivable)
    # with a margin: a sonar's window short of a third of its readings keeps the floor safe
    assert arrays["S"][drivable].min() >= cfg.planner.safe_threshold + 0.1
    assert not any(unsafe[xy_to_rc(grid, *p)] for p in pick_spots(cfg, 1.2, 1.6))


def test_a_box_goes_where_the_robot_was_headed_before_anything_slow_runs(cfg, monkeypatch):
    """``reroutes`` puts the box at the point it chose at once: which nodes see it is worked out
    after the plan (the first call compiles a kernel for seconds on a cold numba cache, and a box
    placed after that landed on the robot, which had driven on)."""
    import time

    from ccd_server.tools import warehouse_run as wr

    order: list[str] = []

    class FakeObserver:
        def __init__(self):
            self.t_add = None

        def latest(self):
            now = time.time()
            plan = {"reason": "new_goal", "final": True, "waypoints": [[6.0, 10.0], [40.0, 10.0]]}
            return {"r1": plan}, {"r1": (now, 6.0, 10.0)}

        def command(self, op, oid, shape=None):
            order.append(op)
            if op == "add":
                self.t_add = time.time()

        def plans_since(self, rid, t):
            # an avoiding plan 20 ms after the box: round the box by 1 m to the north
            if self.t_add is None or time.time() < self.t_add + 0.02:
                return []
            return [(self.t_add + 0.02, {"reason": "map_changed",
                                         "waypoints": [[6.0, 10.0], [7.0, 11.0], [8.5, 11.0], [40.0, 10.0]]})]

        def events_of(self, oid, kind):
            return [{"node_id": "node0", "stamp": self.t_add + 0.005}]

    def slow_seeing(cfg, lo, hi, n_nodes):
        order.append("seeing")
        time.sleep(0.3)
        return ["node0"]

    monkeypatch.setattr(wr, "nodes_seeing_box", slow_seeing)
    monkeypatch.setattr(wr, "RECOVER_S", 0.0)
    records, timeouts = wr.reroutes(cfg, FakeObserver(), time.time() + 0.05, np.random.default_rng(0), lambda: None)
    assert order[:3] == ["add", "remove", "seeing"] and timeouts == 0
    assert records and all(r["delay_ms"] < 100 for r in records)
