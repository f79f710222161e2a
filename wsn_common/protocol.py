"""The wire contract: key expressions and message models, imported by all three packages.

Everything that crosses Zenoh is defined here and documented in ``docs/PROTOCOL.md``:

- sensor readings travel in a compact little-endian binary batch (``encode_readings`` /
  ``decode_readings``);
- everything robot-facing or control-related is UTF-8 JSON validated by a pydantic model, so a
  client in any language can speak it (the JSON Schemas in ``docs/schemas/`` are generated from
  these models by ``python -m wsn_common.protocol --write-schemas docs/schemas``).

This module holds pure conversions only (bytes <-> models); it never touches a session.
Decoding errors raise ``MessageError``; the I/O layer counts and drops them.
"""

from __future__ import annotations

import base64
import json
import re
import struct
import sys
import zlib
from enum import StrEnum
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from wsn_common.config import AreaConfig, Shape
from wsn_common.errors import ConfigError, MessageError
from wsn_common.robot_motion import as_moving_discs

PROTOCOL_VERSION = 1
NODE_ID_PATTERN = r"^[A-Za-z0-9_\-]{1,64}$"
ROBOT_ID_PATTERN = NODE_ID_PATTERN
_ID_RE = re.compile(NODE_ID_PATTERN)


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------


class Keys:
    """All key expressions of one deployment, under a configurable prefix (default ``wsn``)."""

    def __init__(self, prefix: str = "wsn") -> None:
        self.prefix = prefix.strip("/")
        p = self.prefix
        self.readings_all = f"{p}/readings/*"
        self.nodes_all = f"{p}/nodes/*"
        self.sensors_all = f"{p}/sensors/*"
        self.world_commands = f"{p}/world/obstacles"
        self.world_events_all = f"{p}/world/events/*"
        self.world_state_all = f"{p}/world/state/*"
        self.ccd_map = f"{p}/ccd/map"
        self.ccd_status = f"{p}/ccd/status"
        self.ccd_map_updates = f"{p}/ccd/map/updates"
        self.robot_pose_all = f"{p}/robots/*/pose"
        self.robot_goal_all = f"{p}/robots/*/goal"
        self.robot_path_all = f"{p}/robots/*/path"
        # the robot lifecycle (docs/PROTOCOL.md §7): join, leave, cancel a goal, liveliness
        self.robot_join_all = f"{p}/robots/*/join"
        self.robot_leave_all = f"{p}/robots/*/leave"
        self.robot_cancel_all = f"{p}/robots/*/cancel"
        self.robot_alive_all = f"{p}/robots/*/alive"
        self.ccd_fleet = f"{p}/ccd/fleet"
        # the CCD's routing request to the nodes, and the tiled CCD's internal keys
        self.ccd_tiling = f"{p}/ccd/tiling"
        self.ccd_robot_discs = f"{p}/ccd/robot_discs"
        self.tile_sums_all = f"{p}/ccd/tiles/*/sums"
        self.tile_status_all = f"{p}/ccd/tiles/*/status"
        self.tile_workers_all = f"{p}/ccd/workers/*"
        # the CCD's liveliness token, one per start: its last segment is the CCD's epoch
        self.ccd_alive_all = f"{p}/ccd/alive/*"

    @staticmethod
    def _check(kind: str, ident: str) -> str:
        """The ids reaching here come from peers (tokens, key segments): the CLIs check their
        own ``--node-id`` / ``--robot-id`` first (``ConfigError``)."""
        if not _ID_RE.match(ident):
            raise MessageError(f"{kind} id {ident!r} must match {NODE_ID_PATTERN}")
        return ident

    def readings(self, node_id: str) -> str:
        return f"{self.prefix}/readings/{self._check('node', node_id)}"

    def node_token(self, node_id: str) -> str:
        return f"{self.prefix}/nodes/{self._check('node', node_id)}"

    def sensors(self, node_id: str) -> str:
        return f"{self.prefix}/sensors/{self._check('node', node_id)}"

    def world_events(self, node_id: str) -> str:
        return f"{self.prefix}/world/events/{self._check('node', node_id)}"

    def world_state(self, node_id: str) -> str:
        return f"{self.prefix}/world/state/{self._check('node', node_id)}"

    def robot_pose(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/pose"

    def robot_goal(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/goal"

    def robot_path(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/path"

    def robot_join(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/join"

    def robot_leave(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/leave"

    def robot_cancel(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/cancel"

    def robot_alive(self, robot_id: str) -> str:
        return f"{self.prefix}/robots/{self._check('robot', robot_id)}/alive"

    def ccd_alive(self, epoch: str) -> str:
        return f"{self.prefix}/ccd/alive/{self._check('ccd epoch', epoch)}"

    def tile_readings(self, tile_id: str, node_id: str) -> str:
        return f"{self.prefix}/tiles/{self._check('tile', tile_id)}/readings/{self._check('node', node_id)}"

    def tile_readings_all(self, tile_id: str) -> str:
        return f"{self.prefix}/tiles/{self._check('tile', tile_id)}/readings/*"

    def tile_sums(self, tile_id: str) -> str:
        return f"{self.prefix}/ccd/tiles/{self._check('tile', tile_id)}/sums"

    def tile_status(self, tile_id: str) -> str:
        return f"{self.prefix}/ccd/tiles/{self._check('tile', tile_id)}/status"

    def tile_worker(self, tile_id: str) -> str:
        return f"{self.prefix}/ccd/workers/{self._check('tile', tile_id)}"

    def tile_of(self, key: str) -> str:
        """The tile id in ``prefix/ccd/tiles/{id}/...`` keys."""
        return self._id_after(key, ("ccd", "tiles"), "tile")

    def last_segment(self, key: str) -> str:
        """The id in ``prefix/kind/{id}`` keys."""
        return str(key).rsplit("/", 1)[-1]

    def robot_of(self, key: str) -> str:
        """The robot id in ``prefix/robots/{id}/...`` keys, checked against ``ROBOT_ID_PATTERN``
        (``MessageError`` otherwise: a key segment like ``r.odd`` names no robot we may answer)."""
        return self._check("robot", self._id_after(key, ("robots",), "robot"))

    def epoch_of(self, key: str) -> str:
        """The CCD epoch in a ``prefix/ccd/alive/{epoch}`` token key (``MessageError`` otherwise)."""
        parts = str(key).split("/")
        pre = self.prefix.split("/")
        if len(parts) != len(pre) + 3 or parts[:len(pre)] != pre or parts[len(pre):-1] != ["ccd", "alive"]:
            raise MessageError(f"not a CCD token key: {key}")
        return self._check("ccd epoch", parts[-1])

    def _id_after(self, key: str, levels: tuple[str, ...], kind: str) -> str:
        """The id in ``prefix/{levels}/{id}/...`` keys (at least one level after the id)."""
        parts = str(key).split("/")
        pre = self.prefix.split("/")
        n, m = len(pre), len(pre) + len(levels)
        if len(parts) < m + 2 or parts[:n] != pre or parts[n:m] != list(levels):
            raise MessageError(f"not a {kind} key: {key}")
        return parts[m]


# --------------------------------------------------------------------------------------------
# Readings: compact binary batch
# --------------------------------------------------------------------------------------------

READINGS_MAGIC = b"WSNR"
_HEADER = struct.Struct("<4sBBHI")  # magic, version, flags, reserved, count
READINGS_HEADER_SIZE = _HEADER.size  # 12 bytes
READING_DTYPE = np.dtype(
    [("sensor_id", "<u4"), ("seq", "<u4"), ("stamp", "<f8"), ("range_m", "<f4")], align=False
)
READING_SIZE = READING_DTYPE.itemsize  # 20 bytes
NO_ECHO = float("nan")
MAX_READINGS_PER_BATCH = 1_000_000


def encode_readings(sensor_id, seq, stamp, range_m) -> bytes:
    """One batch of readings as bytes. ``range_m`` NaN means "no echo"; arrays of equal length."""
    sid = np.asarray(sensor_id)
    n = int(sid.shape[0])
    if n > MAX_READINGS_PER_BATCH:
        raise ConfigError(f"batch of {n} readings exceeds {MAX_READINGS_PER_BATCH}")
    for name, arr in (("sensor_id", sid), ("seq", np.asarray(seq))):
        if arr.size and (np.min(arr) < 0 or np.max(arr) > 2**32 - 1):
            raise ConfigError(f"{name} must fit in an unsigned 32-bit integer")
    rec = np.empty(n, dtype=READING_DTYPE)
    rec["sensor_id"] = sid
    rec["seq"] = seq
    rec["stamp"] = stamp
    rec["range_m"] = range_m
    return _HEADER.pack(READINGS_MAGIC, PROTOCOL_VERSION, 0, 0, n) + rec.tobytes()


def decode_readings(payload: bytes | bytearray | memoryview) -> np.ndarray:
    """Decode a batch into a structured array of ``READING_DTYPE`` (a copy, safe to keep).

    Raises ``MessageError`` when the header is wrong or the length does not match the count.
    Per-reading validity (known sensor, range inside [0, max range], finite stamp) is the
    receiver's business: it knows the sensors.
    """
    buf = memoryview(payload)
    if len(buf) < READINGS_HEADER_SIZE:
        raise MessageError(f"readings payload of {len(buf)} bytes is shorter than its header")
    magic, version, _flags, _res, count = _HEADER.unpack_from(buf, 0)
    if magic != READINGS_MAGIC:
        raise MessageError("readings payload has a wrong magic")
    if version != PROTOCOL_VERSION:
        raise MessageError(f"readings payload version {version} is not {PROTOCOL_VERSION}")
    expected = READINGS_HEADER_SIZE + count * READING_SIZE
    if len(buf) != expected:
        raise MessageError(f"readings payload is {len(buf)} bytes, header says {expected}")
    return np.frombuffer(buf, dtype=READING_DTYPE, count=count, offset=READINGS_HEADER_SIZE).copy()


def peek_reading_count(payload: bytes | bytearray | memoryview) -> int | None:
    """The count a batch header claims, bounded by the records the payload can hold (a 12-byte
    header claiming 2**32 - 1 readings counts 0), or None when the header is unreadable. For
    accounting: no header may make the counters lie by more than its own payload's size."""
    buf = memoryview(payload)
    if len(buf) < READINGS_HEADER_SIZE:
        return None
    magic, _v, _f, _r, count = _HEADER.unpack_from(buf, 0)
    if magic != READINGS_MAGIC:
        return None
    return min(int(count), (len(buf) - READINGS_HEADER_SIZE) // READING_SIZE)


# --------------------------------------------------------------------------------------------
# JSON messages
# --------------------------------------------------------------------------------------------


class Message(BaseModel):
    """Base of the JSON messages: unknown fields, NaN/inf and loosely typed values are refused
    (``{"cell": true}`` or ``{"x": "1.5"}`` are errors, not coerced)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    def to_bytes(self) -> bytes:
        return self.model_dump_json(exclude_none=True).encode("utf-8")

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview):
        try:
            return cls.model_validate_json(bytes(payload), strict=True)  # JSON types, exactly
        except ValidationError as err:
            first = err.errors()[0]
            loc = ".".join(str(p) for p in first["loc"]) or "(root)"
            raise MessageError(f"{cls.__name__}: {loc}: {first['msg']}") from None


class SensorInfo(Message):
    """A sensor's placement as its node announces it (world frame, metres, radians)."""

    id: int = Field(ge=0, le=2**32 - 1)
    x_m: float
    y_m: float
    heading_rad: float
    aperture_deg: float = Field(gt=0, le=360)
    max_range_m: float = Field(gt=0)


class SensorAnnouncement(Message):
    """``{prefix}/sensors/{node_id}``: which sensors a node hosts (published at start, queryable)."""

    node_id: str = Field(pattern=NODE_ID_PATTERN)
    sensors: list[SensorInfo]
    stamp: float


class WorldCommand(Message):
    """``{prefix}/world/obstacles`` (simulation only): add, remove or list obstacles at run time."""

    op: Literal["add", "remove"]
    id: str = Field(min_length=1, max_length=128)
    shape: Shape | None = None

    @model_validator(mode="after")
    def _shape_for_add(self) -> "WorldCommand":
        if self.op == "add" and self.shape is None:
            raise ValueError("'add' needs a 'shape'")
        if self.op == "remove" and self.shape is not None:
            raise ValueError("'remove' takes no 'shape'")
        return self


class WorldEvent(Message):
    """``{prefix}/world/events/{node_id}``: an obstacle appeared or disappeared in a node's world."""

    node_id: str = Field(pattern=NODE_ID_PATTERN)
    obstacle_id: str
    op: Literal["appeared", "disappeared", "added", "removed"]
    scenario_t: float
    stamp: float


class WorldState(Message):
    """Reply of ``{prefix}/world/state/{node_id}``: the obstacles active in that node's world."""

    node_id: str = Field(pattern=NODE_ID_PATTERN)
    scenario_t: float
    obstacles: list[dict]


class AreaInfo(Message):
    """The mapped floor, so a client can turn a cell id into metres (docs/PROTOCOL.md §1):
    cells are numbered 1..``n_cells`` row by row from the top-left corner, ``cells_x`` per row;
    the fine raster has ``raster_shape`` = ``[rows, cols]`` points, row 0 at the top."""

    width_m: float
    height_m: float
    cell_m: float
    resolution_m: float
    cells_x: int
    cells_y: int
    n_cells: int
    raster_shape: list[int] = Field(min_length=2, max_length=2)

    @classmethod
    def of(cls, area: AreaConfig) -> "AreaInfo":
        cx, cy = round(area.width_m / area.cell_m), round(area.height_m / area.cell_m)
        per_cell = round(area.cell_m / area.resolution_m)
        return cls(width_m=area.width_m, height_m=area.height_m, cell_m=area.cell_m,
                   resolution_m=area.resolution_m, cells_x=cx, cells_y=cy, n_cells=cx * cy,
                   raster_shape=[cy * per_cell, cx * per_cell])


class RobotPhase(StrEnum):
    """Where a robot is in its lifecycle, as the CCD sees it (``FleetRobot.phase``)."""

    JOINED = "joined"  # known (joined, or heard), no goal: a parked obstacle for the others
    MOVING = "moving"  # has a goal and a plan to it
    WAITING = "waiting"  # has a goal, holds (or drives to a hold point) while another robot passes
    YIELDING = "yielding"  # leaves another robot's way (a retreat plan)
    ARRIVED = "arrived"  # at its goal: a parked obstacle for the others
    NO_PATH = "no_path"  # has a goal, no way to it now (a parked obstacle)


class FleetRobot(Message):
    """One robot as the CCD knows it (``FleetState``, ``CcdStatus.fleet``)."""

    id: str = Field(pattern=NODE_ID_PATTERN)
    radius_m: float
    phase: RobotPhase
    x: float | None = None
    y: float | None = None
    goal: tuple[float, float] | None = None
    max_speed_mps: float | None = None
    plan_id: int | None = None
    blocked_by: list[str] = Field(default_factory=list)


class FleetState(Message):
    """``{prefix}/ccd/fleet``, CCD -> sensor nodes, robots, viewers: every robot the CCD
    plans for, with its accepted footprint (published every ``fleet.publish_interval_s`` and
    at once when a robot joins or leaves). Sensor nodes simulate each robot with this radius,
    robot clients keep clear of these discs."""

    robots: list[FleetRobot]
    stamp: float
    ccd_epoch: str | None = Field(None, pattern=NODE_ID_PATTERN)


class CcdStatus(Message):
    """Reply of ``{prefix}/ccd/status``.

    Accounting: ``readings_received = readings_applied + readings_filtered + readings_rejected
    + readings_dropped``; ``readings_pending`` are queued in the CCD at the moment of the query
    and not counted in any of those yet. ``readings_filtered`` are readings whose echo
    a known robot's footprint explains: not applied, the sensor's earlier evidence is held
    (a robot must not block itself).
    ``readings_lost`` never arrived: they are inferred from gaps in per-sensor sequence numbers.
    A tiled CCD (``run --tiles``) lists its workers in ``tiles`` and sums their counters here;
    a reading of a sensor whose cone crosses a tile border reaches, and is counted by, each
    tile it concerns.
    ``messages_malformed`` counts JSON messages that failed validation, by key class
    (``sensors``, ``pose``, ``goal``, ...); ``messages_refused`` well-formed ones the CCD would
    not take, by ``class:reason`` (e.g. ``sensors:no_token``, ``goal:radius_too_large``);
    ``task_restarts`` how often each supervised long-running task died and was restarted.
    ``area`` gives the floor's size, cell size and raster resolution; ``fleet`` the robots
    the CCD plans for (as in ``{prefix}/ccd/fleet``).
    """

    map_version: int
    nodes_alive: int
    sensors_alive: int
    sensors_known: int
    readings_received: int
    readings_applied: int
    readings_filtered: int
    readings_rejected: int
    readings_dropped: int
    readings_lost: int
    readings_pending: int
    batches_malformed: int
    uptime_s: float
    robots: list[str] = Field(default_factory=list)
    rejected_reasons: dict[str, int] = Field(default_factory=dict)
    tiles: list[TileSummary] = Field(default_factory=list)
    messages_malformed: dict[str, int] = Field(default_factory=dict)
    messages_refused: dict[str, int] = Field(default_factory=dict)
    task_restarts: dict[str, int] = Field(default_factory=dict)
    area: AreaInfo | None = None
    fleet: list[FleetRobot] = Field(default_factory=list)


class TileInfo(Message):
    """One tile of a tiled CCD: ``region`` is ``[row0, row1, col0, col1]`` of the global raster."""

    id: str = Field(pattern=NODE_ID_PATTERN)
    region: list[int] = Field(min_length=4, max_length=4)


class Tiling(Message):
    """``{prefix}/ccd/tiling`` (published at CCD start, and queryable): where nodes publish.

    With no ``tiles`` (a single-process CCD) nodes publish on ``{prefix}/readings/{node_id}``.
    Otherwise each sensor's readings go to every tile its cone's bounding box meets, on
    ``{prefix}/tiles/{tile_id}/readings/{node_id}``; ``raster_shape`` lets a node check that it
    runs the CCD's scenario. ``ccd_epoch`` names the sending CCD's start: nodes follow a tiling
    only while ``{prefix}/ccd/alive/{ccd_epoch}`` is a live token (docs/PROTOCOL.md §9).
    """

    spec: str
    raster_shape: list[int] = Field(min_length=2, max_length=2)
    tiles: list[TileInfo] = Field(default_factory=list)
    stamp: float
    ccd_epoch: str | None = Field(None, pattern=NODE_ID_PATTERN)


class RobotDiscs(Message):
    """``{prefix}/ccd/robot_discs``, tiled CCD coordinator -> its workers: the robots the map's
    echo filter must know, ``[x, y, radius]`` in metres. ``motions``, one per disc, is
    ``[vx, vy, pose_stamp]``: the robot's velocity (m/s) at its newest pose and that pose's
    stamp. The filter carries the disc to each reading's time (``wsn_common.robot_motion``).
    Without it the discs stand still."""

    discs: list[tuple[float, float, float]]
    motions: list[tuple[float, float, float]] | None = None
    stamp: float

    @model_validator(mode="after")
    def _one_motion_a_disc(self) -> "RobotDiscs":
        if self.motions is not None and len(self.motions) != len(self.discs):
            raise ValueError(f"{len(self.motions)} motions for {len(self.discs)} discs")
        return self

    @classmethod
    def of(cls, discs: np.ndarray, stamp: float) -> "RobotDiscs":
        """From ``(m, 3)`` or ``(m, 6)`` rows ``(x, y, radius[, vx, vy, pose_stamp])``."""
        d = np.asarray(discs, dtype=np.float64)
        moving = d.ndim == 2 and d.shape[1] == 6
        d = d.reshape(-1, 6 if moving else 3)
        return cls(discs=[(float(x), float(y), float(r)) for x, y, r in d[:, :3]],
                   motions=[(float(a), float(b), float(c)) for a, b, c in d[:, 3:]] if moving else None,
                   stamp=stamp)

    def rows(self) -> np.ndarray:
        """``(m, 6)`` rows ``(x, y, radius, vx, vy, pose_stamp)`` (standing discs: zero velocity)."""
        d = np.asarray(self.discs, dtype=np.float64).reshape(-1, 3)
        if self.motions is None:
            return as_moving_discs(d)
        return np.hstack([d, np.asarray(self.motions, dtype=np.float64).reshape(-1, 3)])


class TileSummary(Message):
    """One tile worker's accounting inside a tiled CCD's ``CcdStatus``."""

    id: str
    alive: bool
    map_version: int
    readings_received: int
    readings_applied: int
    readings_filtered: int
    readings_rejected: int
    readings_dropped: int
    readings_lost: int
    readings_pending: int


class MapUpdate(Message):
    """``{prefix}/ccd/map/updates``: what changed in the safe set since the previous update.

    The sender keeps the 8-bit safe raster ``round(S * 255)`` it last described. Each update
    carries only the blocks whose 8-bit levels differ from it (``rects``, half-open
    ``[row0, row1, col0, col1]``, row 0 = top), so a 2000 x 2000 raster costs what changed, not
    its bounding box. ``region`` is the bounding rectangle of ``rects``. ``safe_u8_b64`` is the
    base64 of the rects' uint8 levels, rect after rect, each row-major, zlib-compressed when
    ``encoding`` is ``"u8+zlib"``; no rects (``region`` ``[0, 0, 0, 0]``) when the map changed
    but no level did, so viewers still learn the version. ``base_version`` is the ``map_version`` of the update (or of
    the sender's first reference) these differences apply on top of: a viewer at exactly that
    version, or later, is exact after applying; one behind it missed an update and fetches the
    ``ccd/map`` snapshot (docs/PROTOCOL.md §6). Without ``rects`` the whole ``region`` is sent
    (the first protocol's form) and without ``base_version`` nothing is known of the base.
    """

    map_version: int
    region: list[int] = Field(min_length=4, max_length=4)
    shape: list[int] = Field(min_length=2, max_length=2)
    resolution_m: float
    safe_u8_b64: str
    stamp: float
    base_version: int | None = Field(None, ge=0)
    rects: list[list[int]] = Field(default_factory=list)
    encoding: Literal["u8", "u8+zlib"] = "u8"

    @classmethod
    def of_patches(cls, *, map_version: int, base_version: int | None, shape, resolution_m: float,
                   patches: list[tuple[list[int], np.ndarray]], stamp: float,
                   compress: bool = True) -> "MapUpdate":
        """An update from ``(rect, uint8 levels of that rect)`` pairs; none = the map changed
        but no 8-bit level did (``region`` ``[0, 0, 0, 0]``: it only moves the version on)."""
        rects = [[int(v) for v in rect] for rect, _ in patches]
        for rect, levels in patches:
            r0, r1, c0, c1 = rect
            if np.shape(levels) != (r1 - r0, c1 - c0):
                raise ConfigError(f"levels of shape {np.shape(levels)} do not fit rect {rect}")
        raw = b"".join(np.ascontiguousarray(lv, dtype=np.uint8).tobytes() for _, lv in patches)
        data = zlib.compress(raw, 1) if compress else raw
        region = ([min(r[0] for r in rects), max(r[1] for r in rects),
                   min(r[2] for r in rects), max(r[3] for r in rects)] if rects else [0, 0, 0, 0])
        return cls(map_version=int(map_version), base_version=base_version, region=region,
                   shape=[int(v) for v in shape], resolution_m=float(resolution_m),
                   rects=rects, encoding="u8+zlib" if compress else "u8",
                   safe_u8_b64=base64.b64encode(data).decode("ascii"), stamp=float(stamp))

    def patches(self) -> list[tuple[list[int], np.ndarray]]:
        """The ``(rect, uint8 levels)`` pairs; ``MessageError`` when they do not fit ``shape``."""
        rects = self.rects or ([self.region] if self.region != [0, 0, 0, 0] else [])
        rows, cols = self.shape
        try:
            data = base64.b64decode(self.safe_u8_b64, validate=True)
            if self.encoding == "u8+zlib":
                data = zlib.decompress(data)
        except (ValueError, zlib.error) as err:
            raise MessageError(f"MapUpdate: safe_u8_b64 does not decode: {err}") from None
        out, pos = [], 0
        for rect in rects:
            if len(rect) != 4:
                raise MessageError(f"MapUpdate: rect {rect} is not [row0, row1, col0, col1]")
            r0, r1, c0, c1 = rect
            if not (0 <= r0 <= r1 <= rows and 0 <= c0 <= c1 <= cols):
                raise MessageError(f"MapUpdate: rect {rect} is outside the raster {self.shape}")
            n = (r1 - r0) * (c1 - c0)
            if pos + n > len(data):
                raise MessageError("MapUpdate: fewer levels than the rects need")
            out.append((list(rect), np.frombuffer(data, np.uint8, n, pos).reshape(r1 - r0, c1 - c0)))
            pos += n
        if pos != len(data):
            raise MessageError(f"MapUpdate: {len(data) - pos} levels more than the rects need")
        return out


class Pose(Message):
    """``{prefix}/robots/{robot_id}/pose``, robot -> CCD (world frame, metres, radians, seconds)."""

    x: float
    y: float
    theta: float = 0.0
    stamp: float


class RobotDescription(Message):
    """``{prefix}/robots/{robot_id}/join``, robot -> CCD and sensor nodes: who is joining.

    ``radius_m``: the footprint (a disc) the CCD plans for, the echo filter explains, the
    simulator simulates and the other robots keep clear of; the CCD refuses one above
    ``ccd.max_robot_radius_m`` (a ``no_path`` whose ``detail`` says so). ``max_speed_mps``:
    the speed the CCD schedules the robot at (default ``robot.max_speed_mps``)."""

    radius_m: float = Field(gt=0, le=10)
    max_speed_mps: float | None = Field(None, gt=0, le=20)


class RobotLeave(Message):
    """``{prefix}/robots/{robot_id}/leave``, robot -> CCD and sensor nodes: the robot leaves
    (its goal is cancelled, its disc leaves the plans and the simulated world)."""

    reason: str | None = Field(None, max_length=200)


class GoalCancel(Message):
    """``{prefix}/robots/{robot_id}/cancel``, robot or operator -> CCD: drop the current goal;
    the robot stays known (a parked obstacle) and gets a ``cancelled`` plan (stop)."""

    reason: str | None = Field(None, max_length=200)


class Goal(Message):
    """``{prefix}/robots/{robot_id}/goal``, robot or operator -> CCD: a point or a cell ID."""

    x: float | None = None
    y: float | None = None
    cell: int | None = Field(None, ge=1)
    radius_m: float | None = Field(None, gt=0, le=10)

    @model_validator(mode="after")
    def _point_or_cell(self) -> "Goal":
        has_xy = self.x is not None and self.y is not None
        if has_xy == (self.cell is not None):
            raise ValueError("give either both 'x' and 'y', or 'cell'")
        if (self.x is None) != (self.y is None):
            raise ValueError("'x' and 'y' go together")
        return self


class PlanReason(StrEnum):
    """Why a plan message was sent (``PathMsg.reason``); docs/PROTOCOL.md explains each."""

    NEW_GOAL = "new_goal"  # the first plan for a new goal
    MAP_CHANGED = "map_changed"  # the current plan was blocked (or touched) by a map change
    CHEAPER_PATH = "cheaper_path"  # a path cheaper by planner.cheaper_fraction was found
    REFRESH = "refresh"  # the same plan again, so it does not go stale
    NO_PATH = "no_path"  # no plan: stop and wait for a newer one (``detail`` says why)
    WAIT = "wait"  # drive to the last waypoint (a hold point) and stop: another robot passes first
    YIELD = "yield"  # leave another robot's way: drive to the last waypoint (a retreat point)
    CANCELLED = "cancelled"  # the goal was cancelled: stop (empty waypoints)
    LOCAL_REPLAN = "local_replan"  # a --local-only robot's own plan (never sent by the CCD)


class NoPathDetail(StrEnum):
    """Why there is no path (``PathMsg.detail`` of a ``no_path`` plan)."""

    OUTSIDE = "outside"  # the start or the goal is off the map
    START_LETHAL = "start_lethal"  # the robot's footprint at its start touches unsafe points
    GOAL_LETHAL = "goal_lethal"  # the footprint at the goal touches unsafe points
    UNREACHABLE = "unreachable"  # both ends are free but no safe path joins them
    NO_PLAN = "no plan"  # the CCD has no plan yet (no pose or no map)
    BAD_GOAL = "bad_goal"  # the goal message was malformed (the CCD answers it, see PROTOCOL §7)


class PathMsg(Message):
    """``{prefix}/robots/{robot_id}/path``, CCD -> robot.

    ``reason`` is a ``PlanReason``. An empty ``waypoints`` list comes with ``reason = "no_path"``
    and a ``detail`` from ``NoPathDetail`` (or ``"cancelled"``). ``final`` is False when the last
    waypoint is not the goal but a hold or retreat point (``wait``, ``yield``): stop there and
    wait for the next plan, which comes without asking. ``ccd_epoch`` is the sending CCD's per-start random
    id (its token ``{prefix}/ccd/alive/{ccd_epoch}``); ``plan_id`` increases within an epoch
    only. Robots take plans only from the live CCD they follow (docs/PROTOCOL.md §7).
    """

    plan_id: int = Field(ge=0)
    map_version: int = Field(ge=0)
    waypoints: list[tuple[float, float]]
    cost: float
    reason: PlanReason
    stamp: float
    detail: str | None = None
    ccd_epoch: str | None = Field(None, pattern=NODE_ID_PATTERN)
    final: bool = True


JSON_MESSAGES: dict[str, type[Message]] = {
    "SensorAnnouncement": SensorAnnouncement,
    "WorldCommand": WorldCommand,
    "WorldEvent": WorldEvent,
    "WorldState": WorldState,
    "CcdStatus": CcdStatus,
    "MapUpdate": MapUpdate,
    "Tiling": Tiling,
    "RobotDiscs": RobotDiscs,
    "Pose": Pose,
    "Goal": Goal,
    "RobotDescription": RobotDescription,
    "RobotLeave": RobotLeave,
    "GoalCancel": GoalCancel,
    "FleetState": FleetState,
    "PathMsg": PathMsg,
}


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every JSON message, by model name."""
    return {name: model.model_json_schema() for name, model in JSON_MESSAGES.items()}


def write_schemas(folder: str | Path) -> list[Path]:
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, schema in json_schemas().items():
        p = out / f"{name}.schema.json"
        p.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        written.append(p)
    return written


if __name__ == "__main__":  # python -m wsn_common.protocol --write-schemas docs/schemas
    if len(sys.argv) == 3 and sys.argv[1] == "--write-schemas":
        for p in write_schemas(sys.argv[2]):
            print(p)
    else:
        print("usage: python -m wsn_common.protocol --write-schemas FOLDER", file=sys.stderr)
        sys.exit(2)
