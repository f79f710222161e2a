"""Sonar crosstalk: which cones overlap, and what a sensor hears when a neighbour pings too.

Theory of operation (docs/WIRELESS.md, "Crosstalk")
---------------------------------------------------
Two cones *overlap* when some point of the map's raster lies in both: its centre within
``max_range_m`` of both sensors and inside both apertures (the same point test as the CCD's
cone tables, ``wsn_common.cone_footprints.scan_cones``, with the reach ``max_range_m`` instead of
``max_range_m + delta_r_m``: crosstalk is about where sound goes, not about the echo band).
Sensors sharing one raster point all overlap each other, so the most cones on one point is a
lower bound on the colours any firing schedule needs (``ConeOverlaps.max_cover``).

When sensors a and b fire in the same slot, b may take a's pulse for its own echo. The pulse
reaches b first either

* **directly**, when each lies inside the other's (open) cone: b reads ``|ab| / 2`` (it times
  the one-way flight of a's pulse as if it were a round trip); or
* **by reflection** off the nearest obstacle raster point P in the overlap:
  b reads ``(|aP| + |Pb|) / 2``.

Assumptions: both sensors start their ping at the same instant (one slot); reflectors are the
raster points inside obstacles (robots excluded), which overstates the path by at most one
raster spacing; no occlusion inside the overlap; the echo is heard with probability
``crosstalk_prob`` per co-firing overlapping neighbour per round, independently (strength,
incidence angle and receiver gain folded into one number). A sensor's first echo is then the
earliest of its own (the exact first hit) and the crosstalk ranges it heard; the sonar's range
noise, multipath and range gate apply to that as to any echo (``SonarSimulator.read``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wsn_common.cone_footprints import ANGLE_TOLERANCE_RAD, scan_cones
from wsn_common.geometry import Grid, SensorArray


def _cone_points(grid: Grid, sensors: SensorArray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (sensor position, flat raster point, distance) with the point in the sensor's
    cone of reach ``max_range_m``; entries sorted by sensor."""
    n = len(sensors)
    rows, cols = grid.shape
    args = (np.ascontiguousarray(sensors.x_m, dtype=np.float64),
            np.ascontiguousarray(sensors.y_m, dtype=np.float64),
            np.ascontiguousarray(sensors.heading_rad, dtype=np.float64),
            np.ascontiguousarray(sensors.aperture_rad, dtype=np.float64) / 2.0,
            np.ascontiguousarray(sensors.max_range_m, dtype=np.float64),
            float(grid.height_m), float(grid.resolution_m),
            np.array([0, rows, 0, cols], dtype=np.int64))
    offsets = np.zeros(n + 1, dtype=np.int64)
    bbox = np.zeros((n, 4), dtype=np.int64)
    empty_i = np.zeros(0, dtype=np.int64)
    empty_f = np.zeros(0, dtype=np.float64)
    scan_cones(*args, False, offsets, empty_i, empty_f, empty_f, bbox, np.zeros(0, dtype=np.int32))
    total = int(offsets[-1])
    points = np.empty(total, dtype=np.int64)
    rho = np.empty(total, dtype=np.float64)
    theta = np.empty(total, dtype=np.float64)
    scan_cones(*args, True, offsets, points, rho, theta, bbox, np.zeros(0, dtype=np.int32))
    owner = np.repeat(np.arange(n, dtype=np.int64), np.diff(offsets))
    return owner, points, rho


def _in_open_cone(sensors: SensorArray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Whether sensor j's position lies strictly inside sensor i's cone (direction only)."""
    dx = sensors.x_m[j] - sensors.x_m[i]
    dy = sensors.y_m[j] - sensors.y_m[i]
    off = np.arctan2(dy, dx) - sensors.heading_rad[i]
    off = (off + math.pi) % (2.0 * math.pi) - math.pi
    return np.abs(off) < sensors.aperture_rad[i] / 2.0 - ANGLE_TOLERANCE_RAD


@dataclass(frozen=True, eq=False)
class ConeOverlaps:
    """The overlap graph of a layout and the raster points each overlap holds.

    Attributes
    ----------
    n_sensors : int
    pairs : (m, 2) int64
        Positions (into the SensorArray) ``a < b`` of every overlapping pair, sorted.
    direct_m : (m,) float64
        ``|ab| / 2`` where each lies inside the other's cone, else +inf (metres).
    point_offsets : (m + 1,) int64
        CSR: pair k shares the raster points ``points[point_offsets[k]:point_offsets[k + 1]]``
        (never empty).
    points : (e,) int64
        Flat raster indices (row-major, row 0 at the top).
    path_m : (e,) float64
        ``(|aP| + |Pb|) / 2`` for each shared point P: the range b reads off a's pulse (metres).
    max_cover : int
        The most cones on one raster point (a clique: a lower bound on a schedule's slots).
    """

    n_sensors: int
    pairs: np.ndarray
    direct_m: np.ndarray
    point_offsets: np.ndarray
    points: np.ndarray
    path_m: np.ndarray
    max_cover: int

    @classmethod
    def of(cls, grid: Grid, sensors: SensorArray) -> "ConeOverlaps":
        """Find every overlapping pair in one raster scan (vectorised, no pairwise loop)."""
        n = len(sensors)
        owner, points, rho = _cone_points(grid, sensors)
        order = np.lexsort((owner, points))  # by point, then sensor
        owner, points, rho = owner[order], points[order], rho[order]
        max_cover = int(np.bincount(points).max()) if points.size else 0
        a_parts, b_parts, p_parts, d_parts = [], [], [], []
        for d in range(1, max_cover):  # entries d apart on the same point: a pair per point
            same = points[:-d] == points[d:]
            a_parts.append(owner[:-d][same])
            b_parts.append(owner[d:][same])
            p_parts.append(points[:-d][same])
            d_parts.append(0.5 * (rho[:-d][same] + rho[d:][same]))
        a = np.concatenate(a_parts) if a_parts else np.zeros(0, dtype=np.int64)
        b = np.concatenate(b_parts) if b_parts else np.zeros(0, dtype=np.int64)
        p = np.concatenate(p_parts) if p_parts else np.zeros(0, dtype=np.int64)
        path = np.concatenate(d_parts) if d_parts else np.zeros(0, dtype=np.float64)
        key = a * n + b  # a < b: sorted by sensor within a point
        order = np.argsort(key, kind="stable")
        key, p, path = key[order], p[order], path[order]
        uniq, starts = np.unique(key, return_index=True)
        pairs = np.stack([uniq // n, uniq % n], axis=1).astype(np.int64) if uniq.size else \
            np.zeros((0, 2), dtype=np.int64)
        offsets = np.append(starts, key.size).astype(np.int64)
        i, j = pairs[:, 0], pairs[:, 1]
        facing = _in_open_cone(sensors, i, j) & _in_open_cone(sensors, j, i)
        dist = np.hypot(sensors.x_m[j] - sensors.x_m[i], sensors.y_m[j] - sensors.y_m[i])
        direct = np.where(facing, 0.5 * dist, np.inf)
        return cls(n, pairs, direct, offsets, p, path, max_cover)

    @property
    def n_pairs(self) -> int:
        return int(self.pairs.shape[0])

    def adjacency(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR neighbour lists ``(offsets (n+1,), neighbours)``, both directions."""
        src = np.concatenate([self.pairs[:, 0], self.pairs[:, 1]])
        dst = np.concatenate([self.pairs[:, 1], self.pairs[:, 0]])
        order = np.argsort(src, kind="stable")
        offsets = np.zeros(self.n_sensors + 1, dtype=np.int64)
        np.cumsum(np.bincount(src, minlength=self.n_sensors), out=offsets[1:])
        return offsets, dst[order].astype(np.int64)

    def reflect_m(self, occupied: np.ndarray) -> np.ndarray:
        """Per pair, the crosstalk range off the nearest occupied shared point (+inf: none).

        ``occupied``: the ground truth raster (any shape with the grid's size, truthy = inside
        an obstacle), e.g. ``World.rasterize()``; recompute only when the world changes."""
        if self.n_pairs == 0:
            return np.zeros(0, dtype=np.float64)
        occ = np.asarray(occupied, dtype=bool).reshape(-1)
        masked = np.where(occ[self.points], self.path_m, np.inf)
        return np.minimum.reduceat(masked, self.point_offsets[:-1])


class Crosstalk:
    """The crosstalk one set of receivers (a node's hosted sensors) suffers, round by round.

    Parameters
    ----------
    overlaps : ConeOverlaps
        Of the whole layout (emitters may be hosted anywhere).
    receivers : (h,) int
        Positions of the hosted sensors in the layout; results are in this order.
    prob : float
        ``crosstalk_prob``: chance to hear one co-firing overlapping neighbour in a round.
    direct : bool
        Whether facing sensors hear each other's pulse directly.
    seed : int or sequence of int
        Of this receiver set's own generator (the sonar's draws are untouched).
    """

    def __init__(self, overlaps: ConeOverlaps, receivers: np.ndarray, prob: float, *,
                 direct: bool = True, seed=0) -> None:
        self.overlaps = overlaps
        self.prob = float(prob)
        self.direct = direct
        receivers = np.asarray(receivers, dtype=np.int64)
        local = np.full(overlaps.n_sensors, -1, dtype=np.int64)
        local[receivers] = np.arange(receivers.size)
        a, b = overlaps.pairs[:, 0], overlaps.pairs[:, 1]
        recv = np.concatenate([a, b])      # a hears b, then b hears a
        emit = np.concatenate([b, a])
        pair = np.concatenate([np.arange(a.size), np.arange(a.size)])
        mine = local[recv] >= 0
        self._recv_local = local[recv[mine]]
        self._recv = recv[mine]
        self._emit = emit[mine]
        self._pair = pair[mine]
        self._direct_m = overlaps.direct_m[self._pair] if direct else np.full(self._pair.size, np.inf)
        self._rng = np.random.default_rng(seed)
        self._range_m = self._direct_m.copy()  # before any reflector is known
        self.heard = 0  # crosstalk echoes that came first (the reading was changed), all rounds

    def set_reflectors(self, occupied: np.ndarray) -> None:
        """The world changed: ``occupied`` is the new ground-truth raster (see ``reflect_m``)."""
        reflect = self.overlaps.reflect_m(occupied)[self._pair]
        self._range_m = np.minimum(self._direct_m, reflect)

    def first_echo_m(self, true_m: np.ndarray, firing: np.ndarray,
                     receivers: np.ndarray | None = None) -> np.ndarray:
        """The range of the first echo each receiver hears this round.

        Parameters
        ----------
        true_m : (k,) float64
            Own exact first hit of the receivers read this round (+inf = none), metres.
        firing : (n_sensors,) bool
            Who pings in this slot, over the whole layout.
        receivers : (k,) int, optional
            Local positions (into the hosted receivers) of ``true_m``; default all, in order.

        Returns
        -------
        (k,) float64, ``min(true, crosstalk ranges heard)``; the generator draws one variate per
        directed link each round, whatever fires, so the draws depend only on the round count.
        """
        true_m = np.asarray(true_m, dtype=np.float64)
        u = self._rng.random(self._pair.size)
        firing = np.asarray(firing, dtype=bool)
        hit = firing[self._recv] & firing[self._emit] & (u < self.prob) & np.isfinite(self._range_m)
        if receivers is None:
            pos = np.arange(true_m.size)
        else:
            pos = np.asarray(receivers, dtype=np.int64)
        row_of = np.full(int(self._recv_local.max()) + 1 if self._recv_local.size else 0, -1,
                         dtype=np.int64)  # local receiver position -> its row in true_m
        row_of[pos[pos < row_of.size]] = np.flatnonzero(pos < row_of.size)
        out = true_m.copy()
        if hit.any():
            where = row_of[self._recv_local[hit]]
            ok = where >= 0  # receivers not read this round hear nothing
            np.minimum.at(out, where[ok], self._range_m[hit][ok])
            self.heard += int(np.count_nonzero(out < true_m))
        return out


__all__ = ["ConeOverlaps", "Crosstalk"]
