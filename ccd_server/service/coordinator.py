"""The tiled CCD's coordinator: the workers' tiles stitched into one map, served and planned on.

``ccd-server run --tiles COLSxROWS`` runs one worker process per tile (``TileWorkerService``)
and this coordinator in the main process. Zenoh does all the routing:

- the coordinator announces the layout on ``ccd/tiling``; nodes then publish each sensor's
  readings on the key of every tile its cone reaches (``tiling.TileRouting``);
- each worker applies its tile's readings and sends the sums of the points that changed on
  ``ccd/tiles/{tile}/sums`` (``tile_update``: a full update, then a chain of exact deltas),
  with its counters on ``ccd/tiles/{tile}/status``;
- the coordinator writes the sums into a ``StitchedMap`` (equal to a single process's map, bit
  for bit), and serves ``ccd/map``, ``ccd/status`` and ``ccd/map/updates`` from it; the
  navigation service plans on it exactly as on the single-process map;
- it tells the workers the robots' discs (``ccd/robot_discs``) for their echo filters.

A worker whose liveliness token goes away has its tile cleared to indeterminate (never left
safe on old evidence) until it, or its restart, sends the tile again. Sums count only from a
worker whose token is there: a dead worker's sample or snapshot reply that arrives after its
token went (Zenoh does not order liveliness against data) must not refill the wiped tile, nor
may anything of that worker's epoch after it (``tile_update.UpdateChain``); a starting worker's
sums that overtake its token are not lost either, as the coordinator asks for the whole tile
when the token appears, and again whenever a delta does not continue its tile's chain. Readings a node still
publishes on the untiled key are counted (``not_routed_to_a_tile``), never silently lost.

Threads: transport callbacks only push ``feed_messages`` into an ``AsyncInbox``; state changes
on the event loop.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import numpy as np

from ccd_server.mapping.map_core import map_arrays, npz_bytes
from ccd_server.mapping.registry import SensorRegistry
from ccd_server.mapping.stitched_map import StitchedMap
from ccd_server.mapping.tile_update import UpdateChain
from wsn_common.tile_updates import decode_tile_update
from ccd_server.service.feed_messages import (
    NodeLiveliness,
    PlacementsArrived,
    TileStatusArrived,
    TileSumsArrived,
    TileSumsAsked,
    TruthFetched,
    WorkerLiveliness,
    WorldChanged,
)
from ccd_server.service.map_feed import MapFeed, map_update_at
from ccd_server.service.tiling_announcer import announce_tiling, tiling_message
from ccd_server.service.world_truth import fetch_truth
from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError, MessageError, WsnError
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.io.inbox import AsyncInbox
from wsn_common.io.transport import Transport
from wsn_common.protocol import (
    CcdStatus,
    Keys,
    RobotDiscs,
    SensorAnnouncement,
    TileSummary,
    peek_reading_count,
)
from wsn_common.regions import DirtyRegion
from wsn_common.tiling import TileLayout

log = logging.getLogger("ccd_server.tiled")

UNROUTED = "not_routed_to_a_tile"
_COUNTERS = ("received", "applied", "filtered", "rejected", "dropped", "lost", "pending")


class TiledMapService(MapFeed):
    """Offers the navigation service what ``MapService`` offers: ``grid``, ``version``,
    ``sets(region)``, ``set_robot_discs``, ``map_listeners``, ``robot_ids``, ``status()``."""

    def __init__(self, cfg: ScenarioConfig, bus: Transport, layout: TileLayout) -> None:
        super().__init__(cfg)
        self.bus = bus
        self.layout = layout
        self.keys = Keys(cfg.network.prefix)
        self.grid = Grid.from_config(cfg.area)
        self.map = StitchedMap(self.grid.shape, cfg.aggregation)
        self.sensors = scenario_sensors(cfg)
        self.registry = SensorRegistry(self.sensors, cfg.ccd.placement_tolerance_m)
        self.truth = np.zeros(self.grid.shape, dtype=np.uint8)
        self.worker_status: dict[str, CcdStatus] = {}
        self.workers_alive: set[str] = set()
        self.started = time.time()
        self._chains = {t.id: UpdateChain() for t in layout.tiles}
        self._asking: set[str] = set()  # tiles whose full update has been asked for
        self._unrouted = 0
        self._unrouted_lock = threading.Lock()
        self._inbox: AsyncInbox | None = None
        self._discs_pub = None

    # ---- start-up -----------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._inbox = inbox = AsyncInbox(self._loop, self._on_messages)
        k = self.keys
        self._update_pub = self.bus.publisher(k.ccd_map_updates, json_payload=True)
        self._discs_pub = self.bus.publisher(k.ccd_robot_discs, json_payload=True)
        self.bus.subscribe(k.tile_sums_all, lambda key, p: inbox.push(self._tile_message(TileSumsArrived, key, p)))
        self.bus.subscribe(k.tile_status_all, lambda key, p: inbox.push(self._tile_message(TileStatusArrived, key, p)))
        self.bus.subscribe(k.readings_all, self._on_unrouted)
        self.bus.subscribe(k.sensors_all, lambda key, p: inbox.push(PlacementsArrived(key, p)))
        self.bus.subscribe(k.world_events_all, lambda key, p: inbox.push(WorldChanged()))
        self.bus.liveliness_subscribe(
            k.nodes_all, lambda key, alive: inbox.push(NodeLiveliness(k.last_segment(key), alive)))
        self.bus.liveliness_subscribe(
            k.tile_workers_all, lambda key, alive: inbox.push(WorkerLiveliness(k.last_segment(key), alive)))
        self.bus.queryable(k.ccd_map, lambda key, params: (self._in_loop(self.to_npz), False))
        self._serve_status(k.ccd_status)
        tiling = tiling_message(self.grid, self.layout).model_copy(update={"ccd_epoch": self.ccd_epoch})
        self._tasks += [announce_tiling(self.bus, k, tiling, self.cfg.ccd.tiling_repeat_s),
                        self.guard.supervise("updates", self._map_updates_loop)]
        self.bus.token(k.ccd_alive(self.ccd_epoch))  # last: whoever sees it finds the CCD up
        self._spawn(self._ask_placements, k.sensors_all)
        self._spawn(self._refresh_truth)
        log.info("tiled CCD up: %s tiles (%s) over raster %s", self.layout.spec,
                 ", ".join(f"{t.id}={t.region.as_list()}" for t in self.layout.tiles), self.grid.shape)

    async def stop(self) -> None:
        await self._stop_tasks()
        if self._inbox is not None:
            self._inbox.close()

    # ---- what the navigation service reads ------------------------------------------------------
    @property
    def version(self) -> int:
        return self.map.version

    def sets(self, region: DirtyRegion):
        return self.map.sets(region)

    def changed_sets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points the workers' updates changed since the navigation last asked, with their
        S and U; every point after a full update or a cleared tile (and at the first call)."""
        flat = self.map.take_changed_points("navigation")
        if flat is None:
            flat = np.arange(self.grid.shape[0] * self.grid.shape[1], dtype=np.int64)
        sets = self.map.sets_at(flat)
        return flat, sets.S, sets.U

    def set_robot_discs(self, discs: np.ndarray) -> None:
        self._discs_pub.put(RobotDiscs.of(discs, time.time()).to_bytes())

    # ---- messages (on the loop) ------------------------------------------------------------------
    def _tile_message(self, cls, key: str, payload: bytes):
        """Transport thread: a worker's message; a key that names no tile is passed on as-is
        (``MessageError`` on the loop, counted in the log there)."""
        try:
            return cls(self.keys.tile_of(key), payload)
        except MessageError:
            return cls(key, payload)

    def _on_unrouted(self, key: str, payload: bytes) -> None:
        """Transport thread: a node publishing as if the CCD were one process. Counted, not applied."""
        n = peek_reading_count(payload) or 0
        with self._unrouted_lock:
            first = self._unrouted == 0
            self._unrouted += n
        if first:
            log.warning("node %s publishes on the untiled key %s: its readings reach no tile "
                        "(it has not learnt the tiling yet, or runs another scenario)",
                        self.keys.last_segment(key), key)

    def _on_messages(self, items: list) -> None:
        for msg in items:
            try:
                self._handle(msg)
            except (WsnError, ValueError) as err:  # ValueError: a codec's shape check
                self.guard.count_malformed(type(msg).__name__)
                log.warning("ignored a %s: %s", type(msg).__name__, err)

    def _handle(self, msg: object) -> None:
        if isinstance(msg, TileSumsArrived):
            self._on_sums(msg.tile_id, msg.payload)
        elif isinstance(msg, TileSumsAsked):
            self._asking.discard(msg.tile_id)
            chain = self._chains[msg.tile_id]
            if chain.wants_full and msg.tile_id in self.workers_alive:  # the reply did not close the gap
                self._asking.add(msg.tile_id)
                self._spawn(self._ask_sums, msg.tile_id)
        elif isinstance(msg, TileStatusArrived):
            self.worker_status[msg.tile_id] = CcdStatus.from_bytes(msg.payload)
        elif isinstance(msg, PlacementsArrived):
            res = self.registry.announce(SensorAnnouncement.from_bytes(msg.payload), self.keys.last_segment(msg.key))
            if res.refused is not None:
                self.guard.count_refused("sensors", res.refused)
        elif isinstance(msg, NodeLiveliness):
            if msg.alive:
                self.registry.node_alive(msg.node_id)
                self._spawn(self._ask_placements, self.keys.sensors(msg.node_id))
            else:
                self.registry.node_dead(msg.node_id)
        elif isinstance(msg, WorkerLiveliness):
            self._on_worker(msg.tile_id, msg.alive)
        elif isinstance(msg, WorldChanged):
            self._spawn(self._refresh_truth)
        elif isinstance(msg, TruthFetched):
            self.truth = msg.truth
        else:
            log.error("no handler for message %r", msg)

    def _on_sums(self, tile_id: str, payload: bytes) -> None:
        tile = self.layout.tile(tile_id)  # ConfigError for a tile not ours
        if tile_id not in self.workers_alive:
            # a dead worker's late sample or snapshot reply: its tile stays indeterminate (a
            # starting worker's early sums are asked for again when its token appears)
            log.debug("ignored sums of tile %s, whose worker is not up", tile_id)
            return
        update = decode_tile_update(payload)
        if update.region != tile.region:
            raise MessageError(f"tile {tile_id} sent sums for {update.region.as_list()}, "
                               f"not its {tile.region.as_list()}")
        chain = self._chains[tile_id]
        for u in chain.offer(update):
            self._changed(self.map.apply(u))
        if chain.wants_full and tile_id not in self._asking:
            self._asking.add(tile_id)
            self._spawn(self._ask_sums, tile_id)

    def _on_worker(self, tile_id: str, alive: bool) -> None:
        try:
            tile = self.layout.tile(tile_id)
        except ConfigError:
            log.warning("a worker for tile %s, which is not in the %s layout, is up", tile_id, self.layout.spec)
            return
        if alive:
            self.workers_alive.add(tile_id)
            log.info("tile worker %s is up", tile_id)
            self._asking.add(tile_id)
            self._spawn(self._ask_sums, tile_id)
        else:
            self.workers_alive.discard(tile_id)
            self._chains[tile_id].reset()  # nothing of this worker counts any more
            log.warning("tile worker %s is gone: its tile %s is indeterminate until it is back",
                        tile_id, tile.region.as_list())
            self._changed(self.map.clear(tile.region), urgent=True)

    def _map_update_message(self, region: DirtyRegion, sent: np.ndarray, base: int):
        """Only the points the workers' updates changed get their S derived (``map_update_at``);
        after a full update or a cleared tile, the whole region."""
        flat = self.map.take_changed_points("updates")
        if flat is None:
            return super()._map_update_message(region, sent, base)
        ccd = self.cfg.ccd
        return map_update_at(self.version, base, flat, self.grid, self.map.safe_at(flat), sent,
                             block_points=ccd.update_block_points, compress=ccd.update_compress)

    # ---- background queries -------------------------------------------------------------------
    def _ask_placements(self, selector: str) -> None:
        for key, payload in self.bus.get(selector, self.cfg.network.query_timeout_s):
            self._inbox.push(PlacementsArrived(key, payload))

    def _ask_sums(self, tile_id: str) -> None:
        """Executor: a worker's whole tile (it waits up to ``ccd.query_reply_timeout_s`` for its
        loop, so this query does too)."""
        try:
            for _key, payload in self.bus.get(self.keys.tile_sums(tile_id), self.cfg.ccd.query_reply_timeout_s):
                self._inbox.push(TileSumsArrived(tile_id, payload))
        finally:
            self._inbox.push(TileSumsAsked(tile_id))

    def _refresh_truth(self) -> None:
        truth = fetch_truth(self.bus, self.keys, self.grid, self.cfg.network.query_timeout_s)
        if truth is not None:
            self._inbox.push(TruthFetched(truth))

    # ---- views ----------------------------------------------------------------------------------
    def status(self) -> CcdStatus:
        """The workers' counters summed (a border sensor's reading counts in each tile it
        reaches), plus the readings no tile received, and one summary per tile."""
        totals = dict.fromkeys(_COUNTERS, 0)
        reasons: dict[str, int] = {}
        tiles, malformed = [], 0
        for t in self.layout.tiles:
            st = self.worker_status.get(t.id)
            if st is None:
                tiles.append(TileSummary(id=t.id, alive=t.id in self.workers_alive, map_version=0,
                                         **{f"readings_{c}": 0 for c in _COUNTERS}))
                continue
            for c in _COUNTERS:
                totals[c] += getattr(st, f"readings_{c}")
            for r, v in st.rejected_reasons.items():
                reasons[r] = reasons.get(r, 0) + v
            malformed += st.batches_malformed
            tiles.append(TileSummary(id=t.id, alive=t.id in self.workers_alive, map_version=st.map_version,
                                     **{f"readings_{c}": getattr(st, f"readings_{c}") for c in _COUNTERS}))
        with self._unrouted_lock:
            unrouted = self._unrouted
        if unrouted:
            reasons[UNROUTED] = unrouted
        return CcdStatus(
            map_version=self.version, nodes_alive=len(self.registry.alive_nodes),
            sensors_alive=self.registry.sensors_alive(), sensors_known=len(self.sensors),
            readings_received=totals["received"] + unrouted, readings_applied=totals["applied"],
            readings_filtered=totals["filtered"], readings_rejected=totals["rejected"] + unrouted,
            readings_dropped=totals["dropped"], readings_lost=totals["lost"],
            readings_pending=totals["pending"], batches_malformed=malformed,
            uptime_s=time.time() - self.started, robots=self.robot_ids(), rejected_reasons=reasons,
            tiles=tiles, **self._guard_fields())

    def _guard_fields(self) -> dict[str, dict[str, int]]:
        """The coordinator's own guard counts plus its workers' (by key class)."""
        out = self.guard.status_fields()
        for st in self.worker_status.values():
            for name in out:
                for k, v in getattr(st, name).items():
                    out[name][k] = out[name].get(k, 0) + v
        return out

    def to_npz(self) -> bytes:
        """The map file of the stitched map (no log-odds baseline: workers do not keep one)."""
        arrays = map_arrays(self.cfg, self.grid, self.map, None, self.truth)
        arrays["map_version"] = np.asarray(self.version, dtype=np.int64)
        return npz_bytes(arrays)


__all__ = ["TiledMapService", "UNROUTED"]
