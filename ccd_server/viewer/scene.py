"""The viewer state as Foxglove's well-known messages (``foxglove-sdk``), no I/O.

Frames follow REP-103/105: everything is drawn in ``map`` (x right, y up, metres, origin at the
area's bottom-left corner, as the protocol's world frame); each robot gets ``{id}/base_link``
(``/tf``). ``foxglove.Grid`` rows run along +y from the grid's origin, so our rasters (row 0 =
top) are flipped before packing. Every scene message replaces the whole scene of its topic
(a delete-all, then the current entities), so a robot or obstacle that is gone disappears.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from foxglove.messages import (
    ArrowPrimitive, Color, CubePrimitive, CylinderPrimitive, FrameTransform, FrameTransforms,
    Grid, KeyValuePair, LinePrimitive, LinePrimitiveLineType, PackedElementField,
    PackedElementFieldNumericType, Point3, Pose, Quaternion, SceneEntity, SceneEntityDeletion,
    SceneEntityDeletionType, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector2,
    Vector3,
)

from ccd_server.viewer.state import LAYERS, TRUTH, ViewerState

MAP_FRAME = "map"
F32 = PackedElementFieldNumericType.Float32
I8 = PackedElementFieldNumericType.Int8
# node colours (tab10-like); a dead node's sensors are grey
PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
           (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]
DEAD = Color(r=0.35, g=0.35, b=0.35, a=0.6)


@dataclass(frozen=True)
class GridLayout:
    """How a raster is packed into a ``foxglove.Grid``: every ``stride``-th point (1 unless the
    raster exceeds ``viewer.grid_max_points``), ``rows`` x ``cols`` cells of ``cell_m``."""

    stride: int
    rows: int
    cols: int
    cell_m: float


def grid_layout(shape: tuple[int, int], resolution_m: float, max_points: int) -> GridLayout:
    rows, cols = shape
    k = max(1, math.ceil(math.sqrt(rows * cols / max(1, max_points))))
    while -(-rows // k) * -(-cols // k) > max_points:
        k += 1
    return GridLayout(k, -(-rows // k), -(-cols // k), resolution_m * k)


def ts(t_s: float) -> Timestamp:
    return Timestamp.from_epoch_secs(t_s)


def _origin() -> Pose:
    return Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0, y=0, z=0, w=1))


def _yaw(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _at(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_yaw(theta))


def _color(i: int, a: float = 1.0) -> Color:
    r, g, b = PALETTE[i % len(PALETTE)]
    return Color(r=r, g=g, b=b, a=a)


def map_grid(state: ViewerState, max_points: int, stamp_s: float) -> Grid | None:
    """``/map``: the layers S, U, E, O, A, I (and ``truth``) as float32 fields, bottom row first."""
    if state.grid is None or "S" not in state.layers:
        return None
    names = [n for n in (*LAYERS, TRUTH) if n in state.layers]
    lay = grid_layout(state.grid.shape, state.grid.resolution_m, max_points)
    k = lay.stride
    stack = np.stack([state.layers[n][::-1][::k, ::k] for n in names], axis=-1).astype("<f4")
    fields = [PackedElementField(name=n, offset=4 * i, type=F32) for i, n in enumerate(names)]
    return Grid(timestamp=ts(stamp_s), frame_id=MAP_FRAME, pose=_origin(), column_count=lay.cols,
                cell_size=Vector2(x=lay.cell_m, y=lay.cell_m), row_stride=4 * len(names) * lay.cols,
                cell_stride=4 * len(names), fields=fields, data=np.ascontiguousarray(stack).tobytes())


def occupancy_grid(state: ViewerState, stamp_s: float) -> Grid | None:
    """``/map/occupancy``: the snapshot's ROS ``OccupancyGrid`` data (int8, row 0 at the origin,
    0..100, -1 unknown) as a one-field grid, full resolution."""
    occ = state.occupancy_grid
    if occ is None or state.grid is None:
        return None
    rows, cols = occ.shape
    res = state.grid.resolution_m
    return Grid(timestamp=ts(stamp_s), frame_id=MAP_FRAME, pose=_origin(), column_count=cols,
                cell_size=Vector2(x=res, y=res), row_stride=cols, cell_stride=1,
                fields=[PackedElementField(name="occupancy", offset=0, type=I8)],
                data=np.ascontiguousarray(occ, dtype=np.int8).tobytes())


def _replace_all(stamp_s: float, entities: list[SceneEntity]) -> SceneUpdate:
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts(stamp_s), type=SceneEntityDeletionType.All)],
                       entities=entities)


def robots_scene(state: ViewerState, stamp_s: float) -> SceneUpdate:
    """``/robots``: each robot's footprint disc, heading arrow and id."""
    out = []
    for i, (rid, r) in enumerate(sorted(state.robots.items())):
        d = 2 * r.radius_m
        out.append(SceneEntity(
            timestamp=ts(stamp_s), frame_id=MAP_FRAME, id=f"robot/{rid}",
            metadata=[KeyValuePair(key="robot_id", value=rid)],
            cylinders=[CylinderPrimitive(pose=_at(r.x, r.y, 0.01), size=Vector3(x=d, y=d, z=0.02),
                                         bottom_scale=1, top_scale=1, color=_color(i, 0.8))],
            arrows=[ArrowPrimitive(pose=_at(r.x, r.y, 0.03, r.theta), shaft_length=r.radius_m,
                                   shaft_diameter=r.radius_m * 0.25, head_length=r.radius_m * 0.6,
                                   head_diameter=r.radius_m * 0.6, color=Color(r=1, g=1, b=1, a=1))],
            texts=[TextPrimitive(pose=_at(r.x, r.y + r.radius_m + 0.05, 0.05), billboard=True,
                                 font_size=14, scale_invariant=True, color=Color(r=1, g=1, b=1, a=1),
                                 text=rid)]))
    return _replace_all(stamp_s, out)


def plans_scene(state: ViewerState, stamp_s: float) -> SceneUpdate:
    """``/plans``: each robot's current waypoints as a line strip (none for ``no_path``)."""
    out = []
    for i, (rid, p) in enumerate(sorted(state.plans.items())):
        if not p.waypoints:
            continue
        pts = [Point3(x=float(x), y=float(y), z=0.02) for x, y in p.waypoints]
        out.append(SceneEntity(
            timestamp=ts(stamp_s), frame_id=MAP_FRAME, id=f"plan/{rid}",
            metadata=[KeyValuePair(key="robot_id", value=rid), KeyValuePair(key="plan_id", value=str(p.plan_id)),
                      KeyValuePair(key="reason", value=p.reason)],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_origin(), thickness=0.02,
                                 points=pts, color=_color(i))],
            spheres=[SpherePrimitive(pose=_at(float(p.waypoints[-1][0]), float(p.waypoints[-1][1]), 0.02), size=Vector3(x=0.06, y=0.06, z=0.06),
                                     color=_color(i))]))
    return _replace_all(stamp_s, out)


def sensors_scene(state: ViewerState, stamp_s: float, size_m: float = 0.03) -> SceneUpdate:
    """``/sensors``: every announced sensor as a dot, coloured by node, grey when it is dead."""
    out = []
    for i, (node, v) in enumerate(sorted(state.sensors.items())):
        color = _color(i) if v.alive else DEAD
        spheres = [SpherePrimitive(pose=_at(float(x), float(y), 0.015),
                                   size=Vector3(x=size_m, y=size_m, z=size_m), color=color)
                   for x, y in zip(v.x, v.y)]
        out.append(SceneEntity(timestamp=ts(stamp_s), frame_id=MAP_FRAME, id=f"sensors/{node}",
                               metadata=[KeyValuePair(key="node_id", value=node),
                                         KeyValuePair(key="alive", value=str(v.alive).lower())],
                               spheres=spheres))
    return _replace_all(stamp_s, out)


def obstacles_scene(state: ViewerState, stamp_s: float, height_m: float = 0.1) -> SceneUpdate:
    """``/obstacles``: the simulated world's active obstacles (rect, circle, polygon)."""
    red = Color(r=0.9, g=0.2, b=0.2, a=0.6)
    out = []
    for oid, shape in sorted(state.obstacles.items()):
        cubes, cylinders, lines = [], [], []
        kind = shape.get("type")
        if kind == "rect":
            (x0, y0), (x1, y1) = shape["min"], shape["max"]
            cubes.append(CubePrimitive(pose=_at((x0 + x1) / 2, (y0 + y1) / 2, height_m / 2),
                                       size=Vector3(x=x1 - x0, y=y1 - y0, z=height_m), color=red))
        elif kind == "circle":
            (cx, cy), d = shape["center"], 2 * shape["radius"]
            cylinders.append(CylinderPrimitive(pose=_at(cx, cy, height_m / 2), size=Vector3(x=d, y=d, z=height_m),
                                               bottom_scale=1, top_scale=1, color=red))
        elif kind == "polygon":
            pts = [Point3(x=float(x), y=float(y), z=0.02) for x, y in shape["points"]]
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_origin(), thickness=0.03,
                                       points=pts, color=red))
        else:
            continue
        out.append(SceneEntity(timestamp=ts(stamp_s), frame_id=MAP_FRAME, id=f"obstacle/{oid}",
                               metadata=[KeyValuePair(key="obstacle_id", value=oid)],
                               cubes=cubes, cylinders=cylinders, lines=lines))
    return _replace_all(stamp_s, out)


def transforms(state: ViewerState, stamp_s: float) -> FrameTransforms:
    """``/tf``: ``map`` -> ``{robot}/base_link`` at each robot's pose."""
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=ts(stamp_s), parent_frame_id=MAP_FRAME, child_frame_id=f"{rid}/base_link",
                       translation=Vector3(x=r.x, y=r.y, z=0.0), rotation=_yaw(r.theta))
        for rid, r in sorted(state.robots.items())])


__all__ = ["MAP_FRAME", "GridLayout", "grid_layout", "map_grid", "obstacles_scene", "occupancy_grid",
           "plans_scene", "robots_scene", "sensors_scene", "transforms"]
