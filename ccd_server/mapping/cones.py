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

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from wsn_common.cone_footprints import scan_args, scan_cones
from wsn_common.config import SensorModelConfig
from wsn_common.geometry import Grid, SensorArray
from wsn_common.regions import DirtyRegion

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

        args, n, window = scan_args(grid, sensors, model, window)
        half = args[3]
        offsets = np.zeros(n + 1, dtype=np.int64)
        bbox = np.zeros((n, 4), dtype=np.int64)
        empty_i = np.zeros(0, dtype=np.int64)
        empty_f = np.zeros(0, dtype=np.float64)
        no_cover = np.zeros(0, dtype=np.int32)
        scan_cones(*args, False, offsets, empty_i, empty_f, empty_f, bbox, no_cover)
        m = int(offsets[-1])
        points = np.empty(m, dtype=np.int64)
        rho = np.empty(m, dtype=np.float64)
        theta = np.empty(m, dtype=np.float64)
        scan_cones(*args, True, offsets, points, rho, theta, bbox, no_cover)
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


__all__ = ["ConeTable"]
