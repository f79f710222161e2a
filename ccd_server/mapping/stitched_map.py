"""The tiled CCD's global map: the tile workers' fixed-point sums laid side by side.

Each worker owns one rectangle of the raster and sends the sums of the points that changed in
it (``tile_update``: exact int64 values, so nothing is approximated here). Because every tile uses the whole raster's fixed-point scale
and every sensor covering a point is routed to that point's tile (``tiling``), the stitched sums
are exactly the single-process map's: the fuzzy sets read from them (``MapViews.sets``) have no
seam at tile borders. The planner reads this map like any other.

A tile whose worker is gone is cleared to indeterminate (``clear``): its area must not stay
safe on old evidence. Pure: no Zenoh, no asyncio.
"""

from __future__ import annotations

import numpy as np

from wsn_common.config import AggregationConfig
from wsn_common.errors import MessageError
from ccd_server.mapping.fuzzy_map import MapViews
from ccd_server.mapping.fuzzy_model import derive_sets, from_transformed
from wsn_common.tile_updates import TileUpdate
from wsn_common.regions import DirtyRegion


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
        # what changed since take_changed_points: point by point, or wholesale (full, clear)
        self._touched = np.zeros(self.shape, dtype=bool)
        self._wholesale = True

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
            self._wholesale = True
        touched = self._touched[region.slices]
        for ch in (0, 1):
            r, c = np.divmod(update.index[ch].astype(np.int64), region.col1 - region.col0)
            tile[r, c, ch] = update.values[ch]
            touched[r, c] = True
        changed = update.changed_region()
        if not changed.is_empty:
            self.version += 1
        return changed

    def clear(self, region: DirtyRegion) -> DirtyRegion:
        """Forget a rectangle (its worker is gone): back to indeterminate."""
        self._t[region.slices] = 0
        self._wholesale = True
        self.version += 1
        return region

    def take_changed_points(self) -> np.ndarray | None:
        """Row-major raster indices of the points written since the previous call (increasing
        int64), or None if a full update or a clear changed whole regions meanwhile."""
        if self._wholesale:
            self._wholesale = False
            self._touched[...] = False
            return None
        flat = np.flatnonzero(self._touched)
        self._touched.reshape(-1)[flat] = False
        return flat

    def safe_at(self, flat: np.ndarray) -> np.ndarray:
        """S at some points (row-major raster indices), as ``sets`` computes it."""
        t = self._t.reshape(-1, 2)[np.asarray(flat, dtype=np.int64)]
        scale = self.scale or 1.0
        lam, union = self.aggregation.dombi_lambda, self.aggregation.union
        return derive_sets(from_transformed(t[:, 0] / scale, union, lam),
                           from_transformed(t[:, 1] / scale, union, lam)).S

    def sums(self, region: DirtyRegion | None = None) -> np.ndarray:
        """The fixed-point sums (rows, cols, 2) of a region or the whole raster (a view)."""
        return self._t if region is None else self._t[region.slices]

    def _transformed(self, region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray]:
        t = self.sums(region)
        scale = self.scale or 1.0
        return t[..., 0] / scale, t[..., 1] / scale


__all__ = ["StitchedMap"]
