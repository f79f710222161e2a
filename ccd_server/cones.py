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

from .config import SensorModelConfig
from .geometry import Grid, SensorArray
from .regions import DirtyRegion

ANGLE_TOLERANCE_RAD = 1e-9
"""Points this close outside the cone edge still count as inside (float noise on exact edges)."""


@njit(cache=True)
def _bearing_off(dx, dy, heading):
    """Bearing of (dx, dy) minus heading, wrapped to [-pi, pi)."""
    off = math.atan2(dy, dx) - heading
    return off - 2.0 * math.pi * math.floor((off + math.pi) / (2.0 * math.pi))


@njit(cache=True)
def _scan(sx, sy, heading, half, radius, height, res, n_rows, n_cols, fill,
          offsets, points, rho, theta, bbox):
    """Count (fill=False) or fill (fill=True) the cone points of every sensor."""
    n = sx.shape[0]
    for s in range(n):
        r0 = max(0, int(math.floor((height - sy[s] - radius[s]) / res - 0.5)))
        r1 = min(n_rows, int(math.ceil((height - sy[s] + radius[s]) / res - 0.5)) + 1)
        c0 = max(0, int(math.floor((sx[s] - radius[s]) / res - 0.5)))
        c1 = min(n_cols, int(math.ceil((sx[s] + radius[s]) / res - 0.5)) + 1)
        k = offsets[s]
        br0, br1, bc0, bc1 = n_rows, 0, n_cols, 0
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
                if fill:
                    points[k] = i * n_cols + j
                    rho[k] = d
                    theta[k] = off
                else:
                    br0 = min(br0, i)
                    br1 = max(br1, i + 1)
                    bc0 = min(bc0, j)
                    bc1 = max(bc1, j + 1)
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
    def build(cls, grid: Grid, sensors: SensorArray, model: SensorModelConfig) -> "ConeTable":
        """Precompute every sensor's cone on ``grid``'s fine raster."""
        from .fuzzy_model import angular_modulation, f_radial

        n_rows, n_cols = grid.shape
        n = len(sensors)
        sx = np.ascontiguousarray(sensors.x_m, dtype=np.float64)
        sy = np.ascontiguousarray(sensors.y_m, dtype=np.float64)
        heading = np.ascontiguousarray(sensors.heading_rad, dtype=np.float64)
        half = np.ascontiguousarray(sensors.aperture_rad, dtype=np.float64) / 2.0
        max_range = np.ascontiguousarray(sensors.max_range_m, dtype=np.float64)
        radius = max_range + model.delta_r_m
        offsets = np.zeros(n + 1, dtype=np.int64)
        bbox = np.zeros((n, 4), dtype=np.int64)
        empty_i = np.zeros(0, dtype=np.int64)
        empty_f = np.zeros(0, dtype=np.float64)
        args = (sx, sy, heading, half, radius, float(grid.height_m), float(grid.resolution_m),
                n_rows, n_cols)
        _scan(*args, False, offsets, empty_i, empty_f, empty_f, bbox)
        m = int(offsets[-1])
        points = np.empty(m, dtype=np.int64)
        rho = np.empty(m, dtype=np.float64)
        theta = np.empty(m, dtype=np.float64)
        _scan(*args, True, offsets, points, rho, theta, bbox)
        weight = f_radial(rho, model.d_v_m)
        if model.angular_modulation:
            owner_half = np.repeat(half, np.diff(offsets))
            weight = weight * angular_modulation(theta, owner_half)
        return cls(shape=(n_rows, n_cols), offsets=offsets, points=points, rho=rho,
                   theta_off=theta, weight=weight, bbox=bbox, max_range_m=max_range,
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


__all__ = ["ConeTable", "ANGLE_TOLERANCE_RAD"]
