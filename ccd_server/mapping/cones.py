"""Precomputed cone footprints of the static sensors (CSR layout).

Theory of operation
-------------------
Sensors never move, so which raster points each one can see, how far they are and how much
the radial (and optionally angular) modulation weakens them is computed once. A point belongs to
sensor s's cone when its centre is within ``max_range + delta_r`` of the sensor (the echo band of
a reading at maximum range) and its bearing is within half the aperture of the heading.

Sensor s's points are ``points[offsets[s]:offsets[s+1]]`` (flat raster indices ``row * cols +
col``), **sorted by distance**, so a kernel applying a reading of range r walks them in order and
stops at the first point beyond ``r + delta_r``. The build is one compiled pass that counts and one
that fills, each scanning only the sensor's bounding window of the raster.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from wsn_common.config import SensorModelConfig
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
def _scan(sx, sy, heading, half, radius, height, res, window, fill,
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


def _scan_args(grid: Grid, sensors: SensorArray, model: SensorModelConfig,
               window: DirtyRegion | None):
    rows, cols = grid.shape
    window = DirtyRegion.full(grid.shape) if window is None else window
    if not (0 <= window.row0 < window.row1 <= rows and 0 <= window.col0 < window.col1 <= cols):
        raise ValueError(f"window {window.as_list()} is not a non-empty part of the raster {grid.shape}")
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
        args, n, _ = _scan_args(grid, sensors, model, None)
        offsets = np.zeros(n + 1, dtype=np.int64)
        bbox = np.zeros((n, 4), dtype=np.int64)
        empty_i = np.zeros(0, dtype=np.int64)
        empty_f = np.zeros(0, dtype=np.float64)
        cover = np.zeros(grid.shape[0] * grid.shape[1] if count_cover else 0, dtype=np.int32)
        _scan(*args, False, offsets, empty_i, empty_f, empty_f, bbox, cover)
        return cls(bbox=bbox, max_cover=int(cover.max()) if cover.size else 0)


@dataclass(frozen=True, eq=False)
class ConeTable:
    """Cone footprints of ``n`` sensors on a raster of ``shape``, CSR layout (``m`` entries in all).

    Attributes
    ----------
    shape : (rows, cols) of the raster.
    offsets : (n+1,) int64; sensor s owns entries ``offsets[s]:offsets[s+1]``.
    points : (m,) int64, flat raster index ``row * cols + col``, sorted by ``rho`` per sensor.
    rho : (m,) float64, distance sensor -> point centre, metres.
    theta_off : (m,) float64, bearing of the point off the sensor heading, radians in [-pi, pi).
    weight : (m,) float64, f_r(rho) times m(theta_off) if angular modulation is on, else f_r.
    bbox : (n, 4) int64, per-sensor ``row0, row1, col0, col1`` (half-open) of its points;
        all zero for a sensor that sees no point.
    max_range_m : (n,) float64, each sensor's maximum range, metres.
    half_aperture_rad : (n,) float64, half of each sensor's cone angle, radians.
    delta_r_m : float, the echo band half-width the cones were built for, metres.
    """

    shape: tuple[int, int]
    offsets: np.ndarray
    points: np.ndarray
    rho: np.ndarray
    theta_off: np.ndarray
    weight: np.ndarray
    bbox: np.ndarray
    max_range_m: np.ndarray
    half_aperture_rad: np.ndarray
    delta_r_m: float

    @classmethod
    def build(cls, grid: Grid, sensors: SensorArray, model: SensorModelConfig,
              window: DirtyRegion | None = None) -> "ConeTable":
        """Precompute every sensor's cone on ``grid``'s fine raster, or on a rectangle of it.

        With ``window`` (raster rows/cols, half-open) the table covers only that rectangle: its
        ``shape`` is the window's, point indices and bboxes are window-local, and every entry
        equals the full table's entry for the same point bit for bit (a map tile, ``tiling``).
        """
        from ccd_server.mapping.fuzzy_model import angular_modulation, f_radial

        args, n, window = _scan_args(grid, sensors, model, window)
        half = args[3]
        offsets = np.zeros(n + 1, dtype=np.int64)
        bbox = np.zeros((n, 4), dtype=np.int64)
        empty_i = np.zeros(0, dtype=np.int64)
        empty_f = np.zeros(0, dtype=np.float64)
        no_cover = np.zeros(0, dtype=np.int32)
        _scan(*args, False, offsets, empty_i, empty_f, empty_f, bbox, no_cover)
        m = int(offsets[-1])
        points = np.empty(m, dtype=np.int64)
        rho = np.empty(m, dtype=np.float64)
        theta = np.empty(m, dtype=np.float64)
        _scan(*args, True, offsets, points, rho, theta, bbox, no_cover)
        weight = f_radial(rho, model.d_v_m)
        if model.angular_modulation:
            owner_half = np.repeat(half, np.diff(offsets))
            weight = weight * angular_modulation(theta, owner_half)
        return cls(shape=(window.row1 - window.row0, window.col1 - window.col0), offsets=offsets,
                   points=points, rho=rho, theta_off=theta, weight=weight, bbox=bbox,
                   max_range_m=np.ascontiguousarray(sensors.max_range_m, dtype=np.float64),
                   half_aperture_rad=half, delta_r_m=float(model.delta_r_m))

    # ---- queries -------------------------------------------------------------------------------
    @property
    def n_sensors(self) -> int:
        return int(self.offsets.shape[0] - 1)

    @property
    def n_points(self) -> int:
        """Raster points in all (rows * cols)."""
        return int(self.shape[0] * self.shape[1])

    def sensor_slice(self, s: int) -> slice:
        """The CSR entries of sensor ``s``."""
        return slice(int(self.offsets[s]), int(self.offsets[s + 1]))

    def region_of(self, sensor_index) -> DirtyRegion:
        """Bounding rectangle of the cones of some sensors (int positions), empty for none."""
        idx = np.unique(np.asarray(sensor_index, dtype=np.int64).ravel())
        if idx.size == 0:
            return DirtyRegion.none()
        b = self.bbox[idx]
        b = b[b[:, 1] > b[:, 0]]
        if b.shape[0] == 0:
            return DirtyRegion.none()
        return DirtyRegion(int(b[:, 0].min()), int(b[:, 1].max()), int(b[:, 2].min()), int(b[:, 3].max()))

    @cached_property
    def entry_sensor(self) -> np.ndarray:
        """(m,) int64: the sensor owning each CSR entry."""
        return np.repeat(np.arange(self.n_sensors, dtype=np.int64), np.diff(self.offsets))

    @cached_property
    def inverse(self) -> tuple[np.ndarray, np.ndarray]:
        """Point -> entries index: ``(inv_offsets (n_points+1,) int64, inv_entries (m,) int64)``.

        The CSR entries covering raster point p are ``inv_entries[inv_offsets[p]:inv_offsets[p+1]]``;
        ``entry_sensor`` of each names the sensor.
        """
        order = np.argsort(self.points, kind="stable").astype(np.int64)
        counts = np.bincount(self.points, minlength=self.n_points)
        inv_offsets = np.zeros(self.n_points + 1, dtype=np.int64)
        np.cumsum(counts, out=inv_offsets[1:])
        return inv_offsets, order


__all__ = ["ConeTable", "ConeFootprints", "ANGLE_TOLERANCE_RAD"]
