"""wsn_common.robot_motion (pure): a robot's velocity from its poses, and where it is between them."""

from __future__ import annotations

import numpy as np
import pytest

from wsn_common.robot_motion import Motion, as_moving_discs, carried_centres, next_motion

GAP_S = 0.5
CAP_MPS = 2.0


def follow(*poses: tuple[float, float, float]) -> Motion:
    m = None
    for x, y, t in poses:
        m = next_motion(m, x, y, t, max_gap_s=GAP_S, max_speed_mps=CAP_MPS)
    return m


def test_two_poses_give_the_velocity_between_them():
    m = follow((1.0, 2.0, 10.0), (1.05, 1.98, 10.05))
    assert (m.x_m, m.y_m, m.stamp) == (1.05, 1.98, 10.05)
    assert m.vx_mps == pytest.approx(1.0) and m.vy_mps == pytest.approx(-0.4)


def test_a_first_pose_stands_still():
    m = follow((1.0, 2.0, 10.0))
    assert (m.vx_mps, m.vy_mps) == (0.0, 0.0)


def test_poses_too_far_apart_or_a_jump_give_no_velocity():
    assert follow((0.0, 0.0, 0.0), (0.6, 0.0, 0.6)).vx_mps == 0.0  # 0.6 s apart: heard again after a silence
    assert follow((0.0, 0.0, 0.0), (0.5, 0.0, 0.1)).vx_mps == 0.0  # 5 m/s: a jump, not motion
    assert follow((0.0, 0.0, 0.0), (0.1, 0.0, 0.1)).vx_mps == pytest.approx(1.0)


def test_a_pose_no_newer_keeps_the_velocity_and_is_taken():
    m = follow((0.0, 0.0, 0.0), (0.1, 0.0, 0.1), (0.09, 0.0, 0.1))
    assert m.x_m == 0.09 and m.vx_mps == pytest.approx(1.0)


def test_at_carries_the_pose_on_within_the_horizon_either_way():
    m = Motion(1.0, 1.0, 10.0, 1.0, 0.5)
    assert m.at(10.1, 0.25) == pytest.approx((1.1, 1.05))
    assert m.at(9.9, 0.25) == pytest.approx((0.9, 0.95))  # a reading older than the pose
    assert m.at(11.0, 0.25) == pytest.approx((1.25, 1.125))  # no further than the horizon
    assert m.at(11.0, 0.0) == (1.0, 1.0)


def test_carried_centres_broadcast_one_disc_over_many_times():
    disc = np.array([1.0, 1.0, 0.3, 1.0, -1.0, 10.0])
    x, y = carried_centres(disc, np.array([10.0, 10.2, 12.0]), 0.5)
    np.testing.assert_allclose(x, [1.0, 1.2, 1.5])
    np.testing.assert_allclose(y, [1.0, 0.8, 0.5])


def test_as_moving_discs_gives_standing_discs_zero_motion():
    d = as_moving_discs(np.array([[1.0, 2.0, 0.3]]))
    np.testing.assert_array_equal(d, [[1.0, 2.0, 0.3, 0.0, 0.0, 0.0]])
    assert as_moving_discs(np.zeros((0, 3))).shape == (0, 6)
    six = np.ones((2, 6))
    assert as_moving_discs(six) is six
