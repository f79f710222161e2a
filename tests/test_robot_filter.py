"""Robot-explained readings: an echo a known robot disc in the cone accounts for."""

from __future__ import annotations

import numpy as np
import pytest

from wsn_common.config import AreaConfig, SensorLayoutConfig, SensorModelConfig, SensorPlacement
from wsn_common.geometry import Grid, build_sensor_array
from ccd_server.mapping.robot_filter import robot_echo_range, robot_explained

GRID = Grid.from_config(AreaConfig(width_m=1.0, height_m=1.0))
MODEL = SensorModelConfig()  # 90 deg cone, 0.3 m range
MARGIN = 0.03
# sensor 0 at the centre facing +x (right); sensor 1 at the left wall facing +y (up)
SENSORS = build_sensor_array(GRID, SensorLayoutConfig(kind="explicit", sensors=[
    SensorPlacement(id=0, x_m=0.5, y_m=0.5, heading_rad=0.0),
    SensorPlacement(id=1, x_m=0.0, y_m=0.5, heading_rad=np.pi / 2),
]), MODEL)
ROBOT = np.array([[0.65, 0.5, 0.05]])  # 0.15 m right of sensor 0: its near edge reads 0.10 m


def explained(ranges, discs=ROBOT, index=None, margin=MARGIN):
    r = np.asarray(ranges, dtype=float)
    idx = np.zeros(r.size, dtype=np.int64) if index is None else np.asarray(index, dtype=np.int64)
    return robot_explained(SENSORS, idx, r, np.asarray(discs, dtype=float), margin).tolist()


def test_echo_at_the_robot_is_explained_within_the_margin():
    #                 exact  +2 cm  -2 cm  -4 cm (in front, beyond margin)
    assert explained([0.10, 0.12, 0.08, 0.06]) == [True, True, True, False]


def test_echo_inside_the_declared_disc_is_the_robot():
    """A real body smaller than the declared footprint echoes from inside the disc: up to its
    centre (0.15 m) plus the margin it is the robot, beyond that it is something else."""
    assert explained([0.14, 0.15, 0.17, 0.19]) == [True, True, True, False]


def test_no_echo_is_never_explained():
    assert explained([np.nan]) == [False]


def test_echo_much_shorter_than_the_robot_is_an_obstacle_in_front():
    assert explained([0.03, 0.05]) == [False, False]


@pytest.mark.parametrize("disc", [
    (0.5, 0.65, 0.05),   # straight above sensor 0: outside its 90 deg cone
    (0.35, 0.5, 0.05),   # behind it
    (0.95, 0.5, 0.05),   # in the cone, but 0.40 m away: beyond the 0.3 m range
])
def test_robot_outside_the_cone_or_range_explains_nothing(disc):
    assert explained([0.10, 0.15, 0.40 - 0.05], discs=[disc]) == [False, False, False]


def test_cone_edge():
    # a disc whose centre direction is 40 deg off the heading (inside the 45 deg half-angle)
    d = 0.2
    cx, cy = 0.5 + d * np.cos(np.deg2rad(40)), 0.5 + d * np.sin(np.deg2rad(40))
    assert explained([d - 0.03], discs=[(cx, cy, 0.03)]) == [True]
    # the same disc at 60 deg, wholly outside the cone (its angular half-width is ~9 deg)
    cx, cy = 0.5 + d * np.cos(np.deg2rad(60)), 0.5 + d * np.sin(np.deg2rad(60))
    assert explained([d - 0.03], discs=[(cx, cy, 0.03)]) == [False]


def test_several_sensors_and_robots():
    # sensor 1 (left wall, facing up) sees a robot 0.2 m above it; sensor 0 sees ROBOT
    discs = np.array([[0.65, 0.5, 0.05], [0.0, 0.75, 0.05]])
    got = explained([0.10, 0.20, 0.10, 0.20, np.nan], discs=discs, index=[0, 1, 1, 0, 1])
    assert got == [True, True, False, False, False]


def test_no_robots_or_no_readings():
    assert explained([0.1], discs=np.zeros((0, 3))) == [False]
    out = robot_explained(SENSORS, np.zeros(0, np.int64), np.zeros(0), ROBOT, MARGIN)
    assert out.shape == (0,) and out.dtype == bool


def test_tiny_margin_needs_a_near_exact_match():
    """In front of the disc, a tiny margin admits only the near surface; behind the centre, nothing."""
    assert explained([0.10, 0.099, 0.151], margin=1e-9) == [True, False, False]


def test_the_echo_range_is_the_robot_s_expected_range_or_nan():
    """What map_core checks a sensor's held evidence against (near surface, metres)."""
    r = robot_echo_range(SENSORS, np.zeros(3, dtype=np.int64), np.array([0.11, 0.2, np.nan]), ROBOT, MARGIN)
    assert r[0] == pytest.approx(0.10, abs=1e-9)
    assert np.isnan(r[1]) and np.isnan(r[2])
    # two discs explain one echo: the nearer expected range counts
    two = np.array([[0.65, 0.5, 0.05], [0.66, 0.5, 0.05]])
    r2 = robot_echo_range(SENSORS, np.zeros(1, dtype=np.int64), np.array([0.105]), two, MARGIN)
    assert r2[0] == pytest.approx(0.10, abs=1e-9)


def test_a_moving_disc_is_carried_to_each_reading_s_time():
    """A robot reported 0.20 m from sensor 0 (near edge 0.15 m), driving at 1 m/s towards it:
    0.1 s later its near edge is at 0.05 m. Carried to that reading's stamp the disc explains
    the echo; standing at its pose it does not (0.1 m off, beyond the margin); a reading of the
    pose's time is explained where the pose put it."""
    disc = np.array([[0.70, 0.5, 0.05, -1.0, 0.0, 10.0]])
    idx = np.zeros(2, dtype=np.int64)
    ranges = np.array([0.05, 0.15])
    stamps = np.array([10.1, 10.0])
    assert robot_explained(SENSORS, idx, ranges, disc, MARGIN, stamps, 0.5).tolist() == [True, True]
    assert robot_explained(SENSORS, idx, ranges, disc, MARGIN, stamps, 0.0).tolist() == [False, True]
    assert robot_explained(SENSORS, idx, ranges, disc, MARGIN).tolist() == [False, True]  # no stamps: standing
    r = robot_echo_range(SENSORS, idx, ranges, disc, MARGIN, stamps, 0.5)
    assert r == pytest.approx([0.05, 0.15])


def test_a_disc_is_carried_no_further_than_the_horizon():
    disc = np.array([[0.70, 0.5, 0.05, -1.0, 0.0, 10.0]])
    idx = np.zeros(1, dtype=np.int64)
    # 1 s after the pose, at most 0.05 s of it: near edge at 0.15 m, not 0.0 m
    assert robot_explained(SENSORS, idx, np.array([0.15]), disc, MARGIN, np.array([11.0]), 0.05).tolist() == [True]
    assert robot_explained(SENSORS, idx, np.array([0.02]), disc, MARGIN, np.array([11.0]), 0.05).tolist() == [False]
