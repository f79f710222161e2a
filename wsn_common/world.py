"""The simulated world: obstacles that come and go, robots as discs, ground truth.

Theory of operation
-------------------
The world is a pure state machine driven by the caller's clock (scenario seconds); it never
reads wall-clock time and has no randomness, so the same calls give the same world.

An obstacle is *active* when:

- it came from a run-time ``add`` (active until ``remove``d or replaced), or
- it came from the config with ``appear_when_robot_in_cell`` and has been triggered, and
  ``t < disappear_s`` (when given), or
- it came from the config with a time window and ``appear_s <= t < disappear_s``
  (``appear_s`` defaults to 0, ``disappear_s`` to forever).

``t`` is the time of the last :meth:`World.advance` (0 before the first). Triggers are evaluated
by :meth:`World.set_robot` (the cell of the disc's centre) and by
:meth:`World.observe_robot_cell` (a cell reported by other means); once triggered an obstacle
stays triggered. ``remove`` of a config obstacle removes it for good.

Every change of the active set is reported exactly once, as a :class:`WorldEvent` in the list
returned by the next :meth:`World.advance` (commands and triggers take effect at once, their
events queue until then), so replaying the events rebuilds the active set: ``added`` also
stands for a replacement, and removing an obstacle that is not active emits nothing. Timed and
triggered changes of one call come in obstacle order (config order, then adds; a replaced
obstacle moves to the end).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from wsn_common.config import CircleShape, WorldConfig
from wsn_common.geometry import Grid
from wsn_common.shapes import parse_shape, rasterize_shapes, shape_outline

from wsn_common.cone_geometry import WorldGeometry

EventOp = Literal["appeared", "disappeared", "added", "removed"]


@dataclass(frozen=True)
class WorldEvent:
    """One change of the active world: obstacle id, what happened, scenario time (s)."""

    obstacle_id: str
    op: EventOp
    t: float


@dataclass
class _Obstacle:
    id: str
    shape: Any  # RectShape | CircleShape | PolygonShape
    appear_s: float | None = None
    disappear_s: float | None = None
    trigger_cell: int | None = None
    triggered: bool = False
    from_command: bool = False

    def active_at(self, t: float) -> bool:
        if self.from_command:
            return True
        if self.disappear_s is not None and t >= self.disappear_s:
            return False
        if self.trigger_cell is not None:
            return self.triggered
        return t >= (self.appear_s or 0.0)


class World:
    """Obstacles (config + run-time commands) and robot discs, at scenario time ``t``.

    Parameters
    ----------
    config : WorldConfig
        The scenario's obstacles.
    grid : Grid
        The area (for trigger cells and the default raster).
    """

    def __init__(self, config: WorldConfig, grid: Grid) -> None:
        self.grid = grid
        self.t = 0.0
        self._obstacles: dict[str, _Obstacle] = {}
        for ob in config.obstacles:
            self._obstacles[ob.id] = _Obstacle(ob.id, ob.shape, ob.appear_s, ob.disappear_s,
                                               ob.appear_when_robot_in_cell)
        self._robots: dict[str, tuple[float, float, float]] = {}
        self._active: set[str] = {o.id for o in self._obstacles.values() if o.active_at(self.t)}
        self._pending: list[WorldEvent] = []
        self._static_cache: tuple[list[np.ndarray], np.ndarray] | None = None

    # ---- time and triggers ------------------------------------------------------------------
    def advance(self, t: float) -> list[WorldEvent]:
        """Move to scenario time ``t`` (s); return every event since the last call."""
        self.t = float(t)
        self._refresh()
        events, self._pending = self._pending, []
        return events

    def observe_robot_cell(self, robot_id: str, cell: int) -> list[str]:
        """A robot is in ``cell``: trigger obstacles waiting for it; returns their ids."""
        fired = []
        for ob in self._obstacles.values():
            if ob.trigger_cell == cell and not ob.triggered:
                ob.triggered = True
                fired.append(ob.id)
        if fired:
            self._refresh()
        return fired

    def _refresh(self) -> None:
        now = {o.id for o in self._obstacles.values() if o.active_at(self.t)}
        for oid in self._obstacles:  # obstacle order keeps events deterministic
            if oid in now and oid not in self._active:
                self._pending.append(WorldEvent(oid, "appeared", self.t))
            elif oid in self._active and oid not in now:
                self._pending.append(WorldEvent(oid, "disappeared", self.t))
        if now != self._active:
            self._static_cache = None
        self._active = now

    # ---- commands ---------------------------------------------------------------------------
    def add(self, obstacle_id: str, shape) -> bool:
        """Add (or replace) an obstacle, active at once until removed. True if it replaced one.

        ``shape`` is a shape model or its config dict (``{"type": "rect", "min": [x, y],
        "max": [x, y]}``); a malformed one raises ``pydantic.ValidationError`` and changes nothing.
        """
        parsed = parse_shape(shape)
        replaced = obstacle_id in self._obstacles
        self._obstacles.pop(obstacle_id, None)
        self._active.discard(obstacle_id)
        self._obstacles[obstacle_id] = _Obstacle(obstacle_id, parsed, from_command=True)
        self._active.add(obstacle_id)
        self._pending.append(WorldEvent(obstacle_id, "added", self.t))
        self._static_cache = None
        return replaced

    def remove(self, obstacle_id: str) -> bool:
        """Remove an obstacle for good (config or added); False if the id is unknown."""
        if self._obstacles.pop(obstacle_id, None) is None:
            return False
        if obstacle_id in self._active:  # an obstacle not yet shown just never appears
            self._active.discard(obstacle_id)
            self._pending.append(WorldEvent(obstacle_id, "removed", self.t))
            self._static_cache = None
        return True

    # ---- robots -----------------------------------------------------------------------------
    def set_robot(self, robot_id: str, x: float, y: float, radius: float) -> list[str]:
        """Place robot ``robot_id`` as a disc; evaluates cell triggers, returns fired ids."""
        self._robots[robot_id] = (float(x), float(y), float(radius))
        if not self.grid.contains(x, y):
            return []
        return self.observe_robot_cell(robot_id, int(self.grid.cell_at(x, y)))

    def remove_robot(self, robot_id: str) -> bool:
        return self._robots.pop(robot_id, None) is not None

    @property
    def robots(self) -> dict[str, tuple[float, float, float]]:
        """Robot discs ``{id: (x, y, radius)}`` (a copy), metres."""
        return dict(self._robots)

    # ---- views ------------------------------------------------------------------------------
    @property
    def active_ids(self) -> list[str]:
        """Ids of the active obstacles, in obstacle order."""
        return [oid for oid in self._obstacles if oid in self._active]

    def _static(self) -> tuple[list[np.ndarray], np.ndarray]:
        if self._static_cache is None:
            polys, circles = [], []
            for oid in self.active_ids:
                shape = self._obstacles[oid].shape
                if isinstance(shape, CircleShape):
                    circles.append((shape.center[0], shape.center[1], shape.radius))
                else:
                    polys.append(shape_outline(shape))
            self._static_cache = (polys, np.asarray(circles, dtype=np.float64).reshape(-1, 3))
        return self._static_cache

    def geometry(self, include_robots: bool = True, exclude_robot: str | None = None,
                 robots: dict[str, tuple[float, float, float]] | None = None) -> WorldGeometry:
        """What a sonar can hit now: active obstacles, plus robot discs unless excluded.
        ``robots``: the discs ``{id: (x, y, radius)}`` to use instead of the placed ones (a
        node's robots driven on between their poses)."""
        polys, circles = self._static()
        if include_robots:
            placed = self._robots if robots is None else robots
            discs = [v for rid, v in placed.items() if rid != exclude_robot]
            if discs:
                circles = np.vstack([circles, np.asarray(discs, dtype=np.float64)])
        return WorldGeometry.from_primitives(polygons=polys, circles=circles)

    def rasterize(self, grid: Grid | None = None) -> np.ndarray:
        """Ground truth (rows, cols) uint8 of ``grid`` (default the world's): 1 where a point
        centre lies in an active obstacle (robots excluded), row 0 at the top."""
        return rasterize_shapes(self.grid if grid is None else grid,
                                [self._obstacles[oid].shape for oid in self.active_ids])

    def snapshot(self) -> list[dict]:
        """Active obstacles as ``[{"id": ..., "shape": <config dict>}]``, in obstacle order."""
        return [{"id": oid, "shape": self._obstacles[oid].shape.model_dump(mode="json")}
                for oid in self.active_ids]


__all__ = ["World", "WorldEvent"]
