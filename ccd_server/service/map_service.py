"""The CCD's whole-map service: every reading into one ``MapCore``, the map served (asyncio shell).

Readings of ``readings/*`` go through ``MapCoreFeed``'s backlog into the core; the service
answers ``ccd/map`` (the map file) by computing the reply on the loop and ``ccd/status`` within
its own budget (``map_feed``),
publishes what changed on ``ccd/map/updates``, announces "untiled" on ``ccd/tiling`` so nodes
publish on their own key, and (simulation only) keeps the nodes' world as ground truth.
"""

from __future__ import annotations

import logging
import time

from ccd_server.mapping.map_core import MapCore
from ccd_server.service.core_feed import MapCoreFeed
from ccd_server.service.feed_messages import TruthFetched, WorldChanged
from ccd_server.service.tiling_announcer import announce_tiling, untiled_message
from ccd_server.service.world_truth import fetch_truth
from wsn_common.config import ScenarioConfig
from wsn_common.io.transport import Transport

log = logging.getLogger("ccd_server.service")


class MapService(MapCoreFeed):
    """The whole map in one process (``ccd-server run`` without ``--tiles``)."""

    def __init__(self, cfg: ScenarioConfig, bus: Transport, *, with_baselines: bool = True) -> None:
        super().__init__(cfg, bus, MapCore(cfg, with_baselines=with_baselines, clock=time.time))

    async def start(self) -> None:
        await super().start()
        k = self.keys
        self._update_pub = self.bus.publisher(k.ccd_map_updates, json_payload=True)
        self.bus.subscribe(k.readings_all, self._on_readings_sample)
        self.bus.subscribe(k.world_events_all, lambda key, payload: self._control.push(WorldChanged()))
        self.bus.queryable(k.ccd_map, lambda key, params: (self._in_loop(self.core.to_npz), False))
        self._serve_status(k.ccd_status)
        tiling = untiled_message(self.core.grid).model_copy(update={"ccd_epoch": self.ccd_epoch})
        self._tasks += [announce_tiling(self.bus, k, tiling, self.cfg.ccd.tiling_repeat_s),
                        self.guard.supervise("updates", self._map_updates_loop)]
        self.bus.token(k.ccd_alive(self.ccd_epoch))  # last: whoever sees it finds the CCD up
        self._spawn(self._refresh_truth)
        log.info("map service up: %d sensors configured, raster %s", len(self.core.sensors), self.core.grid.shape)

    def _handle(self, msg: object) -> None:
        if isinstance(msg, WorldChanged):
            self._spawn(self._refresh_truth)
        elif isinstance(msg, TruthFetched):
            self.core.truth = msg.truth
        else:
            super()._handle(msg)

    def _refresh_truth(self) -> None:
        """Executor, simulation only: rasterise the nodes' world as ground truth for the map file."""
        truth = fetch_truth(self.bus, self.keys, self.core.grid, self.cfg.network.query_timeout_s)
        if truth is not None:
            self._control.push(TruthFetched(truth))


__all__ = ["MapService"]
