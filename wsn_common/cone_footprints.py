"""Where each static sensor's cone falls on the raster: the one scan of cone points.

A point belongs to sensor s's cone when its centre is within ``max_range + delta_r`` of the
sensor (the echo band of a reading at maximum range) and its bearing is within half the aperture
of the heading. ``scan_cones`` is the compiled pass that counts (bounding boxes, cover) or fills
(points, distances, bearings) the cones of every sensor, scanning only each sensor's window.

Shared because two processes need the same answer: the CCD builds its cone tables with it
(``ccd_server.mapping.cones.ConeTable``) and a sensor node routes each sensor's readings to the
tiles its cone meets (``ConeFootprints.bbox``); both must agree to the raster point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from wsn_common.config import SensorModelConfig
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid, SensorArray
from wsn_common.regions import DirtyRegion

ANGLE_TOLERANCE_RAD = 1e-9
"""Points this close outside the cone edge still count as inside (float noise on exact edges)."""


@njit(cache=True)
def _bearing_off(dx, dy, heading):
    """Bearing of (dx, dy) minus heading, wrapped to [-pi, pi)."""
    off = math.atan2(dy, dx) - heading
    return off - 2.0 * math.pi * math.floor((off + math.pi) / (2.0 * math.pi))


@njit(cache=True)
def scan_cones(sx, sy, heading, half, radius, height, res, window, fill,
          offsets, points, rho, theta, bbox, cover):
    """Count (fill=False) or fill (fill=True) the cone points of every sensor.

    Only raster rows ``window[0]:window[1]`` and columns ``window[2]:window[3]`` are scanned
    (global indices, so each point's distance and bearing are computed exactly as on the full
    raster); points and bboxes are stored in the window's own coordinates. The counting pass
    also counts, per window point, the cones covering it (when ``cover`` is not empty)."""
    n = sx.shape[0]
    wr0, wr1, wc0, wc1 = window[0], window[1], window[2], window[3]
    w_rows, w_cols = wr1 - wr0, wc1 - wc0
    count_cover = cover.shape[0] > 0
    for s in range(n):
        r0 = max(wr0, int(math.floor((height - sy[s] - radius[s]) / res - 0.5)))
        r1 = min(wr1, int(math.ceil((height - sy[s] + radius[s]) / res - 0.5)) + 1)
        c0 = max(wc0, int(math.floor((sx[s] - radius[s]) / res - 0.5)))
        c1 = min(wc1, int(math.ceil((sx[s] + radius[s]) / res - 0.5)) + 1)
        k = offsets[s]
        br0, br1, bc0, bc1 = w_rows, 0, w_cols, 0
        for i in range(r0, r1):
            dy = height - (i + 0.5) * res - sy[s]
            for j in range(c0, c1):
                dx = (j + 0.5) * res - sx[s]
                d = math.sqrt(dx * dx + dy * dy)
                if d > radius[s]:
                    continue
                off = 0.0 if d == 0.0 else _bearing_off(dx, dy, heading[s])
                if abs(off) > half[s] + ANGLE_TOLERANCE_RAD:
                    continue
                li, lj = i - wr0, j - wc0
                if fill:
                    points[k] = li * w_cols + lj
                    rho[k] = d
                    theta[k] = off
                else:
                    br0 = min(br0, li)
                    br1 = max(br1, li + 1)
                    bc0 = min(bc0, lj)
                    bc1 = max(bc1, lj + 1)
                    if count_cover:
                        cover[li * w_cols + lj] += 1
                k += 1
        if fill:
            lo = offsets[s]
            order = np.argsort(rho[lo:k], kind="mergesort")
            points[lo:k] = points[lo:k][order]
            rho[lo:k] = rho[lo:k][order]
            theta[lo:k] = theta[lo:k][order]
        else:
            offsets[s + 1] = k
            if br1 > br0:
                bbox[s, 0] = br0
                bbox[s, 1] = br1
                bbox[s, 2] = bc0
                bbox[s, 3] = bc1


#: ``scan_cones``'s leading arguments: sensor x, y, heading, half aperture, reach (n,) float64;
#: raster height and resolution (m); window ``[row0, row1, col0, col1]`` int64.
_ScanArgs = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, np.ndarray]


def scan_args(grid: Grid, sensors: SensorArray, model: SensorModelConfig,
               window: DirtyRegion | None) -> tuple[_ScanArgs, int, DirtyRegion]:
    rows, cols = grid.shape
    window = DirtyRegion.full(grid.shape) if window is None else window
    if not (0 <= window.row0 < window.row1 <= rows and 0 <= window.col0 < window.col1 <= cols):
        raise ConfigError(f"window {window.as_list()} is not a non-empty part of the raster {grid.shape}")
    half = np.ascontiguousarray(sensors.aperture_rad, dtype=np.float64) / 2.0
    radius = np.ascontiguousarray(sensors.max_range_m, dtype=np.float64) + model.delta_r_m
    args = (np.ascontiguousarray(sensors.x_m, dtype=np.float64),
            np.ascontiguousarray(sensors.y_m, dtype=np.float64),
            np.ascontiguousarray(sensors.heading_rad, dtype=np.float64), half, radius,
            float(grid.height_m), float(grid.resolution_m),
            np.array([window.row0, window.row1, window.col0, window.col1], dtype=np.int64))
    return args, len(sensors), window


@dataclass(frozen=True)
class ConeFootprints:
    """Where the cones fall, without building the table: what routing and fixed-point scaling
    need to know about the whole raster (cheap: one counting pass, no cone entries stored).

    Attributes
    ----------
    bbox : (n, 4) int64, each sensor's cone bbox ``row0, row1, col0, col1`` on the full raster
        (all zero for a sensor that sees no point), equal to ``ConeTable.build(...).bbox``.
    max_cover : int, the most cones covering any one raster point.
    """

    bbox: np.ndarray
    max_cover: int

    @classmethod
    def of(cls, grid: Grid, sensors: SensorArray, model: SensorModelConfig, *,
           count_cover: bool = True) -> "ConeFootprints":
        """``count_cover=False`` skips the per-point count (``max_cover`` is then 0)."""
        args, n, _ = scan_args(grid, sensors, model, None)
        offsets = np.zeros(n + 1, dtype=np.int64)
        bbox = np.zeros((n, 4), dtype=np.int64)
        empty_i = np.zeros(0, dtype=np.int64)
        empty_f = np.zeros(0, dtype=np.float64)
        cover = np.zeros(grid.shape[0] * grid.shape[1] if count_cover else 0, dtype=np.int32)
        scan_cones(*args, False, offsets, empty_i, empty_f, empty_f, bbox, cover)
        return cls(bbox=bbox, max_cover=int(cover.max()) if cover.size else 0)
