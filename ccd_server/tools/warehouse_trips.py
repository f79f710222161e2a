"""Where the warehouse robots go: home spots, pick spots, goal cycles, boxes put in their way.

Pure (arrays in, numbers out), so the live run (``warehouse_run``) and its tests agree on the
floor without any process.

- **Home spots** (``home_spots``): free spots around a centre (the depot at (5 m, 5 m), the dock
  at (45 m, 45 m)) on a lattice of ``spacing_m``, nearest first: robot ``k`` parks at spot
  ``k``, so robot 0 is sent to exactly the depot and the dock and the others beside them.
- **Pick spots** (``pick_spots``): cell centres in front of a rack face (within ``reach_m`` of
  a permanent obstacle) where a robot fits with ``clearance_m`` from every obstacle of the
  scenario, the timed ones too (a pallet may stand there later).
- **Legs** (``robot_legs``): each robot cycles pick, pick, dock, pick, pick, depot, ... (seeded
  picks), the way an order picker brings goods to the dock and returns.
- A box in a robot's way, and whether a plan avoids it: ``wsn_common.polylines``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.discs import dilate_disc
from wsn_common.geometry import Grid
from wsn_common.gridsearch import xy_to_rc
from wsn_common.shapes import rasterize_shapes

XY = tuple[float, float]
DEPOT_XY: XY = (5.0, 5.0)
DOCK_XY: XY = (45.0, 45.0)


@dataclass(frozen=True)
class Leg:
    """One trip: where to, and what kind (``pick``, ``dock``, ``depot``)."""

    kind: str
    xy: XY


def obstacle_raster(cfg: ScenarioConfig, grid: Grid, permanent_only: bool) -> np.ndarray:
    """(rows, cols) bool: points of the scenario's obstacles (only those always present, or all)."""
    shapes = [o.shape for o in cfg.world.obstacles
              if not permanent_only or (o.appear_s in (None, 0.0) and o.disappear_s is None
                                        and o.appear_when_robot_in_cell is None)]
    return rasterize_shapes(grid, shapes).astype(bool)


def allowed_raster(cfg: ScenarioConfig, grid: Grid, clearance_m: float) -> np.ndarray:
    """Points whose disc of ``clearance_m`` touches no obstacle (timed ones included) nor the edge."""
    occ = obstacle_raster(cfg, grid, permanent_only=False)
    return ~dilate_disc(occ, clearance_m / grid.resolution_m, outside=True)


def _at(grid: Grid, mask: np.ndarray, xy: XY) -> bool:
    r, c = xy_to_rc(grid, *xy)
    return bool(mask[r, c])


def home_spots(cfg: ScenarioConfig, centre: XY, n: int, spacing_m: float, clearance_m: float) -> list[XY]:
    """``n`` free lattice spots ``spacing_m`` apart around ``centre``, nearest first."""
    grid = Grid.from_config(cfg.area)
    allowed = allowed_raster(cfg, grid, clearance_m)
    k = int(math.ceil(math.sqrt(4 * n))) + 2
    offs = [(i * spacing_m, j * spacing_m) for i in range(-k, k + 1) for j in range(-k, k + 1)]
    offs.sort(key=lambda o: (o[0] ** 2 + o[1] ** 2, o[1], o[0]))
    out: list[XY] = []
    for dx, dy in offs:
        xy = (round(centre[0] + dx, 6), round(centre[1] + dy, 6))
        if 0 < xy[0] < grid.width_m and 0 < xy[1] < grid.height_m and _at(grid, allowed, xy):
            out.append(xy)
            if len(out) == n:
                return out
    raise ValueError(f"only {len(out)} free spots of {spacing_m} m around {centre} (wanted {n})")


def pick_spots(cfg: ScenarioConfig, clearance_m: float, reach_m: float) -> list[XY]:
    """Cell centres in front of a rack face: ``clearance_m`` from every obstacle, within
    ``reach_m`` of a permanent one (its face)."""
    grid = Grid.from_config(cfg.area)
    allowed = allowed_raster(cfg, grid, clearance_m)
    near = dilate_disc(obstacle_raster(cfg, grid, permanent_only=True), reach_m / grid.resolution_m)
    out: list[XY] = []
    for cell in range(1, grid.n_cells + 1):
        xy = tuple(float(v) for v in grid.cell_center(cell))
        if _at(grid, allowed, xy) and _at(grid, near, xy):  # type: ignore[arg-type]
            out.append((xy[0], xy[1]))
    return out


def robot_legs(k: int, picks: Sequence[XY], depot: XY, dock: XY, n_legs: int,
               rng: np.random.Generator) -> list[Leg]:
    """Robot ``k``'s cycle: pick, pick, dock, pick, pick, depot, ... (``n_legs`` legs)."""
    legs: list[Leg] = []
    for i in range(n_legs):
        phase = i % 6
        if phase == 2:
            legs.append(Leg("dock", dock))
        elif phase == 5:
            legs.append(Leg("depot", depot))
        else:
            legs.append(Leg("pick", picks[int(rng.integers(len(picks)))]))
    return legs


def reachable(cfg: ScenarioConfig, radius_m: float, start: XY, goals: Sequence[XY]) -> list[bool]:
    """Whether a disc of ``radius_m`` goes from ``start`` to each goal past the permanent
    obstacles (one 8-connected flood of the free raster from ``start``)."""
    grid = Grid.from_config(cfg.area)
    free = ~dilate_disc(obstacle_raster(cfg, grid, permanent_only=True), radius_m / grid.resolution_m,
                        outside=True)
    seen = np.zeros_like(free)
    r, c = xy_to_rc(grid, *start)
    seen[r, c] = bool(free[r, c])
    while True:
        grown = seen.copy()
        grown[1:, :] |= seen[:-1, :]
        grown[:-1, :] |= seen[1:, :]
        grown[:, 1:] |= grown[:, :-1]
        grown[:, :-1] |= grown[:, 1:]
        grown &= free
        if np.array_equal(grown, seen):
            break
        seen = grown
    return [bool(seen[xy_to_rc(grid, *g)]) for g in goals]

