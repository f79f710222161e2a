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
from sensor_nodes.sonar import SonarSimulator
from wsn_common.config import load_config
from wsn_common.geometry import Grid
from wsn_common.gridsearch import xy_to_rc
from wsn_common.protocol import SensorAnnouncement, SensorInfo, encode_readings
from wsn_common.world import World

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "warehouse.toml"
ROBOT_XY = (3.0, 3.0)  # a cell corner: four sonars under the robot


def _patch():
    cfg = load_config(CONFIG)
    return cfg.model_copy(update={
        "area": cfg.area.model_copy(update={"width_m": 6.0, "height_m": 6.0}),
        "world": cfg.world.model_copy(update={"obstacles": []})})


def _unsafe_near_robot(cfg, rounds: int, disc_late_rounds: int = 0) -> int:
    """The most unsafe points 0.7 m around the robot over ``rounds`` rounds after it arrived
    (its disc reaching the map ``disc_late_rounds`` rounds after its body reached the sonars)."""
    core = MapCore(cfg, with_baselines=False)
    s = core.sensors
    core.on_node_alive("n0")
    core.on_announcement(SensorAnnouncement(node_id="n0", stamp=0.0, sensors=[
        SensorInfo(id=int(s.ids[i]), x_m=float(s.x_m[i]), y_m=float(s.y_m[i]),
                   heading_rad=float(s.heading_rad[i]), aperture_deg=float(np.rad2deg(s.aperture_rad[i])),
                   max_range_m=float(s.max_range_m[i])) for i in range(len(s))]))
    grid = Grid.from_config(cfg.area)
    world = World(cfg.world, grid)
    sonar = SonarSimulator(s, cfg.sensor_model, 7)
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
