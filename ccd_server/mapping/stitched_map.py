"""The tiled CCD's global map: the tile workers' fixed-point sums laid side by side.

Each worker owns one rectangle of the raster and sends the sums of what changed in it
(``protocol.encode_tile_sums``). Because every tile uses the whole raster's fixed-point scale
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

    def write(self, region: DirtyRegion, sums: np.ndarray, scale: float) -> DirtyRegion:
        """Replace the sums in ``region`` (global raster) with a tile's; returns the region."""
        rows, cols = self.shape
        if region.is_empty or not (0 <= region.row0 and region.row1 <= rows
                                   and 0 <= region.col0 and region.col1 <= cols):
            raise MessageError(f"region {region.as_list()} is not inside the raster {self.shape}")
        if self.scale is None:
            self.scale = float(scale)
        elif float(scale) != self.scale:
            raise MessageError(f"tile sums at scale {scale} do not match the map's {self.scale}: "
                               "the workers run different scenarios")
        self._t[region.slices] = sums
        self.version += 1
        return region

    def clear(self, region: DirtyRegion) -> DirtyRegion:
        """Forget a rectangle (its worker is gone): back to indeterminate."""
        self._t[region.slices] = 0
        self.version += 1
        return region

    def sums(self, region: DirtyRegion | None = None) -> np.ndarray:
        """The fixed-point sums (rows, cols, 2) of a region or the whole raster (a view)."""
        return self._t if region is None else self._t[region.slices]

    def _transformed(self, region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray]:
        t = self.sums(region)
        scale = self.scale or 1.0
        return t[..., 0] / scale, t[..., 1] / scale


__all__ = ["StitchedMap"]
