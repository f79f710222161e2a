"""The tiled CCD's global map: the tile workers' fixed-point sums laid side by side.

Each worker owns one rectangle of the raster and sends the sums of the points that changed in
it (``tile_update``: exact int64 values, so nothing is approximated here). Because every tile uses the whole raster's fixed-point scale
and every sensor covering a point is routed to that point's tile (``tiling``), the stitched sums
are exactly the single-process map's: the fuzzy sets read from them (``MapViews.sets``) have no
seam at tile borders. The planner reads this map like any other.

A tile whose worker is gone is cleared to indeterminate (``clear``): its area must not stay
safe on old evidence.

Two readers ask what changed since they last asked (``take_changed_points``): the viewers'
``ccd/map/updates`` and the navigation. Each keeps its own record, so neither takes the
other's changes; the navigation then derives the sets of those points alone (``sets_at``), not
of their bounding rectangle (on the warehouse a pass's rectangle is ~90,000 points, of which
~70 changed). Pure: no Zenoh, no asyncio.
"""

from __future__ import annotations

import numpy as np

from wsn_common.config import AggregationConfig
from wsn_common.errors import MessageError
from ccd_server.mapping.fuzzy_map import MapViews
from ccd_server.mapping.fuzzy_model import FuzzySets, derive_sets, from_transformed
from wsn_common.tile_updates import TileUpdate
from wsn_common.regions import DirtyRegion

READERS = ("updates", "navigation")
"""Who takes the stitched map's changes (``StitchedMap.take_changed_points``)."""


class ChangeRecord:
    """The points written since one reader last took them: point by point, or ``wholesale``
    (a full update or a clear changed whole regions; the reader must look at everything)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.touched = np.zeros(shape, dtype=bool)
        self.wholesale = True  # a new map: everything is new

    def take(self) -> np.ndarray | None:
        if self.wholesale:
            self.wholesale = False
            self.touched[...] = False
            return None
        flat = np.flatnonzero(self.touched)
        self.touched.reshape(-1)[flat] = False
        return flat


class StitchedMap(MapViews):
    """The global raster's sums, written tile by tile.

    Attributes
    ----------
    version : int, bumps on every change.
    scale : float or None, the fixed-point scale (every tile must send the same one).
    """

    def __init__(self, shape: tuple[int, int], aggregation: AggregationConfig) -> None:
        self.shape = (int(shape[0]), int(shape[1]))
        self.aggregation = aggregation
        self.version = 0
        self.scale: float | None = None
        self._t = np.zeros(self.shape + (2,), dtype=np.int64)
        self._changes = {reader: ChangeRecord(self.shape) for reader in READERS}

    def apply(self, update: TileUpdate) -> DirtyRegion:
        """Write a worker's update (``tile_update.TileUpdate``, its tile's global region); a full
        update replaces the whole region (unlisted points are 0). Returns the changed region."""
        region = update.region
        rows, cols = self.shape
        if region.is_empty or not (0 <= region.row0 and region.row1 <= rows
                                   and 0 <= region.col0 and region.col1 <= cols):
            raise MessageError(f"region {region.as_list()} is not inside the raster {self.shape}")
        if self.scale is None:
            self.scale = float(update.scale)
        elif float(update.scale) != self.scale:
            raise MessageError(f"tile sums at scale {update.scale} do not match the map's {self.scale}: "
                               "the workers run different scenarios")
        tile = self._t[region.slices]
        if update.full:
            tile[...] = 0
            for rec in self._changes.values():
                rec.wholesale = True
        for ch in (0, 1):
            r, c = np.divmod(update.index[ch].astype(np.int64), region.col1 - region.col0)
            tile[r, c, ch] = update.values[ch]
            for rec in self._changes.values():
                rec.touched[region.slices][r, c] = True
        changed = update.changed_region()
        if not changed.is_empty:
            self.version += 1
        return changed

    def clear(self, region: DirtyRegion) -> DirtyRegion:
        """Forget a rectangle (its worker is gone): back to indeterminate."""
        self._t[region.slices] = 0
        for rec in self._changes.values():
            rec.wholesale = True
        self.version += 1
        return region

    def take_changed_points(self, reader: str = "updates") -> np.ndarray | None:
        """Row-major raster indices of the points written since this ``reader`` (one of
        ``READERS``) last called (increasing int64), or None if a full update or a clear changed
        whole regions meanwhile (and for the first call)."""
        return self._changes[reader].take()

    def sets_at(self, flat: np.ndarray) -> FuzzySets:
        """The sets at some points (row-major raster indices; 1-D arrays), as ``sets`` computes them."""
        t = self._t.reshape(-1, 2)[np.asarray(flat, dtype=np.int64)]
        scale = self.scale or 1.0
        lam, union = self.aggregation.dombi_lambda, self.aggregation.union
        return derive_sets(from_transformed(t[:, 0] / scale, union, lam),
                           from_transformed(t[:, 1] / scale, union, lam))

    def safe_at(self, flat: np.ndarray) -> np.ndarray:
        """S at some points (row-major raster indices), as ``sets`` computes it."""
        return self.sets_at(flat).S

    def sums(self, region: DirtyRegion | None = None) -> np.ndarray:
        """The fixed-point sums (rows, cols, 2) of a region or the whole raster (a view)."""
        return self._t if region is None else self._t[region.slices]

    def _transformed(self, region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray]:
        t = self.sums(region)
        scale = self.scale or 1.0
        return t[..., 0] / scale, t[..., 1] / scale


__all__ = ["READERS", "ChangeRecord", "StitchedMap"]
