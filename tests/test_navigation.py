"""Navigator on hand-made S/U rasters: goals, replanning reasons, keep-alives, robots as obstacles."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.planning.navigation import NO_PATH_COST, Navigator, path_cost
from wsn_common.config import config_from_dict
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid
from wsn_common.protocol import Goal, NoPathDetail, PlanReason, Pose
from wsn_common.regions import DirtyRegion

# 1.5 m x 1.0 m: 6 x 4 cells (24), raster 40 rows x 60 cols of 2.5 cm; robot radius 0.08 m
CFG = config_from_dict({"area": {"width_m": 1.5, "height_m": 1.0}})
GRID = Grid.from_config(CFG.area)
RES = GRID.resolution_m
RADIUS = CFG.robot.radius_m
REFRESH_S = CFG.robot.stale_plan_s / 3.0
STEP_S = CFG.planner.replan_min_interval_s
START = (0.2, 0.5)  # left, mid-height
GOAL = (1.3, 0.5)   # right, mid-height
X, Y = GRID.world_points()


def free_map() -> tuple[np.ndarray, np.ndarray]:
    return np.ones(GRID.shape), np.zeros(GRID.shape)


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Raster points whose centres lie in the world rectangle (metres)."""
    return (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)


def navigator(S=None, U=None, pose=START, cfg=CFG) -> Navigator:
    nav = Navigator(cfg, GRID)
    s0, u0 = free_map()
    nav.map_changed(DirtyRegion.full(GRID.shape), s0 if S is None else S, u0 if U is None else U)
    if pose is not None:
        nav.set_pose("a", Pose(x=pose[0], y=pose[1], stamp=0.0))
    return nav


def change_map(nav: Navigator, S: np.ndarray, U: np.ndarray) -> None:
    """Feed the bounding box of what differs from the navigator's current map."""
    diff = np.argwhere((S != nav.S) | (U != nav.U))
    if diff.size == 0:
        region = DirtyRegion(0, GRID.shape[0], 0, GRID.shape[1])
    else:
        region = DirtyRegion(int(diff[:, 0].min()), int(diff[:, 0].max()) + 1,
                             int(diff[:, 1].min()), int(diff[:, 1].max()) + 1)
    nav.map_changed(region, S[region.slices].copy(), U[region.slices].copy())


def only(msgs, robot="a"):
    assert [rid for rid, _ in msgs] == [robot], msgs
    return msgs[0][1]


def path_xy(nav: Navigator, robot="a") -> np.ndarray:
    p = nav.robots[robot].plan.path_rc
    x, y = GRID.point_xy(p[:, 0], p[:, 1])
    return np.stack([x, y], axis=1)


def clearance(nav: Navigator, bad: np.ndarray, robot="a") -> float:
    """Smallest distance (metres) from the planned raster path to a point of ``bad``."""
    pts = path_xy(nav, robot)
    return float(np.min(np.hypot(pts[:, None, 0] - X[bad][None, :], pts[:, None, 1] - Y[bad][None, :])))


# ---- goals ----------------------------------------------------------------------------------------------


def test_first_plan_is_new_goal_from_the_robot_to_the_goal():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    msg = only(nav.due(10.0, 7))
    assert msg.reason == "new_goal" and msg.map_version == 7 and msg.stamp == 10.0
    assert msg.waypoints[0] == pytest.approx(START) and msg.waypoints[-1] == pytest.approx(GOAL)
    # a free map: straight across, 1.1 m at weight 1
    assert len(msg.waypoints) == 2 and msg.cost == pytest.approx(GOAL[0] - START[0], abs=2 * RES)


def test_goal_as_a_cell_ends_at_its_centre():
    nav = navigator()
    nav.set_goal("a", Goal(cell=12))  # 6 columns: cell 12 is the second row's last cell
    msg = only(nav.due(1.0, 1))
    assert msg.reason == "new_goal"
    assert GRID.cell_center(12) == pytest.approx((1.375, 0.625))
    assert msg.waypoints[-1] == pytest.approx((1.375, 0.625))


@pytest.mark.parametrize("goal", [Goal(cell=25), Goal(x=1.6, y=0.5), Goal(x=0.5, y=-0.1)])
def test_goal_off_the_map_raises(goal):
    nav = navigator()
    with pytest.raises(PlanningError):
        nav.set_goal("a", goal)


def test_no_plan_without_a_pose():
    nav = navigator(pose=None)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    assert nav.due(1.0, 1) == []
    nav.set_pose("a", Pose(x=START[0], y=START[1], stamp=0.0))
    assert only(nav.due(1.1, 1)).reason == "new_goal"


def test_refuse_goal():
    nav = navigator()
    msg = nav.refuse_goal("a", "goal outside the area", 3.0, 4)
    assert msg.reason == "no_path" and msg.waypoints == [] and msg.cost == NO_PATH_COST
    assert msg.detail == "goal outside the area" and msg.map_version == 4
    # the refusal is kept alive like any plan, so the robot stays stopped rather than stale
    (rid, again), = nav.due(3.0 + 2 * REFRESH_S, 4)
    assert rid == "a" and again.plan_id == msg.plan_id and again.reason == "refresh"
    assert again.waypoints == [] and again.detail == "goal outside the area"


# ---- replanning ---------------------------------------------------------------------------------------------


def test_blocking_the_path_gives_a_map_changed_plan_around_the_block():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    first = only(nav.due(1.0, 1))
    S, U = free_map()
    wall = box(0.72, 0.0, 0.78, 0.8)  # a wall across the straight line, open at the top
    S[wall] = 0.0
    change_map(nav, S, U)
    msg = only(nav.due(1.0 + STEP_S, 2))
    assert msg.reason == "map_changed" and msg.plan_id > first.plan_id and msg.map_version == 2
    assert msg.waypoints[0] == pytest.approx(START) and msg.waypoints[-1] == pytest.approx(GOAL)
    assert msg.cost > first.cost
    assert clearance(nav, wall) > RADIUS  # the footprint never touches the wall
    assert max(y for _x, y in msg.waypoints) > 0.8  # over the top of it


def test_unchanged_map_gives_only_refresh_keep_alives():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    first = only(nav.due(1.0, 1))
    S, U = free_map()
    change_map(nav, S, U)  # the same map again
    U2 = U.copy()
    U2[10:30, 10:50] = 0.2 * CFG.planner.cost_step  # noise below the cost quantum
    change_map(nav, S, U2)
    assert nav.due(1.0 + STEP_S, 2) == []
    assert nav.due(1.0 + REFRESH_S - 0.01, 2) == []
    t1 = 1.0 + REFRESH_S + 1e-9
    keep = only(nav.due(t1, 2))
    assert keep.reason == "refresh" and keep.plan_id == first.plan_id
    assert keep.waypoints == first.waypoints and keep.stamp == t1
    assert nav.due(t1 + 0.01, 2) == []
    assert only(nav.due(t1 + REFRESH_S + 1e-9, 2)).plan_id == first.plan_id


def test_a_goal_re_sent_unchanged_is_answered_with_the_current_plan_not_a_new_search():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    first = only(nav.due(1.0, 1))
    planner = nav.robots["a"].planner
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))  # the robot's plans went stale: it re-sends
    again = only(nav.due(1.0 + STEP_S, 1))  # at once, not after the keep-alive period
    assert again.reason == "refresh" and again.plan_id == first.plan_id
    assert nav.robots["a"].planner is planner
    nav.set_goal("a", Goal(x=GOAL[0], y=START[1] + 0.3))  # a different goal is a new search
    assert only(nav.due(1.0 + 2 * STEP_S, 1)).reason == "new_goal"


def test_a_cheaper_way_opening_elsewhere_gives_cheaper_path():
    S, U = free_map()
    S[box(0.72, 0.0, 0.78, 0.8)] = 0.0  # wall open at the top: a detour
    nav = navigator(S, U)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    detour = only(nav.due(1.0, 1))
    S2 = S.copy()
    S2[box(0.72, 0.3, 0.78, 0.55)] = 1.0  # a gap far below the current path opens
    change_map(nav, S2, U)
    assert nav.due(1.0 + STEP_S, 2) == []  # not within planner.cheaper_min_interval_s of the last plan
    nav.robots["a"].dirty = True
    msg = only(nav.due(1.0 + CFG.planner.cheaper_min_interval_s, 2))
    assert msg.reason == "cheaper_path" and msg.cost < detour.cost * 0.9
    assert msg.reason is PlanReason.CHEAPER_PATH
    assert max(y for _x, y in msg.waypoints) < 0.7  # through the new gap


def test_cheaper_fraction_and_waypoint_tolerance_come_from_the_config():
    cfg = config_from_dict({"area": {"width_m": 1.5, "height_m": 1.0},
                            "planner": {"cheaper_fraction": 0.99, "waypoint_cost_tolerance": 0.3}})
    S, U = free_map()
    S[box(0.72, 0.0, 0.78, 0.8)] = 0.0
    nav = navigator(S, U, cfg=cfg)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    only(nav.due(1.0, 1))
    assert nav.robots["a"].planner.cost_tolerance == 0.3
    S2 = S.copy()
    S2[box(0.72, 0.3, 0.78, 0.55)] = 1.0  # the same gap: not 99 % cheaper, so the plan stays
    change_map(nav, S2, U)
    assert nav.due(1.0 + STEP_S, 2) == []


def test_unreachable_goal_gives_no_path_then_a_plan_when_it_opens():
    S, U = free_map()
    ring = box(1.1, 0.3, 1.5, 0.7) & ~box(1.18, 0.38, 1.42, 0.62)  # a closed room around the goal
    S[ring] = 0.0
    nav = navigator(S, U)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    msg = only(nav.due(1.0, 1))
    assert msg.reason == "no_path" and msg.waypoints == [] and msg.cost == NO_PATH_COST
    assert msg.detail == "unreachable" and msg.detail == NoPathDetail.UNREACHABLE
    assert b'"reason":"no_path"' in msg.to_bytes() and b'"detail":"unreachable"' in msg.to_bytes()  # wire
    keep = only(nav.due(1.0 + REFRESH_S + 1e-9, 1))  # the no_path plan is kept alive too
    assert keep.plan_id == msg.plan_id and keep.waypoints == []
    S2 = S.copy()
    S2[box(1.05, 0.4, 1.2, 0.6)] = 1.0  # a door in the room's left wall
    change_map(nav, S2, U)
    again = only(nav.due(2.0, 2))
    assert again.reason == "map_changed" and again.waypoints[-1] == pytest.approx(GOAL)
    assert clearance(nav, S2 < CFG.planner.safe_threshold) > RADIUS


# ---- robots ---------------------------------------------------------------------------------------------------


def test_another_robot_on_the_path_is_avoided():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    first = only(nav.due(1.0, 1))
    other = (0.75, 0.5)  # right on the straight line
    nav.set_pose("b", Pose(x=other[0], y=other[1], stamp=1.0))
    msg = only(nav.due(1.0 + STEP_S, 1))
    assert msg.reason == "map_changed" and msg.cost > first.cost
    pts = path_xy(nav)
    assert np.hypot(pts[:, 0] - other[0], pts[:, 1] - other[1]).min() > 2 * RADIUS - 1e-9
    discs = nav.robot_discs()
    np.testing.assert_allclose(discs[:, :3], [[START[0], START[1], RADIUS], [other[0], other[1], RADIUS]])


def test_a_robot_known_before_the_goal_is_avoided_from_the_first_plan():
    nav = navigator()
    nav.set_pose("b", Pose(x=0.75, y=0.5, stamp=0.0))
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    msg = only(nav.due(1.0, 1))
    assert msg.reason == "new_goal" and len(msg.waypoints) > 2
    pts = path_xy(nav)
    assert np.hypot(pts[:, 0] - 0.75, pts[:, 1] - 0.5).min() > 2 * RADIUS - 1e-9


def test_own_dark_footprint_does_not_block_the_robot():
    # the sensors cannot see under the robot: S = 0 on its body (radius + own_body_margin_m)
    S, U = free_map()
    body = RADIUS + CFG.planner.own_body_margin_m
    S[np.hypot(X - START[0], Y - START[1]) <= body - 0.5 * RES] = 0.0
    U[S == 0.0] = 1.0
    nav = navigator(S, U)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    msg = only(nav.due(1.0, 1))
    assert msg.reason == "new_goal" and msg.waypoints[-1] == pytest.approx(GOAL)


def test_darkness_beyond_the_own_body_does_box_the_robot_in():
    # the same, but dark twice as far out as the body: that is not the robot, it is unknown
    S, U = free_map()
    body = RADIUS + CFG.planner.own_body_margin_m
    S[np.hypot(X - START[0], Y - START[1]) <= 2 * body] = 0.0
    nav = navigator(S, U)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    msg = only(nav.due(1.0, 1))
    assert msg.reason == "no_path" and msg.waypoints == []


def test_two_robots_get_their_own_plans():
    nav = navigator()
    nav.set_pose("b", Pose(x=0.2, y=0.15, stamp=0.0))
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    nav.set_goal("b", Goal(x=1.3, y=0.15))
    msgs = dict(nav.due(1.0, 1))
    assert set(msgs) == {"a", "b"}
    assert msgs["a"].waypoints[-1] == pytest.approx(GOAL) and msgs["b"].waypoints[-1] == pytest.approx((1.3, 0.15))


# ---- path_cost ----------------------------------------------------------------------------------------------


def test_path_cost():
    w = np.ones((3, 3))
    w[0, 1] = 3.0
    lethal = np.zeros((3, 3), dtype=bool)
    # (0,0) -> (0,1) orthogonal, then (0,1) -> (1,2) diagonal; res 0.5 m
    p = np.array([[0, 0], [0, 1], [1, 2]])
    assert path_cost(p, w, lethal, 0.5) == pytest.approx(0.5 * (1 + 3) / 2 + 0.5 * np.sqrt(2) * (3 + 1) / 2)
    assert path_cost(p[:1], w, lethal, 0.5) == 0.0
    assert path_cost(np.zeros((0, 2), int), w, lethal, 0.5) == 0.0
    lethal[1, 2] = True
    assert path_cost(p, w, lethal, 0.5) == float("inf")


def test_path_cost_of_the_published_plan_is_its_cost():
    S, U = free_map()
    S[box(0.72, 0.0, 0.78, 0.8)] = 0.0
    nav = navigator(S, U)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    msg = only(nav.due(1.0, 1))
    tr = nav.robots["a"]
    assert path_cost(tr.plan.path_rc, tr.cost.weight, tr.cost.lethal, RES) == pytest.approx(msg.cost, rel=1e-12)


def test_walling_in_the_goal_under_a_plan_gives_no_path():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    only(nav.due(1.0, 1))
    S, U = free_map()
    S[box(1.1, 0.3, 1.5, 0.7) & ~box(1.18, 0.38, 1.42, 0.62)] = 0.0
    change_map(nav, S, U)
    msg = only(nav.due(1.0 + STEP_S, 2))
    assert msg.reason == "no_path" and msg.waypoints == [] and msg.detail == "unreachable"
    assert nav.due(1.0 + 2 * STEP_S, 2) == []  # no repeat of the same no_path before the keep-alive


def test_a_robot_parked_on_the_goal_gives_no_path():
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    only(nav.due(1.0, 1))
    nav.set_pose("b", Pose(x=GOAL[0], y=GOAL[1], stamp=1.0))
    msg = only(nav.due(1.0 + STEP_S, 1))
    assert msg.reason == "no_path" and msg.detail == "goal_lethal"
    nav.set_pose("b", Pose(x=GOAL[0], y=0.1, stamp=1.1))  # it drives off, out of the way
    msg = only(nav.due(1.0 + 2 * STEP_S, 1))
    assert msg.reason == "map_changed" and msg.waypoints[-1] == pytest.approx(GOAL)


# ---- trust (issue 11) ---------------------------------------------------------------------------------


def test_plans_carry_the_ccd_epoch():
    nav = Navigator(CFG, GRID, "ab12")
    nav.map_changed(DirtyRegion.full(GRID.shape), *free_map())
    nav.set_pose("a", Pose(x=START[0], y=START[1], stamp=0.0))
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    assert only(nav.due(1.0, 1)).ccd_epoch == "ab12"


def test_a_radius_above_the_cap_is_refused():
    nav = navigator()
    cap = CFG.ccd.max_robot_radius_m
    with pytest.raises(PlanningError, match="radius_m"):
        nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1], radius_m=cap * 2))
    assert nav.robots["a"].radius_m == RADIUS  # unchanged
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1], radius_m=cap))


def test_silent_robots_expire_and_leave_the_other_plans():
    nav = navigator()
    nav.set_pose("a", Pose(x=START[0], y=START[1], stamp=0.0), now=0.0)
    nav.set_pose("b", Pose(x=0.75, y=0.5, stamp=0.0), now=0.0)  # on a's way
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    assert nav.robots["a"].cost is not None and nav.robots["a"].cost.others_mask.any()
    timeout = CFG.ccd.robot_timeout_s
    nav.set_pose("a", Pose(x=START[0], y=START[1], stamp=timeout), now=timeout)
    assert nav.expire(timeout + 0.01) == ["b"]
    assert set(nav.robots) == {"a"} and not nav.robots["a"].cost.others_mask.any()
    assert nav.robot_discs().shape == (1, 6)


@pytest.mark.parametrize("pose,why", [
    (Pose(x=5.0, y=0.5, stamp=100.0), "outside"),
    (Pose(x=0.5, y=0.5, stamp=110.0), "bad_stamp"),
    (Pose(x=0.5, y=0.5, stamp=0.0), "stale_stamp"),
    (Pose(x=0.5, y=0.5, stamp=100.2), None),
])
def test_pose_refusals(pose, why):
    assert navigator().pose_refusal(pose, 100.0) == why


def test_driving_along_the_plan_does_not_replan_but_leaving_it_does():
    """A robot's own footprint moving along its plan is no reason to replan (20 robots doing so
    on every pose took the warehouse CCD a core); one that left its plan (a retreat) is replanned
    on the next bounded pass even when the map does not change."""
    S, U = free_map()
    S[box(0.2, 0.7, 0.4, 0.9)] = 0.4  # dark where the robot will step aside: its own disc clears it
    nav = navigator(S, U)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    first = only(nav.due(0.0, 1))
    assert first.reason == PlanReason.NEW_GOAL
    tr = nav.robots["a"]
    # along the plan, well past the rate bound: nothing to replan, only keep-alives
    nav.set_pose("a", Pose(x=START[0] + 0.1, y=START[1], stamp=1.0), now=1.0)
    assert not tr.dirty
    assert all(m.reason == PlanReason.REFRESH for _, m in nav.due(1.0, 1))
    # off the plan (0.3 m aside): marked, and replanned at the bound
    nav.set_pose("a", Pose(x=START[0] + 0.1, y=START[1] + 0.3, stamp=2.0), now=2.0)
    assert tr.dirty
    nav.due(2.0 + STEP_S, 1)
    assert not tr.dirty and tr.last_plan_t == 2.0 + STEP_S


def test_a_reroute_goes_out_first_and_a_new_goal_waits_one_pass_behind_it():
    """An obstacle on a plan and another robot's new goal in the same pass: the reroute is
    planned and sent alone (a new goal's whole search would delay it), the new goal next pass."""
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    assert only(nav.due(0.0, 1)).reason == PlanReason.NEW_GOAL
    nav.set_pose("b", Pose(x=0.2, y=0.15, stamp=1.0), now=1.0)
    nav.set_goal("b", Goal(x=1.3, y=0.15), now=1.0)
    S, U = free_map()
    S[box(0.6, 0.4, 0.7, 0.6)] = 0.0  # across a's straight plan
    change_map(nav, S, U)
    first = dict(nav.due(1.0, 2))
    assert "b" not in first and first["a"].reason == PlanReason.MAP_CHANGED
    assert nav.robots["b"].new_goal
    second = dict(nav.due(1.01, 2))
    assert "b" in second and not nav.robots["b"].new_goal  # planned (the fleet may hold it: a wait)


def test_an_obstacle_on_the_waypoint_segments_but_off_the_raster_path_is_a_reroute():
    """The robot drives the straight segments between its waypoints, which can lie far from the
    raster path they were cut from (a slanted segment replaces a diagonal and a straight run):
    an obstacle on the segments is replanned around at once, before the rate bound, even where
    the raster path misses it (in the warehouse such robots drove on for a second)."""
    start, goal = (0.15, 0.15), (1.35, 0.8)
    nav = navigator(pose=start)
    nav.set_goal("a", Goal(x=goal[0], y=goal[1]), now=0.0)
    first = only(nav.due(0.0, 1))
    assert first.reason == PlanReason.NEW_GOAL and len(first.waypoints) == 2  # one straight segment
    raster = path_xy(nav)
    t = np.linspace(0.0, 1.0, 200)[:, None]
    line = np.asarray(start) + t * (np.asarray(goal) - np.asarray(start))
    gap = np.hypot(line[:, None, 0] - raster[None, :, 0], line[:, None, 1] - raster[None, :, 1]).min(axis=1)
    x, y = line[int(np.argmax(gap))]
    half = 0.02
    assert gap.max() > RADIUS + half + 2 * RES  # the raster path's footprint misses the box
    S, U = free_map()
    bad = box(x - half, y - half, x + half, y + half)
    S[bad] = 0.0
    change_map(nav, S, U)
    msg = only(nav.due(0.5 * STEP_S, 2))  # before the rate bound: only a reroute replans
    assert msg.reason == PlanReason.MAP_CHANGED
    w = np.asarray(msg.waypoints)
    seg = np.concatenate([w[i] + t * (w[i + 1] - w[i]) for i in range(len(w) - 1)])
    assert np.hypot(seg[:, None, 0] - X[bad][None, :], seg[:, None, 1] - Y[bad][None, :]).min() > RADIUS


def test_the_lethal_edge_flickering_beside_the_way_starts_no_search_before_the_rate_bound():
    """A plan hugs the lethal zone; noise that makes its edge lethal on the way, where the
    robot's footprint shrunk by one point still meets no S below safe_threshold -
    block_hysteresis, is no reroute: no search until the rate bound (ten robots a pass were
    searched for nothing in the warehouse)."""
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    only(nav.due(0.0, 1))
    tr = nav.robots["a"]
    S, U = free_map()
    way = tr.drive_path
    row = int(np.bincount(way[:, 0]).argmax())  # the straight way's raster row
    edge = np.zeros(GRID.shape, dtype=bool)
    edge[row - int(RADIUS / RES), 28:31] = True  # within the footprint's rim, above the way
    S[edge] = CFG.planner.safe_threshold - 0.5 * CFG.planner.block_hysteresis  # unsafe, not clearly
    change_map(nav, S, U)
    assert tr.cost.lethal[way[:, 0], way[:, 1]].any()  # the way crosses a lethal point now
    assert nav.due(0.5 * STEP_S, 2) == [] and tr.last_plan_t == 0.0  # no search, no plan
    S[row - int(RADIUS / RES) + 1, 28:31] = 0.0  # clearly unsafe within the shrunk footprint: at once
    change_map(nav, S, U)
    assert only(nav.due(0.6 * STEP_S, 3)).reason == PlanReason.MAP_CHANGED


def test_a_lone_reroute_goes_out_before_the_fleet_round_and_the_round_follows_next_pass():
    """With fleet coordination on, a pass whose one new plan is a reroute sends it when the last
    round's schedules allow it (FleetCoordinator.vet), without a round; the next pass runs it."""
    nav = navigator()
    nav.set_pose("b", Pose(x=0.2, y=0.9, stamp=0.0), now=0.0)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    nav.set_goal("b", Goal(x=0.5, y=0.9), now=0.0)  # a short way along the top edge
    nav.due(0.0, 1)
    fleet = nav.traffic.coordinator
    rounds = fleet.stats.rounds
    S, U = free_map()
    S[box(0.6, 0.45, 0.7, 0.55)] = 0.0  # across a's straight plan, far from b
    change_map(nav, S, U)
    t = 0.5 * CFG.fleet.step_s
    msg = dict(nav.due(t, 2))["a"]
    assert msg.reason == PlanReason.MAP_CHANGED and msg.final
    assert fleet.stats.vetted == 1 and fleet.stats.rounds == rounds  # sent without a round
    nav.due(t + 0.001, 2)
    assert fleet.stats.rounds == rounds + 1  # the round, in the next pass


def test_reroutes_of_several_robots_in_one_pass_go_out_before_the_fleet_round():
    """Two robots whose plans one change blocks: both reroutes are vetted together (each clear
    of the other's new schedule and of the last round's), sent in that pass, and the round runs
    in the next."""
    nav = navigator()
    nav.set_pose("b", Pose(x=0.2, y=0.2, stamp=0.0), now=0.0)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    nav.set_goal("b", Goal(x=1.3, y=0.2), now=0.0)  # parallel to a, along the bottom
    nav.due(0.0, 1)
    fleet = nav.traffic.coordinator
    rounds, vetted = fleet.stats.rounds, fleet.stats.vetted
    S, U = free_map()
    S[box(0.6, 0.45, 0.7, 0.55)] = 0.0  # across a's straight plan
    S[box(0.6, 0.15, 0.7, 0.25)] = 0.0  # across b's
    change_map(nav, S, U)
    t = 0.5 * CFG.fleet.step_s
    out = dict(nav.due(t, 2))
    assert set(out) == {"a", "b"}
    assert all(m.reason in (PlanReason.MAP_CHANGED, PlanReason.WAIT) for m in out.values())
    assert fleet.stats.vetted == vetted + 2 and fleet.stats.rounds == rounds  # sent without a round
    nav.due(t + 0.001, 2)
    assert fleet.stats.rounds == rounds + 1


def test_a_robot_held_within_the_tolerance_of_its_goal_is_sent_its_own_plan_to_finish():
    """A hold point can lie within robot.waypoint_tolerance_m of the goal: the CCD then counts
    the robot arrived (parked, no longer dispatched by the fleet) while its client waits at the
    hold. The CCD sends its own final plan, once (a warehouse robot waited 108 s)."""
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    only(nav.due(0.0, 1))
    tr = nav.robots["a"]
    near = (GOAL[0] - 0.5 * CFG.robot.waypoint_tolerance_m, GOAL[1])
    hold = nav.hold_message(tr, np.asarray([near]), PlanReason.WAIT, "waiting for b", 1.0, 1)
    assert not hold.final
    nav.set_pose("a", Pose(x=near[0], y=near[1], stamp=2.0), now=2.0)
    msg = only(nav.due(2.0, 1))
    assert msg.final and msg.reason == PlanReason.MAP_CHANGED
    assert np.allclose(msg.waypoints[-1], GOAL) and tr.parked
    assert [m.reason for _, m in nav.due(2.01, 1)] in ([], [PlanReason.REFRESH])  # once


def test_with_a_reroute_cap_the_nearest_obstacle_goes_first_and_the_other_in_the_next_pass():
    """planner.max_reroutes_per_pass 1: two plans blocked by one change; the robot whose obstacle
    is nearer is searched and sent in that pass, the other stays marked and goes in the next."""
    cfg = config_from_dict({"area": {"width_m": 1.5, "height_m": 1.0},
                            "planner": {"max_reroutes_per_pass": 1}})
    nav = navigator(cfg=cfg)
    nav.set_pose("b", Pose(x=0.2, y=0.2, stamp=0.0), now=0.0)
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    nav.set_goal("b", Goal(x=1.3, y=0.2), now=0.0)  # parallel to a, along the bottom
    nav.due(0.0, 1)
    S, U = free_map()
    S[box(0.9, 0.45, 1.0, 0.55)] = 0.0  # across a's straight plan, 0.7 m ahead
    S[box(0.5, 0.15, 0.6, 0.25)] = 0.0  # across b's, 0.3 m ahead: nearer
    change_map(nav, S, U)
    t = 0.5 * cfg.fleet.step_s
    first = dict(nav.due(t, 2))
    assert set(first) == {"b"} and first["b"].reason in (PlanReason.MAP_CHANGED, PlanReason.WAIT)
    assert nav.last_pass.reroutes == 1 and nav.last_pass.reroutes_deferred == 1
    assert nav.robots["a"].dirty and nav.robots["a"].touched_corridor  # still marked
    second = dict(nav.due(t + 0.001, 2))  # before the rate bound: only a reroute would replan a
    assert "a" in second and second["a"].reason in (PlanReason.MAP_CHANGED, PlanReason.WAIT)
    assert nav.last_pass.reroutes_deferred == 0


def test_the_darkness_under_another_moving_robot_is_no_obstacle_on_the_way_but_beside_it_is():
    """With fleet coordination, a robot driving across another one's way is in its schedule,
    not its map: the dark map under that robot's body (the sensors cannot see under it) does not
    block the way (no reroute in every pass), while an obstacle just outside the body does."""
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]), now=0.0)
    nav.set_pose("b", Pose(x=0.75, y=0.5, stamp=0.0), now=0.0)  # on a's way, driving north
    nav.set_goal("b", Goal(x=0.75, y=0.9), now=0.0)
    nav.due(0.0, 1)
    S, U = free_map()
    dark = np.hypot(X - 0.75, Y - 0.5) <= RADIUS  # under b's body
    S[dark] = 0.0
    change_map(nav, S, U)
    assert "a" not in dict(nav.due(0.5 * STEP_S, 2))
    S[box(0.97, 0.47, 1.0, 0.53)] = 0.0  # an obstacle on a's way, clear of b's body
    change_map(nav, S, U)
    assert dict(nav.due(0.6 * STEP_S, 3))["a"].reason == PlanReason.MAP_CHANGED
