"""One worker of a tiled CCD: its tile's readings into a tile ``MapCore``, sums out (asyncio shell).

``ccd-server tile-worker`` runs one per tile (``coordinator`` explains the tiled CCD). The
worker takes readings from ``tiles/{tile}/readings/*``, sends the fixed-point sums of the points
that changed since its previous update on ``ccd/tiles/{tile}/sums`` (``tile_update``: exact
values, a chain of deltas after one full update) and its counters on ``ccd/tiles/{tile}/status``
at most every ``ccd.tile_publish_interval_s`` on average (a change after a quiet interval at once), answers both keys as queryables (the sums key with a full
update of what it last sent: the coordinator's snapshot on a worker's start or after a gap), learns the robots from the
coordinator's ``ccd/robot_discs``, and declares its liveliness token last, so whoever sees it
can already ask.
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np

from ccd_server.mapping.map_core import MapCore
from ccd_server.service.core_feed import MapCoreFeed
from ccd_server.service.feed_messages import RobotDiscsArrived
from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.io.transport import Transport
from wsn_common.io.wakeup import Wakeup
from ccd_server.mapping.tile_update import changed_points, nonzero_points
from wsn_common.tile_updates import TileUpdate, encode_tile_update
from wsn_common.token_bucket import TokenBucket
from wsn_common.protocol import RobotDiscs
from wsn_common.regions import DirtyRegion
from wsn_common.tiling import Tile

log = logging.getLogger("ccd_server.service")


class TileWorkerService(MapCoreFeed):
    """One tile of the map (no baseline); its sums and status go to the coordinator."""

    def __init__(self, cfg: ScenarioConfig, bus: Transport, tile: Tile) -> None:
        super().__init__(cfg, bus, MapCore(cfg, with_baselines=False, tile=tile, clock=time.time))
        self.tile = tile
        self._status_pub = None
        # the update chain: the sums the coordinator was last sent, and the updates so far
        self._sent = np.zeros(self.core.map.sums().shape, dtype=np.int64)
        self._seq = 0
        self._epoch = time.time_ns()  # a restart's updates are told from its predecessor's
        self._change = Wakeup()  # a change for the publisher (_publish_sums_loop)

    async def start(self) -> None:
        await super().start()
        k, tid = self.keys, self.tile.id
        self._update_pub = self.bus.publisher(k.tile_sums(tid))
        self._status_pub = self.bus.publisher(k.tile_status(tid), json_payload=True)
        self.bus.subscribe(k.tile_readings_all(tid), self._on_readings_sample)
        self.bus.subscribe(k.ccd_robot_discs, lambda key, payload: self._control.push(RobotDiscsArrived(payload)))
        self.bus.queryable(k.tile_sums(tid), lambda key, params: (self._in_loop(self._all_sums), False))
        self._serve_status(k.tile_status(tid))
        self.bus.token(k.tile_worker(tid))  # after the queryables: whoever sees it can ask
        self._tasks.append(self.guard.supervise("updates", self._publish_sums_loop))
        log.info("map service up: %d sensors configured, raster %s, tile %s %s (%d sensors reach it)",
                 len(self.core.sensors), self.core.grid.shape, tid, self.tile.region.as_list(),
                 int(self.core.in_tile.sum()))

    def _handle(self, msg: object) -> None:
        if isinstance(msg, RobotDiscsArrived):
            try:
                discs = RobotDiscs.from_bytes(msg.payload)
            except MessageError as err:
                self.guard.count_malformed("robot_discs")
                log.warning("ignored malformed robot discs: %s", err)
                return
            d = discs.rows()
            # a forged disc must not explain (and so hide) every echo: radii as the CCD caps them
            # (its motion only moves it, by at most ccd.robot_disc_horizon_s of it)
            d[:, 2] = np.clip(d[:, 2], 0.0, self.cfg.ccd.max_robot_radius_m)
            self.core.set_robot_discs(d)
        else:
            super()._handle(msg)

    def _changed(self, dirty: DirtyRegion, *, urgent: bool = False, step_follows: bool = False) -> None:
        super()._changed(dirty, urgent=urgent, step_follows=step_follows)
        if not self._pending_update.is_empty:
            self._change.set()

    async def _publish_sums_loop(self) -> None:
        """The sums that changed (``tile_update``) and the worker's status, at most every
        ``ccd.tile_publish_interval_s`` on average (``ccd.tile_publish_burst`` of them at once:
        ``TokenBucket``): a change that comes after a quiet interval goes out at once instead of
        at the next tick (every reroute waited half an interval for it), and the status at least
        every two intervals. The first round is a full update of the whole tile."""
        ccd = self.cfg.ccd
        period = ccd.tile_publish_interval_s
        budget = TokenBucket(period, ccd.tile_publish_burst, time.monotonic())
        self._pending_update = DirtyRegion.full(self.core.map.shape)
        while True:
            region, self._pending_update = self._pending_update, DirtyRegion.none()
            if self._seq == 0 or not region.is_empty:
                payload = self._update_bytes(region)
                if payload is not None:
                    self._update_pub.put(payload)
                    budget.spend(time.monotonic())
            self._status_pub.put(self._status_bytes())
            await asyncio.sleep(budget.wait_s(time.monotonic()))  # the bound
            if self._pending_update.is_empty:  # quiet: wait for a change, or the next status
                self._change.clear()
                await self._change.wait(period)

    def _update_bytes(self, local: DirtyRegion) -> bytes | None:
        """The next update of the chain: the points in ``local`` (tile-local) whose sums differ
        from what was sent (None if none do); the first one is full."""
        index, values = changed_points(self.core.map.sums(), self._sent, local)
        full = self._seq == 0
        if not full and index[0].size == 0 and index[1].size == 0:
            return None
        self._seq += 1
        return encode_tile_update(TileUpdate(self._epoch, self._seq, self._seq - 1, self.core.map.scale,
                                             self.tile.region, full, index, values))

    def _all_sums(self) -> bytes:
        """A full update of what the coordinator was last sent (the chain's current state)."""
        index, values = nonzero_points(self._sent)
        return encode_tile_update(TileUpdate(self._epoch, self._seq, self._seq, self.core.map.scale,
                                             self.tile.region, True, index, values))


__all__ = ["TileWorkerService"]
