"""Exact first-hit-in-cone geometry: hand-computed cases and a dense ray-sampling check."""

import math
import time

import numpy as np
import pytest
from wsn_common.errors import ConfigError

from wsn_common.geometry import SensorArray
from wsn_common.cone_geometry import WorldGeometry, first_hit_circles, first_hit_distance

Q = math.pi / 4  # 45 deg
RIGHT = math.pi / 2  # a 90 deg aperture


def sensors(x, y, heading, aperture=RIGHT, max_range=0.3) -> SensorArray:
    x = np.atleast_1d(np.asarray(x, dtype=float))
    n = x.shape[0]

    def full(v):
        return np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()

    return SensorArray(np.arange(n, dtype=np.int64), x, full(y), full(heading), full(aperture),
                       full(max_range))


def rect(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def hit(s, **prims) -> np.ndarray:
    return first_hit_distance(s, WorldGeometry.from_primitives(**prims))


# ---- hand-computed cases ------------------------------------------------------------------


def test_corner_sensor_box_one_decimetre_along_the_diagonal():
    # sensor on the top-left corner (0, 0.25) of cell [0, .25]^2, heading down-right into it;
    # the box's top-left corner sits 0.1 m down the diagonal
    d = 0.1 / math.sqrt(2)
    box = rect(d, 0.05, 0.2, 0.25 - d)
    assert hit(sensors(0.0, 0.25, -Q), polygons=[box])[0] == pytest.approx(0.1, abs=1e-12)


def test_box_flush_with_the_cone_edge_is_seen_at_its_near_corner():
    # heading 45 deg: the cone spans 0..90 deg; the box's bottom edge lies on the 0 deg ray
    assert hit(sensors(0.0, 0.0, Q), polygons=[rect(0.1, 0.0, 0.2, 0.1)])[0] == pytest.approx(0.1)


def test_box_just_outside_and_just_inside_the_aperture():
    # heading +x, cone +-45 deg; the box's lowest, rightmost corner (0.15, y0) is its
    # smallest bearing
    y_out = 0.15 * math.tan(math.radians(46))
    y_in = 0.15 * math.tan(math.radians(44))
    s = sensors([0.0, 0.0], 0.0, 0.0)
    out = hit(s.subset([0]), polygons=[rect(0.1, y_out, 0.15, y_out + 0.05)])
    assert out[0] == math.inf
    # partly inside: the bottom edge enters the cone where it crosses the 45 deg ray (x = y_in)
    inside = hit(s.subset([1]), polygons=[rect(0.1, y_in, 0.15, y_in + 0.05)])
    assert inside[0] == pytest.approx(y_in * math.sqrt(2), abs=1e-8)


def test_box_beyond_range_and_at_exact_range():
    s = sensors([0.0], 0.0, 0.0)
    assert hit(s, polygons=[rect(0.31, -0.05, 0.4, 0.05)])[0] == math.inf
    assert hit(s, polygons=[rect(0.3, -0.05, 0.4, 0.05)])[0] == pytest.approx(0.3, abs=1e-15)


def test_segment_crossing_only_a_boundary_ray():
    # open segment (0.1, 0.2) -> (0.35, 0.1): the first end is outside the aperture (63 deg),
    # the second beyond range (0.364 m), the closest point of its line is off the segment;
    # it enters the cone where it crosses the 45 deg ray at x = y = 0.24 / 1.4
    seg = [(0.1, 0.2, 0.35, 0.1)]
    expected = 0.24 / 1.4 * math.sqrt(2)
    assert hit(sensors(0.0, 0.0, 0.0), segments=seg)[0] == pytest.approx(expected, abs=1e-8)


def test_segment_crossing_the_range_arc_counts_within_range():
    # a long wall at x = 0.25 crossing the arc: closest point (0.25, 0) straight ahead
    seg = [(0.25, -1.0, 0.25, 1.0)]
    assert hit(sensors(0.0, 0.0, 0.0), segments=seg)[0] == pytest.approx(0.25)


def test_circle_centre_in_cone_and_circle_crossing_a_boundary_ray():
    s = sensors([0.0, 0.0], 0.0, 0.0)
    got = first_hit_distance(s, WorldGeometry.from_primitives(circles=[(0.2, 0.05, 0.05)]))
    assert got[0] == pytest.approx(math.hypot(0.2, 0.05) - 0.05)
    # centre straight up (outside the cone); the disc reaches across the 45 deg ray:
    # t = b - sqrt(b^2 - (d^2 - r^2)), b = 0.2 cos 45, d = 0.2, r = 0.15
    b = 0.2 / math.sqrt(2)
    t = b - math.sqrt(b * b - (0.04 - 0.0225))
    got = first_hit_distance(s, WorldGeometry.from_primitives(circles=[(0.0, 0.2, 0.15)]))
    assert got[0] == pytest.approx(t, abs=1e-12)
    # smaller disc up there: entirely outside the cone
    assert first_hit_circles(0, 0, 0, RIGHT, 0.3, 0.0, 0.2, 0.05) == math.inf


def test_first_hit_circles_broadcasts_over_pairs():
    # 3 sensors x 2 discs -> (3, 2)
    sx = np.array([[0.0], [1.0], [0.0]])
    heading = np.array([[0.0], [0.0], [math.pi]])
    cx = np.array([0.2, 1.2])
    got = first_hit_circles(sx, 0.0, heading, RIGHT, 0.3, cx, 0.0, 0.05)
    assert got.shape == (3, 2)
    np.testing.assert_allclose(got, [[0.15, np.inf], [np.inf, 0.15], [np.inf, np.inf]])


def test_sensor_inside_a_shape_reads_zero():
    s = sensors([0.5, 2.0, 3.0], [0.5, 2.0, 3.0], 1.0)
    g = WorldGeometry.from_primitives(
        polygons=[rect(0.0, 0.0, 1.0, 1.0), [(1.5, 1.5), (2.5, 1.6), (2.1, 2.6)]],
        circles=[(3.0, 3.05, 0.2)])
    np.testing.assert_array_equal(first_hit_distance(s, g), [0.0, 0.0, 0.0])


def test_sensor_on_box_corner_facing_in_reads_zero_facing_away_sees_nothing():
    # box [0, .25]^2; sensors on its top-right corner (.25, .25)
    box = rect(0.0, 0.0, 0.25, 0.25)
    s = sensors([0.25] * 3, 0.25, [-3 * Q, Q, -Q])  # in (down-left), away (up-right), down-right
    got = hit(s, polygons=[box])
    # down-right: the cone spans -90..0 deg, the box's right edge runs down its -90 deg edge
    # ray (grazing contact, no echo)
    np.testing.assert_array_equal(got, [0.0, np.inf, np.inf])


def test_neighbour_cell_sensor_sees_the_box_corner():
    # box fills cell [0, .25]^2; the sensor on the bottom-right corner (.5, 0) of the right
    # neighbour heads up-left (cone 90..180 deg) and meets the box corner (.25, 0) on its edge
    # ray from the inside side
    got = hit(sensors(0.5, 0.0, 3 * Q), polygons=[rect(0.0, 0.0, 0.25, 0.25)])
    assert got[0] == pytest.approx(0.25)


def test_wide_and_full_cones():
    box = [rect(-0.2, -0.05, -0.1, 0.05)]  # behind a sensor heading +x
    assert hit(sensors(0.0, 0.0, 0.0, aperture=math.radians(270)), polygons=box)[0] == math.inf
    assert hit(sensors(0.0, 0.0, 0.0, aperture=2 * math.pi), polygons=box)[0] == pytest.approx(0.1)
    # 270 deg: the box straddles the -135 deg edge ray (the part at bearing > -135 deg counts)
    side = [rect(-0.2, -0.3, -0.1, -0.1)]
    got = hit(sensors(0.0, 0.0, 0.0, aperture=math.radians(270)), polygons=side)[0]
    assert got == pytest.approx(0.1 * math.sqrt(2))


def test_empty_geometry_and_bad_offsets():
    assert hit(sensors([0.0, 1.0], 0.0, 0.0))[0] == math.inf
    with pytest.raises(ConfigError):
        WorldGeometry(np.zeros((2, 4)), np.array([0, 3]), np.zeros((0, 3)))


# ---- brute force against dense ray sampling ---------------------------------------------------


def _ray_segment(ox, oy, dx, dy, seg):
    """Ray parameter of each (ray, segment) crossing, inf if none: shapes (n, K, m)."""
    ax, ay, bx, by = (seg[:, k] for k in range(4))
    ex, ey = bx - ax, by - ay
    den = dx[..., None] * ey - dy[..., None] * ex
    wx, wy = ax - ox[:, None, None], ay - oy[:, None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * ey - wy * ex) / den
        u = (wx * dy[..., None] - wy * dx[..., None]) / den
    ok = (np.abs(den) > 1e-15) & (t >= 0) & (u >= 0) & (u <= 1)
    return np.where(ok, t, np.inf)


def _ray_circle(ox, oy, dx, dy, circ):
    wx = circ[:, 0] - ox[:, None, None]
    wy = circ[:, 1] - oy[:, None, None]
    b = wx * dx[..., None] + wy * dy[..., None]
    disc = b * b - (wx * wx + wy * wy - circ[:, 2] ** 2)
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    inside = wx * wx + wy * wy < circ[:, 2] ** 2
    return np.where(inside, 0.0, np.where((disc >= 0) & (t >= 0), t, np.inf))


def _random_scene(rng):
    polys = []
    for _ in range(6):  # random convex-ish star polygons
        c = rng.uniform(0.2, 1.8, 2)
        k = rng.integers(3, 7)
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        rad = rng.uniform(0.05, 0.25, k)
        polys.append(c + np.c_[rad * np.cos(ang), rad * np.sin(ang)])
    circles = np.c_[rng.uniform(0.2, 1.8, (4, 2)), rng.uniform(0.03, 0.15, 4)]
    walls = np.c_[rng.uniform(0, 2, (3, 2)), rng.uniform(0, 2, (3, 2))]
    return polys, circles, walls


def _boundary_points(geo, spacing):
    """Points every ``spacing`` metres along all edges and circles: (N, 2)."""
    pts = []
    for x0, y0, x1, y1 in geo.segments:
        u = np.linspace(0.0, 1.0, max(2, int(np.hypot(x1 - x0, y1 - y0) / spacing) + 2))
        pts.append(np.c_[x0 + u * (x1 - x0), y0 + u * (y1 - y0)])
    for cx, cy, r in geo.circles:
        a = np.linspace(0.0, 2 * np.pi, int(2 * np.pi * r / spacing) + 2)
        pts.append(np.c_[cx + r * np.cos(a), cy + r * np.sin(a)])
    return np.vstack(pts)


def _sensor_inside(geo, s):
    inside = np.zeros(len(s), dtype=bool)
    for q in range(geo.n_polygons):
        x0, y0, x1, y1 = geo.segments[geo.polygon_offsets[q]:geo.polygon_offsets[q + 1]].T
        sx, sy = s.x_m[:, None], s.y_m[:, None]
        cross = ((y0 > sy) != (y1 > sy)) & (sx < x0 + (sy - y0) * (x1 - x0) / (y1 - y0))
        inside |= cross.sum(axis=1) % 2 == 1
    for cx, cy, r in geo.circles:
        inside |= np.hypot(s.x_m - cx, s.y_m - cy) < r
    return inside


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_matches_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    polys, circles, walls = _random_scene(rng)
    geo = WorldGeometry.from_primitives(polygons=polys, circles=circles, segments=walls)
    n, k = 150, 1441
    aperture = rng.choice(np.radians([30.0, 90.0, 180.0, 270.0, 360.0]), n)
    s = sensors(rng.uniform(0, 2, n), rng.uniform(0, 2, n), rng.uniform(-np.pi, np.pi, n),
                aperture, rng.uniform(0.2, 0.6, n))
    exact = first_hit_distance(s, geo)
    inside = _sensor_inside(geo, s)
    R = s.max_range_m

    # 1. rays strictly inside each open cone: exact is never longer than what a ray meets
    frac = (np.arange(k) + 0.5) / k - 0.5
    theta = s.heading_rad[:, None] + aperture[:, None] * frac
    dx, dy = np.cos(theta), np.sin(theta)
    t = np.minimum(_ray_segment(s.x_m, s.y_m, dx, dy, geo.segments).min(axis=2),
                   _ray_circle(s.x_m, s.y_m, dx, dy, geo.circles).min(axis=2)).min(axis=1)
    by_rays = np.where(inside, 0.0, np.where(t <= R, t, np.inf))
    assert np.all(exact <= by_rays + 1e-9)
    assert np.isfinite(by_rays).sum() > 30  # the scene really is hit

    # 2. boundary points every 0.5 mm: exact within that of the closest one in the cone
    spacing = 5e-4
    pts = _boundary_points(geo, spacing)
    vx, vy = pts[:, 0] - s.x_m[:, None], pts[:, 1] - s.y_m[:, None]
    dist = np.hypot(vx, vy)
    off = np.abs(np.angle(np.exp(1j * (np.arctan2(vy, vx) - s.heading_rad[:, None]))))
    seen = (off < aperture[:, None] / 2) | (aperture[:, None] >= 2 * np.pi)
    d = np.where(seen & (dist <= R[:, None]), dist, np.inf).min(axis=1)
    by_points = np.where(inside, 0.0, d)
    assert np.all(exact <= by_points + 1e-9)

    # rays miss little near a grazing edge, points miss little in a cone's narrow tip: the
    # better of the two is within the point spacing of the exact range
    best = np.minimum(by_rays, by_points)
    finite = np.isfinite(best)
    assert np.max(best[finite] - exact[finite]) <= spacing
    # exact hits both miss: only slivers shorter than the spacing at a cone edge
    assert np.sum(np.isfinite(exact) & ~finite) <= 1


def test_ten_thousand_sensors_hundreds_of_edges_is_fast():
    rng = np.random.default_rng(7)
    side = 25.0  # a 25 m x 25 m floor, 100 boxes = 400 edges plus 50 discs
    boxes = [rect(x, y, x + w, y + h) for x, y, w, h in
             np.c_[rng.uniform(0, side, (100, 2)), rng.uniform(0.1, 1.0, (100, 2))]]
    posts = np.c_[rng.uniform(0, side, (50, 2)), np.full(50, 0.1)]
    geo = WorldGeometry.from_primitives(polygons=boxes, circles=posts)
    n = 10_000
    s = sensors(rng.uniform(0, side, n), rng.uniform(0, side, n), rng.uniform(-3, 3, n))
    first_hit_distance(s.subset([0]), geo)  # compile
    t0 = time.perf_counter()
    out = first_hit_distance(s, geo)
    assert time.perf_counter() - t0 < 0.5
    assert np.isfinite(out).any()
