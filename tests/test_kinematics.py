"""Tests of robot_client.kinematics: limits, integration, braking, heading, odometer."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wsn_common.config import RobotConfig
from wsn_common.errors import ConfigError
from robot_client.kinematics import (Odometer, RobotState, braking_distance, step,
                                     stopping_speed)

CFG = RobotConfig(max_speed_mps=0.5, max_accel_mps2=1.0)
DT = 0.05


def test_accelerates_from_rest_at_the_limit_and_saturates_at_max_speed():
    s = RobotState.at_rest(0.0, 0.0)
    speeds = []
    for _ in range(20):
        s = step(s, (10.0, 0.0), DT, CFG)  # asks for far more than allowed, along +x
        speeds.append(s.speed)
    # +a*dt = 0.05 m/s per step until 0.5 m/s (step 10), then flat
    assert speeds[:3] == pytest.approx([0.05, 0.10, 0.15])
    assert speeds[9] == pytest.approx(0.5)
    assert max(speeds) <= 0.5 + 1e-12
    assert s.y == 0.0 and s.vy == 0.0


def test_position_integrates_constant_acceleration_exactly():
    s = RobotState.at_rest(1.0, 2.0)
    for _ in range(8):  # 0.4 s at 1 m/s^2, never reaching 0.5 m/s
        s = step(s, (0.0, 5.0), DT, CFG)
    assert s.vy == pytest.approx(0.4)
    assert s.y == pytest.approx(2.0 + 0.5 * 1.0 * 0.4 ** 2)  # x0 + a t^2 / 2
    assert s.x == 1.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=40),
       st.floats(0.001, 0.2))
def test_every_step_respects_speed_and_acceleration_limits(targets, dt):
    s = RobotState(0.0, 0.0, 0.0, 0.3, -0.2)
    for tgt in targets:
        n = step(s, tgt, dt, CFG)
        dv = math.hypot(n.vx - s.vx, n.vy - s.vy)
        assert dv <= CFG.max_accel_mps2 * dt + 1e-12
        assert n.speed <= CFG.max_speed_mps + 1e-12
        # trapezoidal position update
        assert n.x == pytest.approx(s.x + 0.5 * (s.vx + n.vx) * dt)
        s = n


def test_reaches_a_reachable_target_velocity_exactly():
    s = RobotState(0.0, 0.0, 0.0, 0.1, 0.0)
    s = step(s, (0.1, 0.02), DT, CFG)  # |dv| = 0.02 < a*dt = 0.05
    assert (s.vx, s.vy) == pytest.approx((0.1, 0.02))


def test_braking_from_max_speed_stops_within_braking_distance():
    s = RobotState(0.0, 0.0, 0.0, 0.5, 0.0)
    steps = 0
    while s.speed > 0.0:
        s = step(s, (0.0, 0.0), 1 / 16, CFG)  # dt exact in binary: no rounding residue
        steps += 1
    assert steps == 8  # 0.5 m/s / (1 m/s^2 * 1/16 s)
    assert s.x == pytest.approx(braking_distance(0.5, 1.0))  # 0.125 m
    assert braking_distance(0.5, 1.0) == pytest.approx(0.125)
    assert np.allclose(braking_distance(np.array([0.0, 1.0, 2.0]), 2.0), [0.0, 0.25, 1.0])
    # a speed that is no whole number of a*dt: the last partial step adds at most a*dt^2/8
    s = RobotState(0.0, 0.0, 0.0, 0.33, 0.0)
    while s.speed > 0.0:
        s = step(s, (0.0, 0.0), DT, CFG)
    assert braking_distance(0.33, 1.0) <= s.x <= braking_distance(0.33, 1.0) + DT ** 2 / 8


def test_stopping_speed_inverts_braking_distance_and_accounts_for_latency():
    d = np.array([0.0, 0.02, 0.125, 1.0])
    v = stopping_speed(d, 1.0)
    assert np.allclose(braking_distance(v, 1.0), d)
    # with latency tau: v*tau + v^2/(2a) == d
    v_lat = stopping_speed(d, 1.0, latency_s=0.05)
    assert np.allclose(v_lat * 0.05 + braking_distance(v_lat, 1.0), d)
    assert np.all(v_lat <= v)
    # a final speed c: (v^2 - c^2) / (2a) == d
    assert stopping_speed(0.1, 2.0, final_speed=0.3) == pytest.approx(math.sqrt(0.09 + 0.4))
    assert stopping_speed(-1.0, 1.0) == 0.0


def test_heading_follows_motion_and_is_kept_at_rest():
    s = RobotState.at_rest(0.0, 0.0, theta=1.0)
    s = step(s, (0.0, 0.0), DT, CFG)
    assert s.theta == 1.0  # not moving: heading unchanged
    s = step(s, (-0.3, 0.0), DT, CFG)  # moving towards -x
    assert s.theta == pytest.approx(math.pi)
    for _ in range(30):
        s = step(s, (0.0, -0.3), DT, CFG)  # now towards -y
    assert s.theta == pytest.approx(-math.pi / 2)
    for _ in range(30):
        s = step(s, (0.0, 0.0), DT, CFG)
    assert s.speed == 0.0 and s.theta == pytest.approx(-math.pi / 2)


def test_zero_dt_is_identity_and_bad_inputs_raise():
    s = RobotState(1.0, 1.0, 0.5, 0.1, 0.1)
    assert step(s, (1.0, 1.0), 0.0, CFG) is s
    with pytest.raises(ConfigError):
        step(s, (1.0, 1.0), -0.01, CFG)
    with pytest.raises(ConfigError):
        step(s, (math.nan, 0.0), DT, CFG)
    with pytest.raises(ConfigError):
        braking_distance(1.0, 0.0)


def test_step_is_deterministic():
    def run():
        s = RobotState.at_rest(0.0, 0.0)
        for k in range(50):
            s = step(s, (math.cos(k), math.sin(k)), DT, CFG)
        return s
    assert run() == run()


def test_odometer_sums_hops():
    odo = Odometer()
    assert odo.update(RobotState.at_rest(0.0, 0.0)) == 0.0
    odo.update(RobotState.at_rest(3.0, 4.0))   # 5 m
    assert odo.update(RobotState.at_rest(3.0, 5.0)) == pytest.approx(6.0)
    odo.reset()
    assert odo.distance_m == 0.0
    assert odo.update(RobotState.at_rest(9.0, 9.0)) == 0.0
