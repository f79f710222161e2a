"""The occupancy baselines as the CCD's planning map: log-odds or binary grid -> S and U.

Why: the paper argues that its fuzzy map plans better than the occupancy grids it replaces
(the binary grid of its Fig. 8, Elfes' log-odds grid). To compare them *live*, the navigator
must be able to plan on either; it reads only two rasters, S (the footprint test: a point with
``S < planner.safe_threshold`` is not traversable) and U (the weights ``1 + w * U``), so a
baseline is turned into such a pair here, and nothing downstream changes
(``planner.map.kind``, ``wsn_common.config.PlanningMapConfig``):

- ``binary``: the paper's grid (``mapping.baselines.binary_occupancy``): S = 1 - occupied,
  U = occupied, cell by cell. A cell is occupied as soon as one of its points has occupancy
  probability above ``baselines.occupied_probability``; unknown counts as free (its 0).
- ``logodds``: Elfes' grid per raster point, p = P(occupied): S = 0 where
  ``p > logodds_occupied_probability`` (and, unless ``logodds_unknown_free``, where nothing was
  ever seen: log-odds exactly 0), else 1; U = p, so the planner prefers points seen free.

S is 0 or 1, so any ``safe_threshold`` in (0, 1) means "blocked" for both.

Dirty regions. The fuzzy map's dirty region of a batch is the bounding box of the cones of the
sensors whose readings it applied (``FuzzyMap.apply``), and the log-odds grid is fed the same
readings (``MapCore.on_batches``; a robot's echo as free space only), so it changes only inside
that region: exact for ``logodds``. One changed point of the binary grid flips its whole
cell, so for ``binary`` the region is widened to whole cells (``PlanningMap.widen``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ccd_server.mapping.baselines import LogOddsGrid, logit
from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.regions import DirtyRegion

MAP_KINDS = ("fuzzy", "binary", "logodds")


@dataclass(frozen=True)
class PlanningSets:
    """The two rasters the navigator reads (same shape: a region of the fine raster)."""

    S: np.ndarray
    U: np.ndarray


class _SetsSource(Protocol):
    def sets(self, region: DirtyRegion | None = None): ...


def logodds_sets(logodds: np.ndarray, occupied_probability: float, unknown_free: bool) -> PlanningSets:
    """S and U of a log-odds raster (any shape): see the module docstring."""
    lo = np.asarray(logodds, dtype=np.float64)
    p = 0.5 * (1.0 + np.tanh(0.5 * lo))
    blocked = lo > float(logit(occupied_probability))
    if not unknown_free:
        blocked |= lo == 0.0
    return PlanningSets(S=np.where(blocked, 0.0, 1.0), U=p)


def cell_aligned(grid: Grid, region: DirtyRegion) -> DirtyRegion:
    """``region`` grown to whole cells (empty stays empty)."""
    if region.is_empty:
        return region
    k = grid.points_per_cell
    return DirtyRegion((region.row0 // k) * k, -(-region.row1 // k) * k,
                       (region.col0 // k) * k, -(-region.col1 // k) * k).expanded(0, grid.shape)


def binary_sets(grid: Grid, logodds: np.ndarray, occupied_probability: float,
                region: DirtyRegion | None = None) -> PlanningSets:
    """S and U of the paper's binary grid inside ``region`` (None: the whole raster).

    ``logodds`` is the whole (rows, cols) raster; the cells are computed over ``region`` grown
    to whole cells and cut back to it."""
    lo = np.asarray(logodds, dtype=np.float64)
    if lo.shape != grid.shape:
        raise ConfigError(f"expected a raster of shape {grid.shape}, got {lo.shape}")
    want = DirtyRegion.full(grid.shape) if region is None else region
    if want.is_empty:
        empty = np.zeros((max(want.row1 - want.row0, 0), max(want.col1 - want.col0, 0)))
        return PlanningSets(S=empty, U=empty.copy())
    box = cell_aligned(grid, want)
    k = grid.points_per_cell
    occupied = lo[box.slices] > float(logit(occupied_probability))
    nr, nc = (box.row1 - box.row0) // k, (box.col1 - box.col0) // k
    cells = occupied.reshape(nr, k, nc, k).any(axis=(1, 3))
    occ = np.repeat(np.repeat(cells, k, axis=0), k, axis=1).astype(np.float64)
    cut = occ[want.row0 - box.row0:want.row1 - box.row0, want.col0 - box.col0:want.col1 - box.col0]
    return PlanningSets(S=1.0 - cut, U=cut.copy())


class PlanningMap:
    """What the navigator plans on, read from the CCD's maps (``MapCore.map`` and ``.logodds``).

    ``sets(region)`` gives S and U of ``region`` (the fuzzy map's own ``FuzzySets`` for
    ``fuzzy``); ``widen(region)`` is the region a map change really touches for this kind.
    Raises ``ConfigError`` for a baseline kind without a log-odds grid.
    """

    def __init__(self, cfg: ScenarioConfig, grid: Grid, fuzzy: _SetsSource, logodds: LogOddsGrid | None) -> None:
        self.kind = cfg.planner.map.kind
        if self.kind not in MAP_KINDS:
            raise ConfigError(f"planner.map.kind must be one of {MAP_KINDS}, got {self.kind!r}")
        if self.kind != "fuzzy" and logodds is None:
            raise ConfigError(f"planner.map.kind = {self.kind!r} needs the log-odds baseline "
                              "(not with --no-baselines, nor a tiled CCD)")
        self.cfg = cfg
        self.grid = grid
        self.fuzzy = fuzzy
        self.logodds = logodds

    def widen(self, region: DirtyRegion) -> DirtyRegion:
        return cell_aligned(self.grid, region) if self.kind == "binary" else region

    def sets(self, region: DirtyRegion | None = None):
        if self.kind == "fuzzy" or self.logodds is None:
            return self.fuzzy.sets(region)
        lo = self.logodds.logodds
        if self.kind == "binary":
            return binary_sets(self.grid, lo, self.cfg.baselines.occupied_probability, region)
        sub = lo if region is None else lo[region.slices]
        m = self.cfg.planner.map
        return logodds_sets(sub, m.logodds_occupied_probability, m.logodds_unknown_free)


__all__ = ["MAP_KINDS", "PlanningMap", "PlanningSets", "binary_sets", "cell_aligned", "logodds_sets"]
