"""The local-only baseline: the robot plans from what its own short-range sensing has seen."""

from __future__ import annotations

import numpy as np
import pytest

from wsn_common.config import config_from_dict
from wsn_common.geometry import Grid
from robot_client.local_nav import LocalNavigator

# 2 m x 1 m: raster 40 rows x 80 cols of 2.5 cm; sensing range 0.5 m, radius 0.08 + inflation 0.1
CFG = config_from_dict({"area": {"width_m": 2.0, "height_m": 1.0}})
GRID = Grid.from_config(CFG.area)
RANGE = CFG.robot.local_sensing_range_m
KEEP = CFG.robot.radius_m + CFG.robot.local_inflation_m
X, Y = GRID.world_points()
START, GOAL = (0.2, 0.5), (1.8, 0.5)


def truth_of(mask: np.ndarray) -> np.ndarray:
    return mask.astype(np.uint8)


WALL = truth_of((np.abs(X - 1.0) <= 0.03) & (Y <= 0.6))  # across the straight line, open at the top
WALL_TOP = 0.6


def clearance(wps, pts_mask: np.ndarray) -> float:
    """Smallest distance from the densely sampled waypoint polyline to the masked points."""
    w = np.asarray(wps)
    samples = np.concatenate([np.linspace(a, b, 50) for a, b in zip(w[:-1], w[1:])])
    px, py = X[pts_mask], Y[pts_mask]
    return float(np.min(np.hypot(samples[:, None, 0] - px[None], samples[:, None, 1] - py[None])))


def test_free_world_plans_straight_to_the_goal():
    nav = LocalNavigator(CFG, GRID, GOAL)
    assert nav.sense(*START, np.zeros(GRID.shape, np.uint8)) is False
    wps = nav.replan(*START)
    assert wps[0] == START and wps[-1] == GOAL and len(wps) == 2


def test_obstacles_beyond_the_sensing_range_are_not_seen():
    nav = LocalNavigator(CFG, GRID, GOAL)
    assert nav.sense(*START, WALL) is False  # the wall is 0.77 m away
    assert not nav.known.any()
    wps = nav.replan(*START)
    assert len(wps) == 2  # it plans straight through the wall it does not know about


def test_only_obstacles_within_range_are_seen_and_avoided():
    nav = LocalNavigator(CFG, GRID, GOAL)
    here = (0.65, 0.5)
    assert nav.sense(*here, WALL) is True
    known = nav.known
    assert known.any() and np.all(WALL[known] == 1)
    # range measured from the raster point under the robot (within half a diagonal of it)
    assert np.hypot(X[known] - here[0], Y[known] - here[1]).max() <= RANGE + GRID.resolution_m / np.sqrt(2)
    # part of the wall is still unknown: the bottom, more than 0.5 m away
    assert (WALL.astype(bool) & ~known & (Y < 0.06)).any()
    wps = nav.replan(*here)
    assert wps[0] == here and wps[-1] == GOAL and len(wps) > 2
    assert clearance(wps, known) >= KEEP - GRID.resolution_m
    assert nav.sense(*here, WALL) is False  # nothing new from the same place


def test_replan_finds_the_rest_of_the_wall_late():
    nav = LocalNavigator(CFG, GRID, (1.8, 0.2))
    a = (0.55, 0.2)  # sees the wall's lower part only (up to y ~ 0.44)
    assert nav.sense(*a, WALL)
    first = nav.replan(*a)
    assert (WALL.astype(bool) & ~nav.known).any()
    top_first = max(y for _x, y in first)
    assert top_first < WALL_TOP + KEEP  # it hopes to pass through the unseen upper part
    b = (0.8, 0.45)  # closer: now it sees the whole wall
    assert nav.sense(*b, WALL)
    assert np.array_equal(nav.known, WALL.astype(bool))
    wps = nav.replan(*b)
    assert wps and max(y for _x, y in wps) >= WALL_TOP + KEEP - GRID.resolution_m
    assert clearance(wps, WALL.astype(bool)) >= KEEP - GRID.resolution_m
    assert nav.replans == 2


def test_boxed_in_returns_no_waypoints():
    d = np.hypot(X - 1.0, Y - 0.5)
    ring = truth_of((d >= 0.28) & (d <= 0.32))  # a closed ring around the robot, inside its range
    nav = LocalNavigator(CFG, GRID, GOAL)
    assert nav.sense(1.0, 0.5, ring) is True
    assert nav.replan(1.0, 0.5) == []
    assert nav.replans == 1


def test_standing_in_its_own_inflated_knowledge_still_plans():
    # an obstacle closer than radius + inflation: the start is inside the inflated zone
    post = truth_of(np.hypot(X - 0.5, Y - 0.5) <= 0.03)
    nav = LocalNavigator(CFG, GRID, GOAL)
    here = (0.5 - 0.15, 0.5)  # 0.12 m from the post's edge, under the 0.18 m kept clearance
    nav.sense(*here, post)
    assert nav.lethal[GRID.point_index(*here)]
    wps = nav.replan(*here)
    assert wps and wps[-1] == GOAL


@pytest.mark.parametrize("goal", [(1.8, 0.5), (0.2, 0.85)])
def test_goal_is_kept_exactly(goal):
    nav = LocalNavigator(CFG, GRID, goal)
    wps = nav.replan(1.0, 0.5)
    assert wps[-1] == goal
