"""What every map-serving shell shares: change listeners, rate-bounded updates, loop plumbing.

The whole-map service (``map_service.MapService``), a tile worker
(``tile_worker.TileWorkerService``) and the tiled CCD's coordinator
(``coordinator.TiledMapService``) all change their map on the event loop, tell listeners (the
navigation service) what changed, answer queryables from transport threads by computing the
reply on the loop, and run blocking queries in the executor. ``MapFeed`` holds that plumbing.
"""

from __future__ import annotations

import asyncio
import base64
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.geometry import Grid
from wsn_common.protocol import MapUpdate
from wsn_common.regions import DirtyRegion


class NavigableMap(Protocol):
    """What the navigation service reads of a map service (whole-map or tiled coordinator)."""

    grid: Grid
    map_listeners: list[Callable[[DirtyRegion], None]]
    robot_ids: Callable[[], list[str]]

    @property
    def version(self) -> int: ...

    def sets(self, region: DirtyRegion): ...

    def set_robot_discs(self, discs: np.ndarray) -> None: ...


class MapFeed:
    """The shell plumbing map services share. A subclass sets ``cfg`` and provides ``grid``,
    ``version`` and ``sets(region)``; ``_update_pub`` is where ``_map_updates_loop`` publishes."""

    cfg: ScenarioConfig

    def __init__(self) -> None:
        self.map_listeners: list[Callable[[DirtyRegion], None]] = []
        self.robot_ids: Callable[[], list[str]] = lambda: []
        self._pending_update = DirtyRegion.none()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._update_pub = None

    def _changed(self, dirty: DirtyRegion) -> None:
        """On the loop: the map changed in ``dirty``; remember it for the next update and tell
        the listeners."""
        if dirty.is_empty:
            return
        self._pending_update = self._pending_update.union(dirty)
        for fn in self.map_listeners:
            fn(dirty)

    async def _map_updates_loop(self) -> None:
        """``ccd/map/updates``: what changed, at most every ``ccd.update_publish_interval_s``."""
        period = self.cfg.ccd.update_publish_interval_s
        while True:
            await asyncio.sleep(period)
            region, self._pending_update = self._pending_update, DirtyRegion.none()
            if not region.is_empty:
                msg = map_update(self.version, region, self.grid, self.sets(region).S)
                self._update_pub.put(msg.to_bytes())

    def _in_loop(self, fn: Callable[[], bytes]) -> bytes:
        """Run ``fn`` on the event loop and wait for it (at most ``ccd.query_reply_timeout_s``):
        from a transport's queryable thread, so a reply never sees a half-applied burst."""
        async def call():
            return fn()
        fut = asyncio.run_coroutine_threadsafe(call(), self._loop)
        return fut.result(timeout=self.cfg.ccd.query_reply_timeout_s)

    def _spawn(self, fn, *args) -> None:
        """Run a blocking call (a transport ``get``) in the default executor, off the loop."""
        async def run():
            await self._loop.run_in_executor(None, fn, *args)
        asyncio.ensure_future(run())

    async def _stop_tasks(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass


def map_update(version: int, region: DirtyRegion, grid: Grid, S: np.ndarray) -> MapUpdate:
    """The ``ccd/map/updates`` message: the safe set of ``region`` as 8-bit levels."""
    return MapUpdate(map_version=version, region=region.as_list(), shape=list(grid.shape),
                     resolution_m=grid.resolution_m,
                     safe_u8_b64=base64.b64encode(np.round(S * 255).astype(np.uint8).tobytes()).decode(),
                     stamp=time.time())


__all__ = ["MapFeed", "NavigableMap", "map_update"]
