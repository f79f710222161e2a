"""Which readings a known robot's own body explains (pure).

The sensors see robots too. A robot must not be blocked by its own echo, so the CCD marks a
reading as *robot-explained* when a known robot disc lies in that sensor's cone and the echo
lies at or inside the declared disc: from its near surface (less a margin) to its centre, so a
robot whose real body is smaller than the footprint it declared is still explained. A sonar reports only its nearest echo, so a
robot in a cone blinds the sensor to everything beyond it (a robot in a cell's centre blinds
all four corner sensors of the cell). Such a reading says nothing new about the static world:
``map_core`` never applies its occupied arc: it holds that sensor's earlier evidence
(``FuzzyMap.hold``) when that evidence saw past the robot, so a robot leaves no dark hole
around itself, and otherwise applies the reading as free space up to the echo. Robots enter
each other's plans as obstacles through their poses (see ``costmap``), so other robots remain
obstacles.

A moving robot's disc is where the robot was when the sonar pinged: carried from its newest
pose to the reading's stamp at its velocity (``wsn_common.robot_motion``). The pose itself is
5-20 cm behind a robot at 1 m/s by then, outside the margin, and its echoes were taken for
obstacles all around it.
"""

from __future__ import annotations

import numpy as np

from wsn_common.cone_geometry import first_hit_circles
from wsn_common.geometry import SensorArray
from wsn_common.robot_motion import as_moving_discs, carried_centres


def robot_explained(
    sensors: SensorArray,
    index: np.ndarray,
    ranges: np.ndarray,
    discs: np.ndarray,
    margin_m: float,
    stamps: np.ndarray | None = None,
    horizon_s: float = 0.0,
) -> np.ndarray:
    """Boolean mask over the readings whose echo a robot disc explains (``robot_echo_range``)."""
    return ~np.isnan(robot_echo_range(sensors, index, ranges, discs, margin_m, stamps, horizon_s))


def robot_echo_range(
    sensors: SensorArray,
    index: np.ndarray,
    ranges: np.ndarray,
    discs: np.ndarray,
    margin_m: float,
    stamps: np.ndarray | None = None,
    horizon_s: float = 0.0,
) -> np.ndarray:
    """Per reading, the range (metres) a robot disc alone would give the sensor, when that
    explains the echo; NaN for a reading no disc explains. With several discs explaining one
    echo, the nearest expected range counts.

    Parameters
    ----------
    sensors : SensorArray
    index : (k,) int64, positions into ``sensors``.
    ranges : (k,) float64, metres, NaN = no echo.
    discs : (m, 3) float64, robots as ``(x, y, radius)`` in metres, or (m, 6) with their
        motion ``(vx, vy, pose_stamp)``: a moving disc is carried to each reading's stamp
        (``wsn_common.robot_motion``), by at most ``horizon_s``.
    margin_m : float, how far the echo may be from the disc's expected range (noise, pose lag).
    stamps : (k,) float64, the readings' stamps (needed for moving discs).
    """
    explained = np.full(index.shape[0], np.nan)
    if discs.size == 0 or index.size == 0:
        return explained
    moving = as_moving_discs(discs)
    sx, sy = sensors.x_m[index], sensors.y_m[index]
    reach = sensors.max_range_m[index]
    # without the readings' times there is nowhere to carry a disc to: it stands at its pose
    travel = np.hypot(moving[:, 3], moving[:, 4]) * horizon_s if stamps is not None else np.zeros(len(moving))
    # which readings each disc may explain, all discs at once (a loop of 20 discs over 5,000
    # readings each cost a tile worker 3 ms a round): echoes whose sensor reaches the disc
    # wherever its motion carries it
    echo = np.flatnonzero(~np.isnan(ranges))
    reach_to = np.hypot(sx[echo, None] - moving[None, :, 0], sy[echo, None] - moving[None, :, 1])
    within = reach_to <= reach[echo, None] + (moving[:, 2] + margin_m + travel)[None, :]
    for j in np.flatnonzero(within.any(axis=0)):
        disc = moving[j]
        r = disc[2]
        near = echo[within[:, j]]
        if stamps is not None and travel[j] > 0:
            cx, cy = carried_centres(disc, stamps[near], horizon_s)
        else:
            cx, cy = disc[0], disc[1]
        to_centre = np.hypot(sx[near] - cx, sy[near] - cy)
        i = index[near]
        expected = first_hit_circles(sensors.x_m[i], sensors.y_m[i], sensors.heading_rad[i],
                                     sensors.aperture_rad[i], sensors.max_range_m[i], cx, cy, r)
        # the echo is at or inside the declared disc: from its near surface (less the margin)
        # to its centre (a smaller real body than declared echoes from inside the disc)
        r_near = ranges[near]
        hit = (np.isfinite(expected) & (r_near >= expected - margin_m)
               & (r_near <= np.maximum(expected, to_centre) + margin_m))
        explained[near[hit]] = np.fmin(explained[near[hit]], expected[hit])
    return explained
