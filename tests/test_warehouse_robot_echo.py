"""A robot standing on the warehouse floor keeps its surroundings safe (configs/warehouse.toml).

In process, no transport: the warehouse's sensing (cell corners on 1 m cells, 0.75 m sonars with
1 cm range noise, 10 cm raster) on a 6 m x 6 m patch, a robot arriving on a cell corner (over four
sonars) after the map warmed up, its disc known to the echo filter. Its own echoes must all be
explained: one that is not (a noise excursion past ``ccd.robot_echo_margin_m``) drops that sonar's
held window for good (``drop_on_jump_m``), and the points only that sonar sees turn unknown,
hence unsafe, next to the robot. With the former 0.03 m margin (3 sigma of the noise) that
happened to most standing robots within 20 s of the live run's 20; docs/WAREHOUSE.md.

The live run's own failure (79 of 80 goals ``no_path``): the nodes put a robot into their world
with its first pose, the tile workers learn its disc a hop later, so a round or two of its echoes
is applied as obstacles and drops the windows of the sonars that saw past that spot; without
``MapCore``'s restore (``ccd.robot_disc_lag_s``) that evidence is gone for good and every
standing robot sits in unknown points it cannot plan out of.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ccd_server.mapping.map_core import MapCore
from sensor_nodes.robots import RobotBodies
from sensor_nodes.sonar import SonarSimulator
from wsn_common.config import load_config
from wsn_common.geometry import Grid
from wsn_common.gridsearch import xy_to_rc
from wsn_common.protocol import SensorAnnouncement, SensorInfo, encode_readings
from wsn_common.robot_motion import next_motion
from wsn_common.world import World

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "warehouse.toml"
ROBOT_XY = (3.0, 3.0)  # a cell corner: four sonars under the robot


def _patch():
    cfg = load_config(CONFIG)
    return cfg.model_copy(update={
        "area": cfg.area.model_copy(update={"width_m": 6.0, "height_m": 6.0}),
        "world": cfg.world.model_copy(update={"obstacles": []})})


def _sensed_patch(cfg):
    """A map core whose one node hosts every sonar of ``cfg``, its grid, an empty world and the
    sonar simulator: the in-process sensing of the tests below."""
    core = MapCore(cfg, with_baselines=False)
    s = core.sensors
    core.on_node_alive("n0")
    core.on_announcement(SensorAnnouncement(node_id="n0", stamp=0.0, sensors=[
        SensorInfo(id=int(s.ids[i]), x_m=float(s.x_m[i]), y_m=float(s.y_m[i]),
                   heading_rad=float(s.heading_rad[i]), aperture_deg=float(np.rad2deg(s.aperture_rad[i])),
                   max_range_m=float(s.max_range_m[i])) for i in range(len(s))]))
    grid = Grid.from_config(cfg.area)
    return core, grid, World(cfg.world, grid), SonarSimulator(s, cfg.sensor_model, 7)


def _unsafe_near_robot(cfg, rounds: int, disc_late_rounds: int = 0) -> int:
    """The most unsafe points 0.7 m around the robot over ``rounds`` rounds after it arrived
    (its disc reaching the map ``disc_late_rounds`` rounds after its body reached the sonars)."""
    core, grid, world, sonar = _sensed_patch(cfg)
    s = core.sensors
    radius = cfg.robot.radius_m
    worst = 0
    for k in range(cfg.aggregation.window_readings + rounds):
        if k == cfg.aggregation.window_readings:  # warmed up: the robot arrives
            world.set_robot("r0", *ROBOT_XY, radius)
        if k == cfg.aggregation.window_readings + disc_late_rounds:  # the echo filter learns its disc
            core.set_robot_discs(np.array([(*ROBOT_XY, radius)]))
        t = 1.0 + k / cfg.nodes.rate_hz
        rd = sonar.read(world.geometry(), t)
        idx = np.flatnonzero(rd.sent)
        core.on_batches([("n0", encode_readings(s.ids[idx], np.full(idx.size, k), np.full(idx.size, t),
                                                rd.ranges[idx]))])
        if k >= cfg.aggregation.window_readings + disc_late_rounds:  # from the first round explained
            r, c = xy_to_rc(grid, *ROBOT_XY)
            near = core.map.sets().S[r - 7:r + 8, c - 7:c + 8]  # 0.7 m around the robot
            worst = max(worst, int((near < cfg.planner.safe_threshold).sum()))
    return worst


def test_a_standing_robots_own_echoes_leave_its_surroundings_safe():
    cfg = _patch()
    assert _unsafe_near_robot(cfg, 150) == 0


def test_the_former_margin_lets_noise_darken_them():
    """The same run with the 3-sigma margin: the test above can fail."""
    cfg = _patch()
    tight = cfg.model_copy(update={"ccd": cfg.ccd.model_copy(update={"robot_echo_margin_m": 0.03})})
    assert _unsafe_near_robot(tight, 150) > 0


def test_a_disc_that_reaches_the_map_late_does_not_box_the_robot_in():
    cfg = _patch()
    assert _unsafe_near_robot(cfg, 20, disc_late_rounds=1) == 0
    assert _unsafe_near_robot(cfg, 20, disc_late_rounds=3) == 0


def test_without_the_restore_a_late_disc_boxes_the_robot_in():
    """The same run with the restore off: the test above can fail."""
    cfg = _patch()
    off = cfg.model_copy(update={"ccd": cfg.ccd.model_copy(update={"robot_disc_lag_s": 0.0})})
    assert _unsafe_near_robot(off, 20, disc_late_rounds=1) > 20


DRIVE_Y = 3.05  # between two rows of cell corners


def _dark_around_driving_robot(cfg, relay_lag_s: float, drive_s: float = 5.0) -> int:
    """The most unsafe points 0.35-1.5 m from a robot that stood 1 s and then sets off along a 10 m
    patch (up to 1 m/s at 1 m/s^2). It reports its pose at robot.pose_rate_hz (the warehouse's 10 Hz;
    20 Hz gives the same counts up to 200 ms of lag); the node simulates it from its poses
    (``RobotBodies``, driven on between them), and the echo filter's disc is its newest pose
    ``relay_lag_s`` before each round (the coordinator's relay), carried as the CCD carries it."""
    cfg = cfg.model_copy(update={"area": cfg.area.model_copy(update={"width_m": 10.0})})
    core, grid, world, sonar = _sensed_patch(cfg)
    s = core.sensors
    bodies = RobotBodies.from_config(cfg)
    radius, rate, pose_hz = cfg.robot.radius_m, cfg.nodes.rate_hz, cfg.robot.pose_rate_hz
    t_arrive = 1.0 + cfg.aggregation.window_readings / rate  # the map is warm: the robot arrives
    t_start = t_arrive + 1.0  # ... and sets off (its arrival's own darkness is another test's)
    accel, top = cfg.robot.max_accel_mps2, cfg.robot.max_speed_mps

    def x_at(t: float) -> float:  # from standing, at the robot's acceleration up to its speed
        dt = max(t - t_start, 0.0)
        ramp = top / accel
        return 1.0 + (0.5 * accel * dt * dt if dt < ramp else 0.5 * top * ramp + top * (dt - ramp))

    rows, cols = grid.shape
    px, py = grid.point_xy(*np.divmod(np.arange(rows * cols), cols))
    px, py = px.reshape(rows, cols), py.reshape(rows, cols)
    rng = np.random.default_rng(1)
    poses_sent, ccd_motion, worst = 0, None, 0
    for k in range(cfg.aggregation.window_readings + int((1.0 + drive_s) * rate)):
        t = 1.0 + k / rate + float(rng.uniform(0.0, 1.0 / pose_hz))  # rounds out of step with poses
        while (t_pose := t_arrive + poses_sent / pose_hz) <= t:
            bodies.pose("r0", x_at(t_pose), DRIVE_Y, t_pose, t_pose)
            poses_sent += 1
        if poses_sent:
            relayed = [t_arrive + j / pose_hz for j in range(poses_sent)]
            for t_pose in [tp for tp in relayed if tp <= t - relay_lag_s][-2:]:
                ccd_motion = next_motion(ccd_motion, x_at(t_pose), DRIVE_Y, t_pose,
                                         max_gap_s=cfg.ccd.robot_disc_horizon_s, max_speed_mps=2.0)
            if ccd_motion is not None:
                m = ccd_motion
                core.set_robot_discs(np.array([(m.x_m, m.y_m, radius, m.vx_mps, m.vy_mps, m.stamp)]))
        rd = sonar.read(world.geometry(robots=bodies.driven_on(t)), t)
        idx = np.flatnonzero(rd.sent)
        core.on_batches([("n0", encode_readings(s.ids[idx], np.full(idx.size, k), np.full(idx.size, t),
                                                rd.ranges[idx]))])
        if t >= t_start:
            d = np.hypot(px - x_at(t), py - DRIVE_Y)
            around = (d > radius + cfg.planner.own_body_margin_m) & (d < 1.5)
            worst = max(worst, int((around & (core.map.sets().S < cfg.planner.safe_threshold)).sum()))
    return worst


def test_a_driving_robot_leaves_no_dark_trail():
    """Its echoes are all explained: its disc relayed 100 ms late is carried to each reading's
    time, and the simulated robot drives on between its poses as a real one does."""
    assert _dark_around_driving_robot(_patch(), relay_lag_s=0.1) == 0


def test_discs_standing_at_their_poses_leave_a_dark_trail():
    """The same drive with both horizons 0 (the discs where the poses put them, as before): the
    echoes 5-15 cm off the disc are obstacles, and their sonars' windows are dropped."""
    cfg = _patch()
    off = cfg.model_copy(update={"ccd": cfg.ccd.model_copy(update={"robot_disc_horizon_s": 0.0}),
                                 "nodes": cfg.nodes.model_copy(update={"robot_motion_horizon_s": 0.0})})
    assert _dark_around_driving_robot(off, relay_lag_s=0.1) > 30
