"""robot_client.keep_clear: the client's own guard against driving into another robot (pure).

World frame, metres. The robot has radius 0.1, the others 0.1 too, margin 0.02: two discs
must keep their centres 0.22 m apart.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_client.keep_clear import Disc, closest_approach_m, first_conflict, path_ahead
from robot_client.kinematics import RobotState, step
from wsn_common.config import RobotConfig

R, MARGIN, LOOKAHEAD = 0.1, 0.02, 0.3
NEED = R + R + MARGIN


def test_path_ahead_follows_the_plan_round_corners_and_stops_at_the_lookahead():
    wps = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.1], [1.0, 1.0]])
    ahead = path_ahead((0.8, 0.0), wps, 1, LOOKAHEAD)
    np.testing.assert_allclose(ahead, [[0.8, 0.0], [1.0, 0.0], [1.0, 0.1]])  # 0.3 m exactly
    ahead = path_ahead((0.9, 0.0), wps, 1, LOOKAHEAD)
    np.testing.assert_allclose(ahead, [[0.9, 0.0], [1.0, 0.0], [1.0, 0.1], [1.0, 0.2]])
    assert np.sum(np.linalg.norm(np.diff(ahead, axis=0), axis=1)) == pytest.approx(LOOKAHEAD)
    np.testing.assert_allclose(path_ahead((0.5, 0.5), wps, 4, LOOKAHEAD), [[0.5, 0.5]])  # nothing ahead
    np.testing.assert_allclose(path_ahead((0.5, 0.5), np.zeros((0, 2)), 0, LOOKAHEAD), [[0.5, 0.5]])
    # a waypoint where the robot stands adds no length
    np.testing.assert_allclose(path_ahead((0.0, 0.0), wps, 0, 0.2), [[0.0, 0.0], [0.2, 0.0]])


def test_closest_approach_of_a_polyline():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert closest_approach_m(line, 0.5, 0.3) == pytest.approx(0.3)
    assert closest_approach_m(line, 1.4, 0.5) == pytest.approx(0.4)
    assert closest_approach_m(line, -0.3, -0.4) == pytest.approx(0.5)  # beyond the start
    assert closest_approach_m(line[:1], 3.0, 4.0) == pytest.approx(5.0)


def test_it_stops_when_the_motion_ahead_approaches_another_robot():
    ahead = path_ahead((0.0, 0.0), [[0.0, 0.0], [2.0, 0.0]], 1, LOOKAHEAD)
    other = Disc(0.45, 0.0, R, "r2")  # 0.45 m ahead: within 0.3 + 0.22 of the motion's end
    assert first_conflict(ahead, R, [other], MARGIN) == other
    assert first_conflict(ahead, R, [Disc(0.6, 0.0, R)], MARGIN) is None  # 0.6 - 0.3 > 0.22: not yet
    assert first_conflict(ahead, R, [Disc(0.3, 0.25, R)], MARGIN) is None  # passes 0.25 m aside
    assert first_conflict(ahead, R, [Disc(0.3, 0.2, R)], MARGIN) is not None  # 0.2 m aside: too close
    big = Disc(0.3, 0.25, 0.2)  # a bigger robot: its radius counts
    assert first_conflict(ahead, R, [big], MARGIN) == big
    near, far = Disc(0.35, 0.0, R, "near"), Disc(0.4, 0.05, R, "far")
    assert first_conflict(ahead, R, [far, near], MARGIN) == near  # the nearest first


def test_a_robot_already_too_close_may_move_away_or_sideways_but_not_closer():
    other = Disc(0.15, 0.0, R, "r2")  # 0.15 m apart: closer than 0.22 already
    away = path_ahead((0.0, 0.0), [[-2.0, 0.0]], 0, LOOKAHEAD)
    sideways = path_ahead((0.0, 0.0), [[0.0, 2.0]], 0, LOOKAHEAD)
    closer = path_ahead((0.0, 0.0), [[2.0, 0.1]], 0, LOOKAHEAD)
    assert first_conflict(away, R, [other], MARGIN) is None
    assert first_conflict(sideways, R, [other], MARGIN) is None
    assert first_conflict(closer, R, [other], MARGIN) == other
    assert first_conflict(path_ahead((0.0, 0.0), [], 0, LOOKAHEAD), R, [other], MARGIN) is None  # standing


def test_driving_with_the_guard_never_comes_closer_than_the_separation():
    """Closed loop: a robot at full speed towards a parked one, braking whenever the guard says:
    it stops short of the separation (the lookahead covers its braking distance), and goes on
    once the other has left."""
    cfg = RobotConfig(max_speed_mps=0.5, max_accel_mps2=1.0)
    dt, goal = 0.05, np.array([3.0, 0.0])
    state = RobotState.at_rest(0.0, 0.0)
    other = Disc(1.5, 0.0, R, "parked")
    gaps, stops = [], 0
    for k in range(240):
        others = [other] if k < 120 else []  # the parked robot drives off after 6 s
        pos = np.array([state.x, state.y])
        to_goal = goal - pos
        dist = float(np.linalg.norm(to_goal))
        if dist < 0.01:
            break
        speed = min(cfg.max_speed_mps, math.sqrt(2 * cfg.max_accel_mps2 * dist))
        command = (to_goal / dist * speed)
        if first_conflict(path_ahead(pos, [goal], 0, LOOKAHEAD), R, others, MARGIN) is not None:
            command = np.zeros(2)
            stops += 1
        state = step(state, command, dt, cfg)
        if others:
            gaps.append(math.hypot(state.x - other.x, state.y - other.y))
    assert stops > 0
    assert min(gaps) >= NEED - 1e-9  # never closer than the sum of radii plus the margin
    assert min(gaps) < NEED + 0.35  # and it did come near: the guard stopped it, not the goal
    assert math.hypot(state.x - goal[0], state.y - goal[1]) < 0.01  # on its way again, arrived


def test_far_discs_skipped_by_the_reach_bound_give_the_same_answer_as_checking_every_disc():
    """first_conflict skips discs beyond the motion's reach; over random motions and discs its
    answer is the brute-force one (every disc's closest approach)."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        wps = rng.uniform(0, 2, size=(rng.integers(1, 5), 2))
        ahead = path_ahead(rng.uniform(0, 2, 2), wps, 0, LOOKAHEAD)
        discs = [Disc(*rng.uniform(0, 2, 2), rng.uniform(0.05, 0.2), f"d{k}") for k in range(8)]
        here = ahead[0]
        hits = [(closest_approach_m(ahead, d.x, d.y), d) for d in discs
                if closest_approach_m(ahead, d.x, d.y) < R + d.radius_m + MARGIN
                and closest_approach_m(ahead, d.x, d.y) < math.hypot(here[0] - d.x, here[1] - d.y) - 1e-6]
        expected = min(hits, key=lambda h: h[0])[1] if hits else None
        assert first_conflict(ahead, R, discs, MARGIN) == expected
