"""The viewer's picture of a deployment, sans-IO: protocol samples in, what changed out.

Every output of the viewer (the Foxglove bridge, the MCAP recorder, the web page) draws from one
``ViewerState``; the shell feeds it what the bus delivers (``on_message``, ``on_liveliness``)
and the snapshot replies it asks for (``apply_snapshot``) and learns from the returned names
what to redraw. No zenoh, no asyncio, no threads: tests drive it with plain bytes.

Map layers are float32 rasters with row 0 at the top, exactly as in ``ccd/map``. ``ccd/map``
snapshots carry every layer; ``ccd/map/updates`` carry only S, combined by ``map_version``
(docs/PROTOCOL.md §6): an update applies when its ``base_version`` is at most the state's
version, an older one is ignored, and one whose base is newer means an update was missed, so
``needs_snapshot`` turns on until a snapshot (plus the updates buffered since) covers the gap.
"""

from __future__ import annotations

import io
import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ccd_server.viewer.keyclass import classify
from wsn_common.errors import MessageError
from wsn_common.protocol import (
    CcdStatus, Goal, MapUpdate, PathMsg, Pose, SensorAnnouncement, WorldEvent, WorldState,
)

log = logging.getLogger("ccd_server.viewer")

LAYERS = ("S", "U", "E", "O", "A", "I")  # the fuzzy sets a viewer shows, in this order
TRUTH = "truth"  # ground truth (simulation), float32 0/1 when the snapshot has it
CHANGES = ("map", "robots", "plans", "sensors", "obstacles", "status")


@dataclass
class GridInfo:
    """The fine raster: ``shape`` (rows, cols), spacing, and the area it covers (metres)."""

    shape: tuple[int, int]
    resolution_m: float

    @property
    def width_m(self) -> float:
        return self.shape[1] * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.shape[0] * self.resolution_m


@dataclass
class RobotView:
    x: float
    y: float
    theta: float
    radius_m: float
    stamp: float
    last_seen_s: float


@dataclass
class PlanView:
    plan_id: int
    reason: str
    waypoints: list[tuple[float, float]]
    map_version: int
    stamp: float
    detail: str | None = None


@dataclass
class SensorView:
    """One node's sensors: ids and positions (metres) as announced, and whether it lives."""

    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    alive: bool
    stamp: float


@dataclass
class ViewerCounters:
    messages: int = 0
    malformed: int = 0
    readings_batches: int = 0
    updates_applied: int = 0
    updates_ignored: int = 0
    updates_missed: int = 0  # updates whose base was newer than the state (a gap)
    snapshots: int = 0


@dataclass
class ViewerState:
    """The deployment as the viewer knows it. ``default_radius_m`` is the footprint of a robot
    that never sent ``radius_m`` in a goal (the snapshot's ``robot_radius_m`` replaces it)."""

    prefix: str = "wsn"
    default_radius_m: float = 0.08
    update_buffer: int = 64
    grid: GridInfo | None = None
    map_version: int | None = None
    layers: dict[str, np.ndarray] = field(default_factory=dict)
    layers_version: int | None = None  # the snapshot version of the layers other than S
    needs_snapshot: bool = True
    robots: dict[str, RobotView] = field(default_factory=dict)
    plans: dict[str, PlanView] = field(default_factory=dict)
    sensors: dict[str, SensorView] = field(default_factory=dict)
    obstacles: dict[str, dict] = field(default_factory=dict)
    status: dict | None = None
    status_s: float | None = None
    needs_world_state: bool = True
    counters: ViewerCounters = field(default_factory=ViewerCounters)
    occupancy_grid: np.ndarray | None = None  # int8, ROS layout (row 0 = bottom), from snapshots
    last_update_stamp: float | None = None  # the CCD's stamp of the last update applied (lag)
    _radius: dict[str, float] = field(default_factory=dict)
    _node_obstacles: dict[str, dict[str, dict]] = field(default_factory=dict)
    _recent: deque = field(default_factory=deque)

    # ---------------------------------------------------------------------------------------
    # input
    # ---------------------------------------------------------------------------------------

    def on_message(self, key: str, payload: bytes, now_s: float) -> set[str]:
        """One sample (or query reply) on ``key``; returns the names in ``CHANGES`` it changed.
        A malformed payload is counted and logged, and changes nothing."""
        found = classify(self.prefix, key)
        if found is None:
            return set()
        kind, ident = found
        self.counters.messages += 1
        try:
            return self._dispatch(kind.name, ident, payload, now_s)
        except MessageError as err:
            self.counters.malformed += 1
            log.debug("dropped %s: %s", key, err)
            return set()

    def on_liveliness(self, key: str, alive: bool, now_s: float) -> set[str]:
        """A node's liveliness token ``{p}/nodes/{id}`` appeared (``alive``) or went away."""
        found = classify(self.prefix, key)
        if found is None or found[0].name != "node":
            return set()
        node = found[1]
        view = self.sensors.get(node)
        if view is None:
            if not alive:
                return set()
            self.sensors[node] = SensorView(np.zeros(0, np.int64), np.zeros(0), np.zeros(0), True, now_s)
            return {"sensors"}
        if view.alive == alive:
            return set()
        view.alive = alive
        return {"sensors"}

    def apply_snapshot(self, npz_bytes: bytes) -> set[str]:
        """A ``ccd/map`` reply: every layer replaced, then the buffered updates newer than it
        re-applied. ``needs_snapshot`` stays on only if they do not join up with it."""
        try:
            with np.load(io.BytesIO(bytes(npz_bytes)), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as err:  # a zip or npy error: the reply is not a map file
            self.counters.malformed += 1
            log.warning("ccd/map reply is not a map file: %s", err)
            return set()
        if "S" not in arrays or np.ndim(arrays["S"]) != 2 or "resolution_m" not in arrays:
            self.counters.malformed += 1
            return set()
        shape = (int(arrays["S"].shape[0]), int(arrays["S"].shape[1]))
        self.grid = GridInfo(shape, float(arrays["resolution_m"]))
        self.layers = {n: np.asarray(arrays[n], dtype=np.float32) for n in LAYERS
                       if n in arrays and arrays[n].shape == shape}
        if TRUTH in arrays and arrays[TRUTH].shape == shape:
            self.layers[TRUTH] = np.asarray(arrays[TRUTH], dtype=np.float32)
        occ = arrays.get("occupancy_grid")
        self.occupancy_grid = (np.asarray(occ, dtype=np.int8) if occ is not None and occ.shape == shape
                               else None)
        if "robot_radius_m" in arrays:
            self.default_radius_m = float(arrays["robot_radius_m"])
        version = int(arrays["map_version"]) if "map_version" in arrays else 0
        self.map_version = self.layers_version = version
        self.counters.snapshots += 1
        joined = True
        for upd in sorted(self._recent, key=lambda u: u.map_version):
            if upd.map_version <= self.map_version:
                continue
            joined = joined and (upd.base_version is None or upd.base_version <= self.map_version)
            self._apply_update(upd)
        self.needs_snapshot = not joined
        return {"map"}

    def prune_robots(self, now_s: float, max_age_s: float) -> set[str]:
        """Forget robots (and their plans) not heard of for ``max_age_s``: a robot that left."""
        gone = [rid for rid, r in self.robots.items() if now_s - r.last_seen_s > max_age_s]
        for rid in gone:
            del self.robots[rid]
            self.plans.pop(rid, None)
        return {"robots", "plans"} if gone else set()

    # ---------------------------------------------------------------------------------------
    # what the outputs read
    # ---------------------------------------------------------------------------------------

    def layer(self, name: str) -> np.ndarray | None:
        return self.layers.get(name)

    def robot_radius_m(self, robot_id: str) -> float:
        return self._radius.get(robot_id, self.default_radius_m)

    def status_map_version(self) -> int | None:
        """The CCD's own map version in its last status (a viewer's lag is this minus ours)."""
        return None if self.status is None else int(self.status.get("map_version", 0))

    # ---------------------------------------------------------------------------------------

    def _dispatch(self, kind: str, ident: str, payload: bytes, now_s: float) -> set[str]:
        if kind in ("readings", "tile_readings"):
            self.counters.readings_batches += 1
            return set()
        if kind == "map":
            return self.apply_snapshot(payload)
        if kind == "map_update":
            return self._on_update(MapUpdate.from_bytes(payload))
        if kind == "status":
            st = CcdStatus.from_bytes(payload)
            self.status, self.status_s = st.model_dump(mode="json"), now_s
            return {"status"}
        if kind == "pose":
            return self._on_pose(ident, Pose.from_bytes(payload), now_s)
        if kind == "goal":
            goal = Goal.from_bytes(payload)
            if goal.radius_m is not None:
                self._radius[ident] = goal.radius_m
                if ident in self.robots:
                    self.robots[ident].radius_m = goal.radius_m
                    return {"robots"}
            return set()
        if kind == "path":
            p = PathMsg.from_bytes(payload)
            old = self.plans.get(ident)
            if old is not None and p.plan_id < old.plan_id:
                return set()  # late
            self.plans[ident] = PlanView(p.plan_id, str(p.reason), [tuple(w) for w in p.waypoints],
                                         p.map_version, p.stamp, p.detail)
            return {"plans"} if old is None or old.plan_id != p.plan_id else set()
        if kind == "sensors":
            return self._on_announcement(SensorAnnouncement.from_bytes(payload), now_s)
        if kind == "world_state":
            ws = WorldState.from_bytes(payload)
            self._node_obstacles[ws.node_id] = {str(o.get("id")): o.get("shape", {})
                                                for o in ws.obstacles if isinstance(o, dict)}
            self.needs_world_state = False
            return self._merge_obstacles()
        if kind == "world_event":
            ev = WorldEvent.from_bytes(payload)
            self.needs_world_state = True  # an event names no shape: ask the nodes
            if ev.op in ("removed", "disappeared"):
                for obs in self._node_obstacles.values():
                    obs.pop(ev.obstacle_id, None)
                return self._merge_obstacles()
            return set()
        return set()

    def _on_update(self, upd: MapUpdate) -> set[str]:
        shape = (int(upd.shape[0]), int(upd.shape[1]))
        if self.grid is not None and self.grid.shape != shape:
            self.counters.malformed += 1
            return set()
        upd.patches()  # validate before keeping it
        self._recent.append(upd)
        while len(self._recent) > self.update_buffer:
            self._recent.popleft()
        if self.map_version is None or self.grid is None:
            self.needs_snapshot = True
            return set()
        if upd.map_version <= self.map_version:
            self.counters.updates_ignored += 1
            return set()
        if upd.base_version is not None and upd.base_version > self.map_version:
            self.counters.updates_missed += 1
            self.needs_snapshot = True  # shown anyway; the snapshot repairs what was missed
        self._apply_update(upd)
        return {"map"}

    def _apply_update(self, upd: MapUpdate) -> None:
        S = self.layers.get("S")
        if S is None:
            shape = self.grid.shape if self.grid is not None else (int(upd.shape[0]), int(upd.shape[1]))
            S = self.layers["S"] = np.zeros(shape, np.float32)
        for (r0, r1, c0, c1), levels in upd.patches():
            S[r0:r1, c0:c1] = levels.astype(np.float32) * np.float32(1.0 / 255.0)
        self.map_version = upd.map_version
        self.last_update_stamp = upd.stamp
        self.counters.updates_applied += 1

    def _on_pose(self, robot: str, pose: Pose, now_s: float) -> set[str]:
        self.robots[robot] = RobotView(pose.x, pose.y, pose.theta, self.robot_radius_m(robot),
                                       pose.stamp, now_s)
        return {"robots"}

    def _on_announcement(self, ann: SensorAnnouncement, now_s: float) -> set[str]:
        old = self.sensors.get(ann.node_id)
        self.sensors[ann.node_id] = SensorView(
            np.array([s.id for s in ann.sensors], dtype=np.int64),
            np.array([s.x_m for s in ann.sensors], dtype=np.float64),
            np.array([s.y_m for s in ann.sensors], dtype=np.float64),
            True if old is None else old.alive, ann.stamp)
        return {"sensors"}

    def _merge_obstacles(self) -> set[str]:
        merged: dict[str, dict] = {}
        for node in sorted(self._node_obstacles):
            merged.update(self._node_obstacles[node])
        if merged == self.obstacles:
            return set()
        self.obstacles = merged
        return {"obstacles"}


__all__ = ["CHANGES", "LAYERS", "TRUTH", "GridInfo", "PlanView", "RobotView", "SensorView",
           "ViewerCounters", "ViewerState"]
