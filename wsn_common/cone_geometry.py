"""Exact "first echo inside a cone": the distance a perfect sonar would read.

Theory of operation
-------------------
A sensor at s with heading h, half-angle a = aperture/2 and range R sees the open cone
``C = {P != s : angle(P - s, h) < a}``. Its true range is ``inf |P - s|`` over the points P of
any (filled) shape that lie in C, if that is <= R, else +inf (no echo).

*Why only boundaries.* If s is outside a shape S, walking from any P in S n C straight back to
s stays in C (a cone is star-shaped from its apex) and leaves S through its boundary, closer to
s. So the infimum is reached on the shape's boundary: polygon edges and circles.

*Segments.* |P(u) - s| is convex along a segment P(u) = A + u(B - A). For a <= 90 deg the cone
is the intersection of the two open half-planes bounded by the boundary rays (``n1.v > 0 and
n2.v > 0``, inward normals), for a > 90 deg their union, and for a full 360 deg cone everything.
Each half-plane cuts the segment in one interval of u, so segment n C is one interval (or two
for the union); the closest point of an interval is the unconstrained closest point clamped into
it. This covers the candidate list "closest point, endpoints, boundary-ray crossings" exactly.

*Circles.* The first hit in direction phi off the centre direction grows with |phi|, so the
answer is ``d - r`` when the centre direction is in C, else the nearer crossing of a boundary
ray that cuts the disc properly (discriminant > 0).

*Inside.* A sensor inside a circle reads 0. For polygons the crossing-number test is done at
``s + NUDGE_M * heading``: this reads 0 for a sensor strictly inside and for one on the boundary
whose cone looks into the shape (a sensor on a box corner facing in); a cone that touches a
shape only along its boundary rays (a box flush with the beam's edge) sees nothing, because
grazing contact returns no echo and would otherwise put false occupied evidence into the map.
Half-planes are shrunk by ``EDGE_TOLERANCE_M`` so float noise on exactly aligned edges
(the common case of cell-aligned boxes seen by corner sensors) cannot flip this.

*Pruning.* Only sensor/primitive pairs whose bounding boxes lie within R are examined, in one
compiled pass (10,000 sensors x 400 edges + 50 discs: about 8 ms on one core).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from wsn_common.errors import ConfigError
from wsn_common.geometry import SensorArray

EDGE_TOLERANCE_M = 1e-9
"""A point must be this far inside both boundary half-planes to count as inside the cone."""
NUDGE_M = 1e-7
"""Point-in-polygon is tested this far ahead of the sensor (see "Inside" above)."""
RANGE_TOLERANCE_M = 1e-12
"""A hit at max_range + this still counts (a hit at exactly max range is an echo)."""

_FULL, _INTERSECT, _UNION = 0, 1, 2


@dataclass(frozen=True, eq=False)
class WorldGeometry:
    """Everything a sonar can hit, as flat arrays (metres, world frame).

    Parameters
    ----------
    segments : (m, 4) float64
        ``x0, y0, x1, y1`` per edge. Polygon q owns the closed ring
        ``segments[polygon_offsets[q]:polygon_offsets[q + 1]]``; rows from
        ``polygon_offsets[-1]`` on are open segments (walls with no interior).
    polygon_offsets : (p + 1,) int64
        CSR offsets of the polygons' edges, ``polygon_offsets[0] == 0``.
    circles : (k, 3) float64
        ``cx, cy, r`` per filled disc.
    """

    segments: np.ndarray
    polygon_offsets: np.ndarray
    circles: np.ndarray

    def __post_init__(self) -> None:
        seg = np.ascontiguousarray(self.segments, dtype=np.float64).reshape(-1, 4)
        off = np.ascontiguousarray(self.polygon_offsets, dtype=np.int64).reshape(-1)
        circ = np.ascontiguousarray(self.circles, dtype=np.float64).reshape(-1, 3)
        if off.size == 0 or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] > seg.shape[0]:
            raise ConfigError("polygon_offsets must start at 0, never decrease and end within "
                              "the segments")
        object.__setattr__(self, "segments", seg)
        object.__setattr__(self, "polygon_offsets", off)
        object.__setattr__(self, "circles", circ)

    @classmethod
    def from_primitives(cls, polygons=(), circles=(), segments=()) -> "WorldGeometry":
        """Build from closed polygons ((p_i, 2) vertex arrays, metres), discs (k, 3) and open
        segments (s, 4)."""
        rings, offsets = [], [0]
        for poly in polygons:
            v = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
            rings.append(np.hstack([v, np.roll(v, -1, axis=0)]))
            offsets.append(offsets[-1] + v.shape[0])
        rings.append(np.asarray(segments, dtype=np.float64).reshape(-1, 4))
        discs = np.asarray(circles, dtype=np.float64).reshape(-1, 3)
        return cls(np.vstack(rings), np.asarray(offsets), discs)

    @classmethod
    def empty(cls) -> "WorldGeometry":
        return cls.from_primitives()

    @property
    def n_polygons(self) -> int:
        return int(self.polygon_offsets.shape[0] - 1)


# --------------------------------------------------------------------------------------------
# Compiled kernels
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _cone_frame(heading, aperture):
    """Heading unit vector, the two inward boundary normals and the combination mode."""
    a = 0.5 * aperture
    mode = _FULL if a >= math.pi - 1e-12 else (_INTERSECT if a <= 0.5 * math.pi else _UNION)
    return (math.cos(heading), math.sin(heading),
            math.sin(heading + a), -math.cos(heading + a),
            -math.sin(heading - a), math.cos(heading - a), mode)


@njit(cache=True)
def _in_cone(vx, vy, n1x, n1y, n2x, n2y, mode):
    if mode == _FULL:
        return True
    f1 = n1x * vx + n1y * vy > EDGE_TOLERANCE_M
    f2 = n2x * vx + n2y * vy > EDGE_TOLERANCE_M
    return (f1 and f2) if mode == _INTERSECT else (f1 or f2)


@njit(cache=True)
def _halfplane_interval(g, e):
    """{u in [0, 1] : g + u e > EDGE_TOLERANCE_M} as (lo, hi); empty when lo >= hi."""
    if e > 0.0:
        return max(0.0, (EDGE_TOLERANCE_M - g) / e), 1.0
    if e < 0.0:
        return 0.0, min(1.0, (EDGE_TOLERANCE_M - g) / e)
    return (0.0, 1.0) if g > EDGE_TOLERANCE_M else (1.0, 0.0)


@njit(cache=True)
def _clamped_distance(wx, wy, dx, dy, ustar, lo, hi):
    u = min(max(ustar, lo), hi)
    px = wx + u * dx
    py = wy + u * dy
    return math.sqrt(px * px + py * py)


@njit(cache=True)
def _segment_hit(sx, sy, x0, y0, x1, y1, n1x, n1y, n2x, n2y, mode):
    """Distance from the apex to segment n cone (inf if empty)."""
    wx, wy = x0 - sx, y0 - sy
    dx, dy = x1 - x0, y1 - y0
    l2 = dx * dx + dy * dy
    if l2 == 0.0:
        return math.inf
    ustar = -(wx * dx + wy * dy) / l2
    if mode == _FULL:
        return _clamped_distance(wx, wy, dx, dy, ustar, 0.0, 1.0)
    lo1, hi1 = _halfplane_interval(n1x * wx + n1y * wy, n1x * dx + n1y * dy)
    lo2, hi2 = _halfplane_interval(n2x * wx + n2y * wy, n2x * dx + n2y * dy)
    best = math.inf
    if mode == _INTERSECT:
        lo, hi = max(lo1, lo2), min(hi1, hi2)
        if lo < hi:
            best = _clamped_distance(wx, wy, dx, dy, ustar, lo, hi)
    else:
        if lo1 < hi1:
            best = _clamped_distance(wx, wy, dx, dy, ustar, lo1, hi1)
        if lo2 < hi2:
            best = min(best, _clamped_distance(wx, wy, dx, dy, ustar, lo2, hi2))
    return best


@njit(cache=True)
def _ray_disc(wx, wy, rx, ry, d2, r):
    """Nearer crossing of the ray t*(rx, ry) with the disc at offset w (inf if none/tangent)."""
    b = wx * rx + wy * ry
    disc = b * b - (d2 - r * r)
    if disc <= 0.0 or b <= 0.0:
        return math.inf
    return max(0.0, b - math.sqrt(disc))


@njit(cache=True)
def _circle_hit(sx, sy, heading, aperture, cx, cy, r):
    """Distance from the apex to disc n cone (0 inside, inf if empty); range not applied."""
    wx, wy = cx - sx, cy - sy
    d2 = wx * wx + wy * wy
    d = math.sqrt(d2)
    if d < r - EDGE_TOLERANCE_M:
        return 0.0
    _, _, n1x, n1y, n2x, n2y, mode = _cone_frame(heading, aperture)
    if _in_cone(wx, wy, n1x, n1y, n2x, n2y, mode):
        return max(0.0, d - r)
    a = 0.5 * aperture  # else the nearer proper crossing of a boundary ray
    t1 = _ray_disc(wx, wy, math.cos(heading + a), math.sin(heading + a), d2, r)
    t2 = _ray_disc(wx, wy, math.cos(heading - a), math.sin(heading - a), d2, r)
    return min(t1, t2)


@njit(cache=True)
def _point_in_ring(px, py, seg, lo, hi):
    inside = False
    for e in range(lo, hi):
        x0, y0, x1, y1 = seg[e, 0], seg[e, 1], seg[e, 2], seg[e, 3]
        if (y0 > py) != (y1 > py):
            if px < x0 + (py - y0) * (x1 - x0) / (y1 - y0):
                inside = not inside
    return inside


@njit(cache=True)
def _first_hit_kernel(sx, sy, heading, aperture, max_range, seg, seg_box, offsets, poly_box, circ):
    n = sx.shape[0]
    out = np.full(n, math.inf)
    n_poly = offsets.shape[0] - 1
    for i in range(n):
        x, y, R = sx[i], sy[i], max_range[i]
        ux, uy, n1x, n1y, n2x, n2y, mode = _cone_frame(heading[i], aperture[i])
        px, py = x + NUDGE_M * ux, y + NUDGE_M * uy
        inside = False
        for q in range(n_poly):
            if (poly_box[q, 0] <= px <= poly_box[q, 2] and poly_box[q, 1] <= py <= poly_box[q, 3]
                    and _point_in_ring(px, py, seg, offsets[q], offsets[q + 1])):
                inside = True
                break
        if inside:
            out[i] = 0.0
            continue
        best = math.inf
        for e in range(seg.shape[0]):
            if (seg_box[e, 0] > x + R or seg_box[e, 2] < x - R
                    or seg_box[e, 1] > y + R or seg_box[e, 3] < y - R):
                continue
            best = min(best, _segment_hit(x, y, seg[e, 0], seg[e, 1], seg[e, 2], seg[e, 3],
                                          n1x, n1y, n2x, n2y, mode))
        for c in range(circ.shape[0]):
            cx, cy, r = circ[c, 0], circ[c, 1], circ[c, 2]
            if abs(cx - x) > R + r or abs(cy - y) > R + r:
                continue
            best = min(best, _circle_hit(x, y, heading[i], aperture[i], cx, cy, r))
        if best <= R + RANGE_TOLERANCE_M:
            out[i] = best
    return out


@njit(cache=True)
def _circles_flat(sx, sy, heading, aperture, max_range, cx, cy, r):
    out = np.empty(sx.shape[0])
    for i in range(sx.shape[0]):
        d = _circle_hit(sx[i], sy[i], heading[i], aperture[i], cx[i], cy[i], r[i])
        out[i] = d if d <= max_range[i] + RANGE_TOLERANCE_M else math.inf
    return out


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def first_hit_distance(sensors: SensorArray, geometry: WorldGeometry) -> np.ndarray:
    """True range of every sensor: distance to the closest shape point inside its cone.

    Parameters
    ----------
    sensors : SensorArray
        n sensors (positions, headings, full apertures in radians, ranges in metres).
    geometry : WorldGeometry
        Polygons (filled), open segments and discs of the world.

    Returns
    -------
    (n,) float64
        Metres; 0 for a sensor inside a shape (or on one, looking into it), +inf where nothing
        lies in the cone within ``max_range_m`` (a hit at exactly max range counts).
    """
    seg = geometry.segments
    off = geometry.polygon_offsets
    seg_box = np.empty((seg.shape[0], 4))
    seg_box[:, 0] = np.minimum(seg[:, 0], seg[:, 2])
    seg_box[:, 1] = np.minimum(seg[:, 1], seg[:, 3])
    seg_box[:, 2] = np.maximum(seg[:, 0], seg[:, 2])
    seg_box[:, 3] = np.maximum(seg[:, 1], seg[:, 3])
    n_poly = off.shape[0] - 1
    poly_box = np.empty((n_poly, 4))
    if n_poly:
        starts, counts = off[:-1], np.diff(off)
        nz = counts > 0
        poly_box[:] = (np.inf, np.inf, -np.inf, -np.inf)  # an empty ring contains nothing
        if np.any(nz):
            ring_box = seg_box[: off[-1]]  # open segments after the rings are no polygon's
            poly_box[nz, 0] = np.minimum.reduceat(ring_box[:, 0], starts[nz])
            poly_box[nz, 1] = np.minimum.reduceat(ring_box[:, 1], starts[nz])
            poly_box[nz, 2] = np.maximum.reduceat(ring_box[:, 2], starts[nz])
            poly_box[nz, 3] = np.maximum.reduceat(ring_box[:, 3], starts[nz])
    return _first_hit_kernel(_f64(sensors.x_m), _f64(sensors.y_m), _f64(sensors.heading_rad),
                             _f64(sensors.aperture_rad), _f64(sensors.max_range_m),
                             seg, seg_box, off, poly_box, geometry.circles)


def first_hit_circles(sx, sy, heading, aperture, max_range, cx, cy, r) -> np.ndarray:
    """Range a sensor would read from a disc alone, broadcast over all arguments.

    Parameters
    ----------
    sx, sy : array_like, metres
        Sensor positions.
    heading, aperture : array_like, radians
        Sensor heading (CCW from +x) and full cone angle.
    max_range : array_like, metres
    cx, cy, r : array_like, metres
        Disc centre and radius (e.g. a robot's footprint).

    Returns
    -------
    ndarray float64, the broadcast shape
        Same semantics as :func:`first_hit_distance` for one disc: 0 inside, +inf for no echo.
    """
    arrays = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                   for v in (sx, sy, heading, aperture, max_range, cx, cy, r)))
    shape = arrays[0].shape
    flat = [np.ascontiguousarray(a.reshape(-1)) for a in arrays]
    return _circles_flat(*flat).reshape(shape)


__all__ = ["WorldGeometry", "first_hit_distance", "first_hit_circles",
           "EDGE_TOLERANCE_M", "NUDGE_M", "RANGE_TOLERANCE_M"]
