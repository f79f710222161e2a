"""The family of dynamic layouts of ``ccd-server experiment2``, derived from the paper's scenario.

Every layout keeps ``configs/paper_dynamic.toml``'s floor, sensors and trip (cell 1 -> cell 121,
straight down the first column, 1.5 m) and blocks the direct path with walls that appear while
the robot drives. A layout is a function of a seed (``draw``): the walls' positions jitter, and
so does the moment they appear (a delay after the robot first enters a trigger cell). Walls
appear by the robot's cell, not by the clock, so they appear at the same place of the trip
for every mode, and (as in ``fleet_sim``) never on or too close to the robot: the simulator
postpones one that would (``experiment2.simulate``).

Each instance names its *pocket*: the dead end in front of the blockage that a robot with the
whole map avoids and a robot that sees 0.5 m ahead walks into. Distance driven inside it after
the blockage appeared is a metric.

- ``paper_pocket``: the paper's two walls (a wall across the first columns along the top of
  cell 101 and a side wall up to y ~ 4.4), appearing when the robot enters cell 41.
- ``pocket_inside``: the same pocket appearing later, when the robot enters cell 61: it is
  already inside when the walls appear, and every robot must back out.
- ``door_closing``: a wall across the whole floor at the top of cell 101 with two doors, one on
  the direct path (x 0-0.4 m) and one 0.75 m wide further right; the direct door closes when the
  robot enters cell 41.
- ``late_wall``: a single wall across the direct path (from the left edge, 1.6-2.6 m long, at
  y 3.70-3.80 m, 0.3 m above the goal), appearing when the robot enters cell 61.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsn_common.config import RectShape
from wsn_common.errors import ConfigError

Rect = tuple[float, float, float, float]  # x0, y0, x1, y1 (metres)


@dataclass(frozen=True)
class Appearing:
    """An obstacle that appears ``delay_s`` after the robot first enters ``trigger_cell``."""

    id: str
    rect: Rect
    trigger_cell: int
    delay_s: float

    @property
    def shape(self) -> RectShape:
        return RectShape(min=(self.rect[0], self.rect[1]), max=(self.rect[2], self.rect[3]))


@dataclass(frozen=True)
class LayoutInstance:
    """One seeded draw of a layout."""

    layout: str
    seed: int
    static: tuple[tuple[str, Rect], ...]  # present from the start
    appearing: tuple[Appearing, ...]
    pocket: Rect

    def static_shapes(self) -> list[tuple[str, RectShape]]:
        return [(oid, RectShape(min=(r[0], r[1]), max=(r[2], r[3]))) for oid, r in self.static]


def _paper_pocket(rng: np.random.Generator, seed: int, name: str, trigger: int, delay_max_s: float) -> LayoutInstance:
    dy = float(rng.uniform(-0.03, 0.03))      # the bottom wall's height
    xs = float(rng.uniform(1.3, 1.7))         # the side wall's x (paper: 1.5)
    top = 4.4 + float(rng.uniform(-0.05, 0.05))  # the side wall's top (paper: 4.4)
    delay = float(rng.uniform(0.0, delay_max_s))
    bottom = (0.0, 3.65 + dy, xs + 0.1, 3.75 + dy)
    side = (xs, 3.65 + dy, xs + 0.1, top)
    return LayoutInstance(name, seed, (), (Appearing("wall_bottom", bottom, trigger, delay),
                                           Appearing("wall_side", side, trigger, delay)),
                          pocket=(0.0, 3.75 + dy, xs, top))


DOOR_M = 0.75  # the far door's width: the fuzzy map's dark band around a wall narrows a 0.5 m door shut


def _door_closing(rng: np.random.Generator, seed: int) -> LayoutInstance:
    xb = float(rng.uniform(1.8, 3.0))  # the far door's left post
    delay = float(rng.uniform(0.0, 0.5))
    y0, y1 = 3.65, 3.75
    static = (("wall_left", (0.4, y0, xb, y1)), ("wall_right", (xb + DOOR_M, y0, 5.0, y1)))
    door = Appearing("door_closed", (0.0, y0, 0.4, y1), 41, delay)
    return LayoutInstance("door_closing", seed, static, (door,), pocket=(0.0, y1, 0.65, y1 + 0.5))


def _late_wall(rng: np.random.Generator, seed: int) -> LayoutInstance:
    xw = float(rng.uniform(1.6, 2.6))
    delay = float(rng.uniform(0.0, 0.3))
    wall = Appearing("wall_late", (0.0, 3.70, xw, 3.80), 61, delay)
    return LayoutInstance("late_wall", seed, (), (wall,), pocket=(0.0, 3.80, xw, 4.30))


LAYOUTS = ("paper_pocket", "pocket_inside", "door_closing", "late_wall")


def draw(layout: str, seed: int) -> LayoutInstance:
    """The instance of ``layout`` for ``seed`` (the same pair always gives the same walls)."""
    if layout not in LAYOUTS:
        raise ConfigError(f"unknown layout {layout!r}; choose from {', '.join(LAYOUTS)}")
    rng = np.random.default_rng([seed, LAYOUTS.index(layout)])
    if layout == "paper_pocket":
        return _paper_pocket(rng, seed, layout, 41, 0.5)
    if layout == "pocket_inside":
        return _paper_pocket(rng, seed, layout, 61, 0.3)
    if layout == "door_closing":
        return _door_closing(rng, seed)
    return _late_wall(rng, seed)


__all__ = ["Appearing", "LAYOUTS", "LayoutInstance", "Rect", "draw"]
