"""The in-process fleet simulator (``ccd_server.tools.fleet_sim``): its bookkeeping, its
obstacle rule, its random instances, and the swap that separates coordinated from independent
planning."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ccd_server.tools.fleet_sim import (
    APPEAR_MARGIN_M,
    InstanceRules,
    _Contacts,
    appear_clearance_m,
    random_instance,
    simulate_fleet,
)
from wsn_common.config import ObstacleConfig, config_from_dict, load_config
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.shapes import rasterize_shapes

ROOT = Path(__file__).resolve().parents[1]
FLEET = load_config(ROOT / "configs" / "fleet.toml")
# an open 4 m x 2 m floor for the hand-made cases
OPEN = config_from_dict({"area": {"width_m": 4.0, "height_m": 2.0, "cell_m": 0.5, "resolution_m": 0.05},
                         "robot": {"radius_m": 0.15, "max_speed_mps": 0.5}})
DT_S = 0.1


def test_the_fleet_config_is_a_10_m_floor_with_appearing_obstacles():
    grid = Grid.from_config(FLEET.area)
    assert grid.shape == (200, 200)
    assert FLEET.robot.radius_m == 0.15 and FLEET.robot.max_speed_mps == 0.5
    timed = [o for o in FLEET.world.obstacles if o.appear_s]
    assert len(timed) >= 2 and len(FLEET.world.obstacles) > len(timed)


# ---- a small instance: the bookkeeping is consistent -----------------------------------------------------
@pytest.fixture(scope="module")
def small_run():
    inst = random_instance(FLEET, 4, seed=3)
    return inst, simulate_fleet(FLEET, inst.starts, inst.goals, inst.obstacles, coordinated=True, seed=3,
                                duration_s=20.0, dt_s=DT_S)


def test_a_small_instance_records_sane_numbers(small_run):
    inst, run = small_run
    rc = FLEET.robot
    assert [r.robot_id for r in run.robots] == ["r0", "r1", "r2", "r3"]
    assert 0 < run.steps <= round(20.0 / DT_S) and run.sim_time_s == pytest.approx(run.steps * DT_S)
    assert run.positions.shape == (run.steps + 1, 4, 2)
    np.testing.assert_allclose(run.positions[0], np.asarray(inst.starts))
    hops = np.hypot(*np.diff(run.positions, axis=0).transpose(2, 0, 1)).sum(axis=0)
    for i, rec in enumerate(run.robots):
        assert rec.distance_m == pytest.approx(hops[i])
        assert 0.0 < rec.distance_m <= rc.max_speed_mps * run.sim_time_s + 1e-9
        assert 0.0 <= rec.stopped_s <= run.sim_time_s + 1e-9
        assert 1 <= rec.plans_received <= rec.messages_received  # a new_goal plan at least
        assert rec.wait_plans + rec.yield_plans + rec.no_path_plans <= rec.plans_received
        if rec.arrived:
            assert 0.0 < rec.time_to_goal_s <= run.sim_time_s + 1e-9
            assert rec.final_distance_to_goal_m <= 2 * rc.waypoint_tolerance_m
        else:
            assert rec.time_to_goal_s is None
    # the separation is never larger than the one at the samples
    gaps = [np.hypot(*(p[i] - p[j])) - 2 * rc.radius_m for p in run.positions for i in range(4) for j in range(i)]
    assert run.min_separation_m <= min(gaps) + 1e-12
    assert run.sum_path_m == pytest.approx(sum(r.distance_m for r in run.robots))
    assert run.makespan_s is None or run.makespan_s == max(r.time_to_goal_s for r in run.robots)
    assert run.step_pose_s.shape == run.step_due_s.shape == (run.steps,) and np.all(run.step_nav_s > 0)
    assert run.wall_s > 0


def test_a_small_coordinated_fleet_keeps_its_robots_apart(small_run):
    _, run = small_run
    assert sum(r.wait_plans + r.yield_plans for r in run.robots) >= 1  # the robots did meet
    assert run.min_separation_m >= 0.0 and run.collisions == 0


def test_map_changes_come_when_obstacles_are_due(small_run):
    inst, run = small_run
    due = {o.id: o.appear_s for o in [*FLEET.world.obstacles, *inst.obstacles] if o.appear_s}
    in_run = {oid for oid, t in due.items() if t < run.sim_time_s}
    assert in_run, "the run must see an obstacle appear"
    seen = {oid for c in run.map_changes for oid in c.obstacle_ids}
    assert seen <= set(due)
    for c in run.map_changes:
        assert all(c.t_s >= due[oid] - 1e-9 for oid in c.obstacle_ids)
        assert c.points > 0 and c.map_changed_s > 0 and c.due_s > 0 and c.replan_s == c.map_changed_s + c.due_s
    assert len(run.replan_s) == len(run.map_changes)


def test_the_same_call_gives_the_same_run():
    a = simulate_fleet(OPEN, [(0.5, 1.0)], [(3.5, 1.5)], coordinated=True, duration_s=4.0, dt_s=DT_S)
    b = simulate_fleet(OPEN, [(0.5, 1.0)], [(3.5, 1.5)], coordinated=True, duration_s=4.0, dt_s=DT_S)
    np.testing.assert_array_equal(a.positions, b.positions)


# ---- the obstacle rule -------------------------------------------------------------------------------------
def test_the_appear_clearance_is_the_braking_distance_plus_a_step():
    rc = OPEN.robot  # 0.5 m/s, 1 m/s^2: 0.125 m to stop, 0.05 m driven in a step of 0.1 s
    assert appear_clearance_m(rc, 0.1) == pytest.approx(0.125 + 0.05 + APPEAR_MARGIN_M)


def test_an_obstacle_waits_until_no_robot_stands_on_it():
    box = ObstacleConfig.model_validate({"id": "onto", "appear_s": 0.5,
                                         "shape": {"type": "rect", "min": [0.3, 0.8], "max": [0.7, 1.2]}})
    aside = ObstacleConfig.model_validate({"id": "aside", "appear_s": 0.5,
                                           "shape": {"type": "rect", "min": [2.0, 0.0], "max": [2.2, 0.3]}})
    run = simulate_fleet(OPEN, [(0.5, 1.0)], [(3.5, 1.0)], [box, aside], coordinated=True, duration_s=6.0, dt_s=DT_S)
    when = {oid: c.t_s for c in run.map_changes for oid in c.obstacle_ids}
    assert when["aside"] == pytest.approx(0.5)
    assert when["onto"] > 0.5
    # the rule is on the ground truth's raster points (what the navigator gets)
    grid = Grid.from_config(OPEN.area)
    X, Y = grid.world_points()
    pts = rasterize_shapes(grid, [box.shape]).astype(bool)

    def gap(k: int) -> float:
        x, y = run.positions[k, 0]
        return float(np.hypot(X[pts] - x, Y[pts] - y).min())

    k = round(when["onto"] / DT_S)
    need = OPEN.robot.radius_m + appear_clearance_m(OPEN.robot, DT_S)
    assert gap(k) > need  # clear of it when it came
    assert gap(k - 1) <= need  # and not a step earlier


def test_an_obstacle_that_disappears_is_a_map_change_too():
    gone = ObstacleConfig.model_validate({"id": "gone", "appear_s": 0.5, "disappear_s": 1.0,
                                          "shape": {"type": "rect", "min": [2.0, 0.0], "max": [2.2, 0.3]}})
    run = simulate_fleet(OPEN, [(0.5, 1.0)], [(3.5, 1.0)], [gone], coordinated=False, duration_s=2.0, dt_s=DT_S)
    assert [(c.obstacle_ids, round(c.t_s, 6)) for c in run.map_changes] == [(("gone",), 0.5), (("gone",), 1.0)]


def test_contacts_are_caught_between_two_samples():
    grid = Grid.from_config(OPEN.area)
    c = _Contacts(grid, np.array([0.15, 0.15]))
    before = np.array([[1.0, 1.0], [2.0, 1.0]])
    after = np.array([[2.0, 1.0], [1.0, 1.0]])  # the robots swap places within one step
    assert c.pairs(before, after) == pytest.approx(-0.3)
    assert c.episodes == 1
    c.pairs(after, after + [[0.0, 0.0], [0.05, 0.0]])  # apart again
    c.pairs(after + [[0.0, 0.0], [0.05, 0.0]], np.array([[1.5, 1.0], [1.6, 1.0]]))  # a second contact
    assert c.episodes == 2


def test_bad_input_is_a_config_error():
    with pytest.raises(ConfigError, match="as many goals"):
        simulate_fleet(OPEN, [(0.5, 1.0)], [], coordinated=True)
    dup = ObstacleConfig.model_validate({"id": "x", "shape": {"type": "circle", "center": [1, 1], "radius": 0.1}})
    with pytest.raises(ConfigError, match="unique"):
        simulate_fleet(OPEN, [(0.5, 1.0)], [(3.5, 1.0)], [dup, dup], coordinated=True)
    with pytest.raises(ConfigError, match="dt_s"):
        simulate_fleet(OPEN, [(0.5, 1.0)], [(3.5, 1.0)], coordinated=True, dt_s=0.0)


# ---- random instances --------------------------------------------------------------------------------------
def test_random_instances_follow_their_rules():
    rules = InstanceRules()
    grid = Grid.from_config(FLEET.area)
    r = FLEET.robot.radius_m
    X, Y = grid.world_points()
    occ = rasterize_shapes(grid, [o.shape for o in FLEET.world.obstacles]).astype(bool)
    for seed in (0, 1):
        inst = random_instance(FLEET, 10, seed)
        assert len(inst.starts) == len(inst.goals) == 10 and len(inst.obstacles) == rules.n_obstacles
        for pts, spacing in ((inst.starts, rules.start_spacing_m), (inst.goals, rules.goal_spacing_m)):
            p = np.asarray(pts)
            d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
            assert d[np.triu_indices(10, 1)].min() >= spacing  # distinct, not overlapping
            near = np.min(np.hypot(X[occ][None, :] - p[:, :1], Y[occ][None, :] - p[:, 1:]), axis=1)
            assert near.min() >= rules.wall_clearance_m - grid.resolution_m
        trips = np.hypot(*(np.asarray(inst.goals) - np.asarray(inst.starts)).T)
        assert trips.min() >= rules.min_trip_m
        ends = np.asarray(inst.starts + inst.goals)
        for ob in inst.obstacles:
            lo, hi = np.asarray(ob.shape.min), np.asarray(ob.shape.max)
            gap = np.hypot(*np.maximum(np.maximum(lo - ends, ends - hi), 0.0).T)
            assert gap.min() >= r + rules.obstacle_clearance_m
            assert rules.appear_s[0] <= ob.appear_s <= rules.appear_s[1]
    again = random_instance(FLEET, 10, 0)
    assert again == random_instance(FLEET, 10, 0) and again != random_instance(FLEET, 10, 1)


def test_an_impossible_instance_is_a_config_error():
    with pytest.raises(ConfigError, match="no valid instance"):
        random_instance(OPEN, 8, 0, InstanceRules(attempts=3))  # 8 goals 1 m apart do not fit on 4 x 2 m


# ---- the swap: coordination makes it, planning alone does not -----------------------------------------------
def test_a_two_robot_swap_arrives_coordinated_and_not_independently():
    starts, goals = [(1.0, 1.0), (3.0, 1.0)], [(3.0, 1.0), (1.0, 1.0)]
    co = simulate_fleet(OPEN, starts, goals, coordinated=True, duration_s=30.0, dt_s=DT_S)
    assert co.all_arrived, [(r.robot_id, r.final_distance_to_goal_m) for r in co.robots]
    assert co.min_separation_m >= 0.0 and co.collisions == 0
    assert sum(r.wait_plans + r.yield_plans for r in co.robots) >= 1  # someone made way
    ind = simulate_fleet(OPEN, starts, goals, coordinated=False, duration_s=30.0, dt_s=DT_S)
    assert not ind.all_arrived or ind.collisions > 0
    assert co.makespan_s is not None and co.makespan_s < 30.0
