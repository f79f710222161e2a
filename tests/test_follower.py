"""Tests of robot_client.follower: the robot side of the plan protocol, simulated at fixed dt.

World frame: x right, y up, metres. Paths below are literal waypoint lists.
"""

import math

import numpy as np
import pytest

from wsn_common.config import RobotConfig
from wsn_common.errors import MessageError
from robot_client.follower import (FollowerStatus, PlanFollower, PlanOrder, corner_speed_caps,
                                   resume_index)
from robot_client.kinematics import RobotState, braking_distance, step

CFG = RobotConfig(max_speed_mps=0.5, max_accel_mps2=1.0, waypoint_tolerance_m=0.03,
                  stale_plan_s=1.0)
DT = 0.05
TOL = CFG.waypoint_tolerance_m
# stopping with a partial last step of braking overruns v^2/(2a) by at most a*dt^2/8
PARTIAL_STEP_M = CFG.max_accel_mps2 * DT ** 2 / 8


def simulate(follower, state, t0, duration, on_tick=None, resend=None):
    """Run the control loop; ``resend=(plan_id, waypoints)`` re-sends the plan every step.

    Returns the list of ``(t, state_after, status, command)`` and the final state.
    """
    log = []
    for k in range(int(round(duration / DT))):
        t = t0 + k * DT  # no accumulated rounding
        if on_tick is not None:
            on_tick(t, state)
        if resend is not None:
            follower.on_plan(resend[0], resend[1], "refresh", t)
        cmd = follower.command(state, t)
        state = step(state, cmd, DT, CFG)
        log.append((t + DT, state, follower.status, cmd))
    return log, state


def distance_to_polyline(points, path):
    """Distance of each point (n, 2) to the polyline ``path`` (m, 2), metres."""
    p = np.asarray(points, float)
    path = np.asarray(path, float)
    best = np.full(len(p), np.inf)
    for a, b in zip(path[:-1], path[1:]):
        ab = b - a
        t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(a + t[:, None] * ab - p, axis=1))
    return best


def check_limits(log, start):
    prev = start
    for _, s, _, _ in log:
        assert s.speed <= CFG.max_speed_mps + 1e-9
        assert math.hypot(s.vx - prev.vx, s.vy - prev.vy) <= CFG.max_accel_mps2 * DT + 1e-9
        prev = s


def test_idle_without_plan():
    f = PlanFollower(CFG)
    assert f.status == "idle"
    assert f.command(RobotState.at_rest(1.0, 1.0), 0.0) == (0.0, 0.0)
    assert f.status == FollowerStatus.IDLE and f.plan_id is None


def test_straight_line_reaches_goal_and_stops_without_overshoot():
    path = [[0.5, 0.5], [3.0, 0.5]]  # 2.5 m along +x
    f = PlanFollower(CFG)
    assert f.on_plan(1, path, "new_goal", 0.0)
    start = RobotState.at_rest(0.5, 0.5)
    log, end = simulate(f, start, 0.0, 8.0, resend=(1, path))
    check_limits(log, start)
    assert f.status == "arrived"
    assert end.speed == 0.0
    assert math.hypot(end.x - 3.0, end.y - 0.5) <= TOL
    xs = np.array([s.x for _, s, _, _ in log])
    assert xs.max() <= 3.0 + TOL  # never beyond the goal by more than the tolerance
    assert np.all(np.diff(xs) >= -1e-12)  # no back-and-forth
    assert max(s.speed for _, s, _, _ in log) == pytest.approx(CFG.max_speed_mps)
    # braking starts in time: from the moment of arrival the rest fits in the braking distance
    t_arr, s_arr = next((t, s) for t, s, st, _ in log if st == "arrived")
    assert end.x - s_arr.x <= braking_distance(s_arr.speed, CFG.max_accel_mps2) + PARTIAL_STEP_M
    # 2.5 m at 0.5 m/s plus ramps: about 5.5 s, not much more
    assert t_arr < 6.0
    assert f.distance_travelled == pytest.approx(end.x - 0.5, abs=1e-9)


def test_follows_an_l_shaped_path_within_tolerance():
    path = [[0.5, 0.5], [2.0, 0.5], [2.0, 2.0]]  # +x, then a left turn to +y
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)
    start = RobotState.at_rest(0.5, 0.5)
    log, end = simulate(f, start, 0.0, 10.0, resend=(1, path))
    check_limits(log, start)
    assert f.status == "arrived" and end.speed == 0.0
    assert math.hypot(end.x - 2.0, end.y - 2.0) <= TOL
    pts = [(s.x, s.y) for _, s, _, _ in log]
    assert distance_to_polyline(pts, path).max() <= TOL  # the corner is not cut or overshot
    assert min(math.hypot(x - 2.0, y - 0.5) for x, y in pts) <= TOL  # passes the corner
    assert f.distance_travelled == pytest.approx(3.0, abs=0.05)


def test_corner_caps_slow_down_for_sharper_turns():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0]])
    caps = corner_speed_caps(pts, CFG)
    #      start   straight     90 deg       90 deg       goal
    assert caps[0] == CFG.max_speed_mps and caps[1] == CFG.max_speed_mps and caps[-1] == 0.0
    expected = math.sqrt(CFG.max_accel_mps2 * TOL / 2) / math.sin(math.pi / 4)
    assert caps[2] == pytest.approx(expected) and caps[3] == pytest.approx(expected)
    u_turn = corner_speed_caps(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), CFG)
    assert u_turn[1] == pytest.approx(math.sqrt(CFG.max_accel_mps2 * TOL / 2))


def test_stale_plan_brakes_to_zero():
    path = [[0.5, 0.5], [4.5, 0.5]]
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)  # sent once, never refreshed
    start = RobotState.at_rest(0.5, 0.5)
    log, end = simulate(f, start, 0.0, 3.0)
    check_limits(log, start)
    moving = [s.speed for t, s, st, _ in log if t <= CFG.stale_plan_s]
    assert max(moving) > 0.4
    stale = [(t, st) for t, _, st, _ in log if st == "stopped_stale"]
    # the first command after 1 s (at 1.05 s) brakes; its step is logged at 1.10 s
    assert stale and stale[0][0] == pytest.approx(CFG.stale_plan_s + 2 * DT)
    assert f.status == "stopped_stale" and end.speed == 0.0
    assert end.x < 4.5 - 1.0  # stopped far from the goal
    # braking distance from the speed at the stale moment bounds the roll-out
    s_stale = next(s for t, s, st, _ in log if st == "stopped_stale")
    assert end.x - s_stale.x <= braking_distance(s_stale.speed, CFG.max_accel_mps2) + PARTIAL_STEP_M
    # a re-send of the same plan revives it
    assert not f.on_plan(1, path, "refresh", 3.0)
    assert f.command(end, 3.0) != (0.0, 0.0)
    assert f.status == "following"


def test_resent_plan_keeps_it_valid():
    path = [[0.5, 0.5], [4.5, 0.5]]
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)

    def every_half_second(t, _state):
        if round(t / DT) % 10 == 0:
            f.on_plan(1, path, "refresh", t)

    log, _ = simulate(f, RobotState.at_rest(0.5, 0.5), 0.0, 3.0, on_tick=every_half_second)
    assert all(st == "following" for _, _, st, _ in log)


def test_no_path_stops_the_robot():
    path = [[0.5, 0.5], [4.5, 0.5]]
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)
    log, s = simulate(f, RobotState.at_rest(0.5, 0.5), 0.0, 2.0, resend=(1, path))
    assert s.speed == pytest.approx(0.5)
    x_at_no_path, v = s.x, s.speed
    assert f.on_plan(2, [], "no_path", 2.0)
    assert f.status == "stopped_no_path"
    log, end = simulate(f, s, 2.0, 2.0, resend=(2, []))
    assert all(st == "stopped_no_path" for _, _, st, _ in log)
    assert end.speed == 0.0
    assert end.x - x_at_no_path <= braking_distance(v, CFG.max_accel_mps2) + PARTIAL_STEP_M
    assert f.command(end, 10.0) == (0.0, 0.0)  # stays stopped, even long after


def test_older_and_duplicate_plan_ids_are_ignored():
    f = PlanFollower(CFG)
    assert f.on_plan(5, [[0.0, 0.0], [1.0, 0.0]], "new_goal", 0.0)
    assert not f.on_plan(3, [[0.0, 0.0], [0.0, 1.0]], "map_changed", 0.1)  # late
    assert not f.on_plan(5, [[9.0, 9.0]], "refresh", 0.2)  # same id: content not taken
    assert f.plan_id == 5
    assert np.array_equal(f.waypoints, [[0.0, 0.0], [1.0, 0.0]])
    # a late old plan is no sign of life: the current plan still goes stale at 0.2 + 1.0
    assert not f.on_plan(4, [[0.0, 0.0]], "refresh", 1.1)
    f.command(RobotState.at_rest(0.0, 0.0), 1.15)
    assert f.status == "following"
    f.command(RobotState.at_rest(0.0, 0.0), 1.25)
    assert f.status == "stopped_stale"
    assert f.on_plan(6, [[0.0, 0.0], [0.0, 1.0]], "map_changed", 1.3)
    assert f.plan_id == 6 and f.status == "following"


def test_smooth_switch_to_a_new_plan_mid_motion():
    old = [[0.5, 0.5], [3.5, 0.5]]
    # the new plan restarts at the old start and detours up after x = 2.5
    new = [[0.5, 0.5], [1.0, 0.5], [1.5, 0.5], [2.0, 0.5], [2.5, 0.5], [2.5, 1.5]]
    f = PlanFollower(CFG)
    f.on_plan(1, old, "new_goal", 0.0)
    log1, s = simulate(f, RobotState.at_rest(0.5, 0.5), 0.0, 3.0, resend=(1, old))
    assert 1.5 < s.x < 2.0 and s.speed == pytest.approx(0.5)
    assert f.on_plan(2, new, "map_changed", 3.0)
    log2, end = simulate(f, s, 3.0, 6.0, resend=(2, new))
    check_limits(log1 + log2, RobotState.at_rest(0.5, 0.5))
    assert f.next_index >= 4  # never went back to waypoints 0..2
    # no jump back: x never goes back by more than the corner tolerance, the robot keeps going
    xs = np.array([s.x] + [q.x for _, q, _, _ in log2])
    assert np.all(xs >= np.maximum.accumulate(xs) - TOL)
    assert np.all(np.diff(xs[xs < 2.5 - TOL]) > 0)  # strictly forward before the corner
    assert min(q.speed for _, q, st, _ in log2[:10]) > 0.4
    assert f.status == "arrived" and math.hypot(end.x - 2.5, end.y - 1.5) <= TOL


def test_new_plan_starting_at_robot_skips_its_first_waypoint():
    f = PlanFollower(CFG)
    f.on_plan(1, [[1.0, 1.0], [1.0, 2.0]], "new_goal", 0.0)
    # the robot has moved 5 cm past the plan's start since the CCD planned
    vx, vy = f.command(RobotState(1.0, 1.05, math.pi / 2, 0.0, 0.5), 0.0)
    assert f.next_index == 1
    assert vx == pytest.approx(0.0) and vy > 0


def test_resume_index_cases():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert resume_index(path, (-0.5, 0.0)) == 0  # behind the start: go to the start
    assert resume_index(path, (0.4, 0.1)) == 1   # along the first segment
    assert resume_index(path, (1.2, 0.6)) == 2   # along the second
    assert resume_index(path[:1], (5.0, 5.0)) == 0


def test_arrives_at_once_when_already_at_the_goal_and_rejects_bad_waypoints():
    f = PlanFollower(CFG)
    f.on_plan(1, [[2.0, 2.0], [2.01, 2.0]], "new_goal", 0.0)
    assert f.command(RobotState.at_rest(2.0, 2.0), 0.0) == (0.0, 0.0)
    assert f.status == "arrived"
    with pytest.raises(MessageError):
        f.on_plan(2, [[0.0, 0.0, 1.0]], "new_goal", 0.1)
    with pytest.raises(MessageError):
        f.on_plan(3, [[0.0, math.nan]], "new_goal", 0.1)
    assert f.plan_id == 1


def test_straight_through_waypoints_do_not_slow_the_robot():
    path = [[0.5, 1.0], [1.0, 1.0], [1.5, 1.0], [2.0, 1.0], [3.0, 1.0]]  # collinear along +x
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)
    log, end = simulate(f, RobotState.at_rest(0.5, 1.0), 0.0, 8.0, resend=(1, path))
    cruise = [s.speed for _, s, _, _ in log if 0.7 < s.x < 3.0 - 0.125 - 0.05]  # before braking
    assert min(cruise) == pytest.approx(CFG.max_speed_mps)
    assert f.status == "arrived" and abs(end.x - 3.0) <= TOL


def test_a_huge_forged_id_holds_the_robot_only_until_it_goes_stale():
    f = PlanFollower(CFG)
    assert f.on_plan(5, [[0.0, 0.0], [1.0, 0.0]], "new_goal", 0.0, "ccd0")
    assert f.on_plan(2**53, [[0.0, 0.0], [0.0, -1.0]], "new_goal", 0.1, "ccd0")  # forged
    assert not f.on_plan(5, [[0.0, 0.0], [1.0, 0.0]], "refresh", 0.5, "ccd0")  # not stale yet
    assert f.on_plan(5, [[0.0, 0.0], [1.0, 0.0]], "refresh", 1.2, "ccd0")  # stale: the CCD's again
    assert f.plan_id == 5 and np.array_equal(f.waypoints, [[0.0, 0.0], [1.0, 0.0]])


def test_plan_ids_compare_only_within_one_ccd_epoch():
    f = PlanFollower(CFG)
    assert f.on_plan(10**12, [[0.0, 0.0], [1.0, 0.0]], "new_goal", 0.0, "old")
    assert f.on_plan(1, [[0.0, 0.0], [0.0, 1.0]], "new_goal", 0.1, "new")  # a restarted CCD
    assert f.plan_id == 1 and f.ccd_epoch == "new"
    assert not f.on_plan(1, [[9.0, 9.0]], "refresh", 0.2, "new")


# ---- hold points, cancellation, plans that re-confirm the course (the fleet's plans) ----------------


def test_a_plan_that_is_not_final_ends_holding_not_arrived_and_the_next_plan_drives_on():
    hold = [[0.5, 0.5], [1.5, 0.5]]  # a wait plan: its last waypoint is a hold point
    f = PlanFollower(CFG)
    assert f.on_plan(1, hold, "wait", 0.0, final=False)
    log, s = simulate(f, RobotState.at_rest(0.5, 0.5), 0.0, 4.0, resend=(1, hold))
    assert f.status == FollowerStatus.HOLDING and "arrived" not in {st for _, _, st, _ in log}
    assert abs(s.x - 1.5) <= TOL and s.speed == 0.0 and not f.final
    assert f.command(s, 10.0) == (0.0, 0.0) and f.status == "holding"  # it waits
    goal = [[1.5, 0.5], [2.5, 0.5]]
    assert f.on_plan(2, goal, "map_changed", 10.0)  # released: final again
    log, end = simulate(f, s, 10.0, 4.0, resend=(2, goal))
    assert f.status == FollowerStatus.ARRIVED and abs(end.x - 2.5) <= TOL


def test_a_single_waypoint_hold_plan_holds_where_the_robot_is():
    f = PlanFollower(CFG)
    f.on_plan(1, [[1.0, 1.0]], "wait", 0.0, final=False)
    assert f.command(RobotState.at_rest(1.0, 1.01), 0.0) == (0.0, 0.0)
    assert f.status == FollowerStatus.HOLDING


def test_a_cancelled_plan_stops_the_robot_as_cancelled():
    path = [[0.5, 0.5], [4.5, 0.5]]
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)
    _, s = simulate(f, RobotState.at_rest(0.5, 0.5), 0.0, 1.0, resend=(1, path))
    assert s.speed > 0.4
    assert f.on_plan(2, [], "cancelled", 1.0)
    assert f.status == FollowerStatus.CANCELLED
    log, end = simulate(f, s, 1.0, 1.5, resend=(2, []))
    assert end.speed == 0.0 and all(st == "cancelled" for _, _, st, _ in log)


@pytest.mark.parametrize("course", ["same waypoints", "from where the CCD saw the robot"])
def test_a_new_plan_of_the_same_course_does_not_slow_the_robot(course):
    path = [[0.5, 0.5], [2.5, 0.5], [2.5, 2.5]]  # a corner far ahead
    f = PlanFollower(CFG)
    f.on_plan(1, path, "new_goal", 0.0)
    log1, s = simulate(f, RobotState.at_rest(0.5, 0.5), 0.0, 2.0, resend=(1, path))
    assert s.speed == pytest.approx(CFG.max_speed_mps)
    # the CCD planned from a pose 0.1 s old (a network trip and a planning step): 5 cm behind
    again = path if course == "same waypoints" else [[s.x - 0.05, 0.5], [2.5, 0.5], [2.5, 2.5]]
    speeds = []
    for k, plan_id in enumerate(range(2, 8)):  # a new id every 0.2 s, as a busy CCD's replans come
        assert f.on_plan(plan_id, again, "map_changed", 2.0 + 0.2 * k)
        log, s = simulate(f, s, 2.0 + 0.2 * k, 0.2, resend=(plan_id, again))
        speeds += [q.speed for _, q, _, _ in log]
        if course != "same waypoints":
            again = [[s.x - 0.05, 0.5], [2.5, 0.5], [2.5, 2.5]]
    assert min(speeds) == pytest.approx(CFG.max_speed_mps)  # not a step slower
    assert f.next_index == 1 and f.status == "following"


def test_plan_order_judges_before_it_commits():
    from robot_client.follower import PlanOrder, PlanVerdict

    order = PlanOrder(stale_plan_s=1.0)
    assert order.judge(5, "e", 0.0) == PlanVerdict.NEW and order.plan_id is None  # only looked
    order.take(5, "e", 0.0)
    assert order.judge(5, "e", 0.5) == PlanVerdict.SAME
    assert order.judge(4, "e", 0.5) == PlanVerdict.LATE
    assert order.judge(4, "other", 0.5) == PlanVerdict.NEW  # another epoch: ids do not compare
    order.heard(0.9)
    assert not order.is_stale(1.8) and order.is_stale(1.95)
    assert order.judge(4, "e", 1.95) == PlanVerdict.NEW  # stale: what the CCD still sends


def test_a_keep_alive_counts_from_when_it_was_sent_not_when_it_came():
    """PlanOrder: the sender's clock may be off by any amount (here 100 s); what counts is how
    much later than the quickest recent message a message came. A keep-alive queued before the
    CCD was paused and delivered 2 s late does not bring a stale plan back; a fresh one does."""
    order = PlanOrder(1.0)
    skew = 100.0  # the CCD's clock is 100 s behind the robot's
    order.take(5, "e", 10.0, sent_s=10.0 - skew - 0.01)  # 10 ms on the way
    order.heard(10.3, sent_s=10.3 - skew - 0.01)
    assert order.last_heard_s == pytest.approx(10.3)
    assert order.is_stale(11.5)  # the CCD paused: nothing for 1.2 s
    order.heard(12.0, sent_s=10.0 - skew)  # queued at 10.0, delivered at 12.0
    assert order.last_heard_s == pytest.approx(10.3) and order.is_stale(12.0)
    order.heard(12.1, sent_s=12.1 - skew - 0.012)  # the resumed CCD's own keep-alive
    assert not order.is_stale(12.1) and order.last_heard_s == pytest.approx(12.098)


def test_a_late_new_plan_is_valid_for_that_much_less_and_a_new_epoch_has_its_own_clock():
    order = PlanOrder(1.0)
    order.take(5, "e", 10.0, sent_s=10.0)
    order.take(6, "e", 12.0, sent_s=11.5)  # came 0.5 s later than the quickest
    assert order.last_heard_s == pytest.approx(11.5) and order.is_stale(12.6)
    order.take(1, "f", 20.0, sent_s=-50.0)  # another CCD, another clock: its first message is on time
    assert order.last_heard_s == 20.0
    order.take(2, "f", 21.0, sent_s=-49.0)
    assert order.last_heard_s == pytest.approx(21.0)
    order.heard(21.5)  # no stamp: heard when it came
    assert order.last_heard_s == 21.5
