"""Obstacle shapes (rectangles, circles, polygons): parsing, bounds, point tests, rasterisation.

One place for the geometry of a shape, shared by the simulated world (``wsn_common.world``),
the CCD's ground-truth layer and the figures. Coordinates are world metres (origin bottom-left,
y up); rasters follow ``Grid`` (row 0 at the top).
"""

from __future__ import annotations

import numpy as np
from pydantic import TypeAdapter

from wsn_common.config import CircleShape, PolygonShape, RectShape, Shape
from wsn_common.geometry import Grid

_SHAPE_ADAPTER: TypeAdapter = TypeAdapter(Shape)


def parse_shape(shape) -> RectShape | CircleShape | PolygonShape:
    """A shape model from a model or its config dict; ``pydantic.ValidationError`` when malformed."""
    if isinstance(shape, (RectShape, CircleShape, PolygonShape)):
        return shape
    return _SHAPE_ADAPTER.validate_python(shape)


def shape_outline(shape) -> np.ndarray:
    """Vertices (p, 2) float64 of a rect (counter-clockwise) or polygon; circles have none."""
    if isinstance(shape, RectShape):
        (x0, y0), (x1, y1) = shape.min, shape.max
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
    if isinstance(shape, PolygonShape):
        return np.asarray(shape.points, dtype=np.float64)
    raise TypeError(f"{type(shape).__name__} has no polygon outline")


def shape_bounds(shape) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) of a shape, metres."""
    if isinstance(shape, CircleShape):
        (cx, cy), r = shape.center, shape.radius
        return cx - r, cy - r, cx + r, cy + r
    v = shape_outline(shape)
    return float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()), float(v[:, 1].max())


def shape_contains(shape, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Point-in-shape for arrays of points (same shape), bool.

    Rects and circles are closed (a point on the edge is inside); polygons use the
    crossing-number rule (half-open edges, exact for points off the boundary).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if isinstance(shape, RectShape):
        return (x >= shape.min[0]) & (x <= shape.max[0]) & (y >= shape.min[1]) & (y <= shape.max[1])
    if isinstance(shape, CircleShape):
        (cx, cy), r = shape.center, shape.radius
        return (x - cx) ** 2 + (y - cy) ** 2 <= r * r
    v = shape_outline(shape)
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    for (x0, y0), (x1, y1) in zip(v, np.roll(v, -1, axis=0)):
        if y0 == y1:
            continue
        crosses = (y0 > y) != (y1 > y)
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < x_cross)
    return inside


def rasterize_shapes(grid: Grid, shapes) -> np.ndarray:
    """(rows, cols) uint8 raster of ``grid``: 1 where a point centre lies in any of ``shapes``
    (shape models or their config dicts), row 0 at the top. Each shape is tested only on the
    raster window of its bounding box."""
    out = np.zeros(grid.shape, dtype=np.uint8)
    xs, ys = grid.x_m, grid.y_m
    for shape in shapes:
        shape = parse_shape(shape)
        x0, y0, x1, y1 = shape_bounds(shape)
        j0, j1 = np.searchsorted(xs, x0, "left"), np.searchsorted(xs, x1, "right")
        # ys descends: rows with y in [y0, y1]
        i0 = int(np.searchsorted(-ys, -y1, "left"))
        i1 = int(np.searchsorted(-ys, -y0, "right"))
        if j1 <= j0 or i1 <= i0:
            continue
        X, Y = np.meshgrid(xs[j0:j1], ys[i0:i1])
        out[i0:i1, j0:j1] |= shape_contains(shape, X, Y).astype(np.uint8)
    return out
