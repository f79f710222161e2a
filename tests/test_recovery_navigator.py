"""``no_path`` is never sticky (issue 12, case 2), at the Navigator: a wiped map gives
``no_path``; refilling it brings the plan back at once, and a no-path robot is searched again
from scratch at least every ``robot.stale_plan_s`` even when no change reaches its planner."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.planning.navigation import Navigator
from wsn_common.gridsearch import IncrementalPlanner, xy_to_rc
from wsn_common.protocol import Goal, NoPathDetail, PlanReason
from wsn_common.regions import DirtyRegion

from test_navigation import CFG, GOAL, GRID, STEP_S, change_map, free_map, navigator, only

STALE_S = CFG.robot.stale_plan_s
FULL = DirtyRegion.full(GRID.shape)


def wiped() -> tuple[np.ndarray, np.ndarray]:
    """What the CCD holds when every node is gone: nothing safe, everything indeterminate."""
    return np.zeros(GRID.shape), np.ones(GRID.shape)


def driving() -> tuple[Navigator, float]:
    nav = navigator()
    nav.set_goal("a", Goal(x=GOAL[0], y=GOAL[1]))
    assert only(nav.due(1.0, 1)).reason == PlanReason.NEW_GOAL
    return nav, 1.0


def replies(nav: Navigator, t0: float, t1: float, version: int) -> list:
    """Every message of robot a from due() called each replan interval in [t0, t1)."""
    out = []
    for t in np.arange(t0, t1, STEP_S):
        out += [m for _, m in nav.due(float(t), version)]
    return out


def test_a_wipe_gives_no_path_and_the_refill_brings_the_plan_back_at_once():
    nav, t = driving()
    nav.map_changed(FULL, *wiped())
    msg = only(nav.due(t + STEP_S, 2))
    assert msg.reason == PlanReason.NO_PATH and msg.waypoints == []
    t += 2 * STEP_S
    nav.map_changed(FULL, *free_map())
    back = only(nav.due(t, 3))  # the first tick after the refill
    assert back.reason == PlanReason.MAP_CHANGED and back.waypoints[-1] == pytest.approx(GOAL)
    assert back.plan_id > msg.plan_id


def test_a_gradual_refill_in_pieces_brings_the_plan_back():
    """The nodes come back one by one: the map refills in rectangles, never all at once."""
    nav, t = driving()
    nav.map_changed(FULL, *wiped())
    t += STEP_S
    assert only(nav.due(t, 2)).reason == PlanReason.NO_PATH
    S, U = wiped()
    rows, cols = GRID.shape
    for k, (r0, c0) in enumerate([(0, 0), (0, cols // 2), (rows // 2, 0), (rows // 2, cols // 2)]):
        S, U = S.copy(), U.copy()
        S[r0:r0 + rows // 2, c0:c0 + cols // 2] = 1.0
        U[r0:r0 + rows // 2, c0:c0 + cols // 2] = 0.0
        change_map(nav, S, U)
        t += STEP_S
        msgs = [m for _, m in nav.due(t, 3 + k)]
        if k < 3:
            assert all(not m.waypoints for m in msgs)
    assert msgs and msgs[-1].reason == PlanReason.MAP_CHANGED and msgs[-1].waypoints


def test_an_unchanged_no_path_is_searched_again_every_stale_period_but_not_resent():
    nav, t = driving()
    nav.map_changed(FULL, *wiped())
    first = only(nav.due(t + STEP_S, 2))
    out = replies(nav, t + 2 * STEP_S, t + 3.5 * STALE_S, 2)
    assert nav.no_path_rechecks >= 3
    assert out and all(m.reason == PlanReason.REFRESH and m.plan_id == first.plan_id for m in out)


def test_a_no_path_outlives_a_change_its_planner_missed_by_at_most_a_stale_period():
    """Fault injection: the incremental search state goes wrong (here: a planner that believes
    everything is lethal while the map is free). The periodic fresh search recovers."""
    nav, t = driving()
    nav.map_changed(FULL, *wiped())
    t += STEP_S
    assert only(nav.due(t, 2)).reason == PlanReason.NO_PATH
    nav.map_changed(FULL, *free_map())
    tr = nav.robots["a"]
    assert tr.cost is not None and tr.goal_xy is not None
    tr.planner = IncrementalPlanner(tr.cost.weight, np.ones(GRID.shape, dtype=bool),
                                    xy_to_rc(GRID, *tr.goal_xy), resolution_m=GRID.resolution_m)
    out = replies(nav, t + STEP_S, t + STALE_S + 2 * STEP_S, 3)
    plans = [m for m in out if m.waypoints]
    assert plans and plans[0].reason == PlanReason.MAP_CHANGED
    assert plans[0].stamp - t <= STALE_S + 2 * STEP_S


def test_a_refused_goal_is_not_searched_again():
    """A refusal (a goal off the map) has no planner: it stays until a new goal."""
    nav = navigator()
    msg = nav.refuse_goal("a", "goal outside the area", 1.0, 1)
    out = replies(nav, 1.0 + STEP_S, 1.0 + 2.5 * STALE_S, 1)
    assert nav.no_path_rechecks == 0 and all(m.plan_id == msg.plan_id for m in out)
    assert NoPathDetail.OUTSIDE == nav.robots["a"].plan.reason  # type: ignore[union-attr]


def test_a_stall_of_the_ccd_is_not_the_robots_silence():
    """A CCD paused longer than ``ccd.robot_timeout_s`` must not forget its robots on resume."""
    nav, t = driving()
    nav.set_pose("a", nav.robots["a"].pose, now=t)  # type: ignore[arg-type]
    timeout = CFG.ccd.robot_timeout_s
    stall = timeout + 1.0
    nav.credit_stall(stall)
    assert nav.expire(t + stall + 0.5) == []
    assert nav.expire(t + stall + timeout + 0.01) == ["a"]  # real silence still counts
