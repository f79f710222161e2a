"""The routing announcement (``ccd/tiling``): where the nodes publish their readings.

A whole-map CCD announces "untiled" (one key per node); a tiled CCD's coordinator announces
its layout, and nodes then publish each sensor's readings on every tile its cone reaches.
"""

from __future__ import annotations

import asyncio
import time

from wsn_common.geometry import Grid
from wsn_common.io.transport import Transport
from wsn_common.protocol import Keys, TileInfo, Tiling
from wsn_common.tiling import TileLayout


def untiled_message(grid: Grid) -> Tiling:
    return Tiling(spec="1x1", raster_shape=list(grid.shape), tiles=[], stamp=time.time())


def tiling_message(grid: Grid, layout: TileLayout) -> Tiling:
    return Tiling(spec=layout.spec, raster_shape=list(grid.shape),
                  tiles=[TileInfo(id=t.id, region=t.region.as_list()) for t in layout.tiles],
                  stamp=time.time())


def announce_tiling(bus: Transport, keys: Keys, msg: Tiling, repeat_s: float) -> asyncio.Task:
    """Tell the nodes where to publish: on request (a node starting) and every ``repeat_s``
    (``ccd.tiling_repeat_s``: a node whose query raced its connection, or that followed another
    CCD before). Returns the repeating task (cancel it to stop)."""
    payload = msg.to_bytes()
    bus.queryable(keys.ccd_tiling, lambda key, params: (payload, True))

    async def repeat():
        while True:
            bus.put(keys.ccd_tiling, payload, command=True)
            await asyncio.sleep(repeat_s)
    return asyncio.create_task(repeat(), name="tiling")


__all__ = ["announce_tiling", "tiling_message", "untiled_message"]
