"""The CCD's live map service: Zenoh in, ``MapCore`` in the middle, Zenoh out (asyncio shell).

Threads: Zenoh callbacks only push into ``AsyncInbox`` buffers; every state change happens on
the event loop in one drain per burst. Blocking Zenoh calls (``get``) run in the default
executor. Queryables answer from Zenoh threads by running a snapshot on the loop and waiting
for it (bounded), so replies never see a half-applied burst.
"""

from __future__ import annotations

import asyncio
import base64
import collections
import logging
import time
from collections.abc import Callable

import numpy as np

from wsn_common.io.inbox import AsyncInbox
from wsn_common.io.zenoh_bus import Bus
from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.geometry import Grid
from ccd_server.mapping.map_core import MapCore
from wsn_common.protocol import (
    Keys,
    MapUpdate,
    RobotDiscs,
    SensorAnnouncement,
    TileInfo,
    Tiling,
    WorldState,
    encode_tile_sums,
    peek_reading_count,
)
from wsn_common.regions import DirtyRegion
from wsn_common.shapes import parse_shape, rasterize_shapes
from wsn_common.tiling import Tile, TileLayout

log = logging.getLogger("ccd_server.service")

QUERY_REPLY_TIMEOUT_S = 5.0
MAX_PENDING_BATCHES = 200_000  # a hard bound on queued samples; readings are bounded by config
MAX_READINGS_PER_STEP = 50_000  # readings applied per event-loop step
TILING_REPEAT_S = 1.0  # the routing announcement (ccd/tiling) is repeated this often


class MapFeed:
    """The shell both map services share (``MapService`` and the tiled CCD's coordinator,
    ``tiled_service.TiledMapService``): map-change listeners, the rate-bounded
    ``ccd/map/updates`` publications, queryable replies computed on the loop, and task shutdown.
    A subclass provides ``cfg``, ``grid``, ``version``, ``sets(region)`` and ``_update_pub``."""

    def __init__(self) -> None:
        self.map_listeners: list[Callable[[DirtyRegion], None]] = []
        self._pending_update = DirtyRegion.none()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._update_pub = None

    def _changed(self, dirty: DirtyRegion) -> None:
        if dirty.is_empty:
            return
        self._pending_update = self._pending_update.union(dirty)
        for fn in self.map_listeners:
            fn(dirty)

    async def _publish_loop(self) -> None:
        period = self.cfg.ccd.update_publish_interval_s
        while True:
            await asyncio.sleep(period)
            region, self._pending_update = self._pending_update, DirtyRegion.none()
            if not region.is_empty:
                msg = map_update(self.version, region, self.grid, self.sets(region).S)
                self._update_pub.put(msg.to_bytes())

    def _in_loop(self, fn: Callable[[], bytes]) -> bytes:
        """Run ``fn`` on the event loop and wait for it (bounded): from a Zenoh queryable thread,
        so a reply never sees a half-applied burst."""
        async def call():
            return fn()
        fut = asyncio.run_coroutine_threadsafe(call(), self._loop)
        return fut.result(timeout=QUERY_REPLY_TIMEOUT_S)

    def _spawn(self, fn, *args) -> None:
        """Run a blocking call (a Zenoh ``get``) in the default executor, off the loop."""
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


class MapService(MapFeed):
    """The whole map in one process, or with ``tile`` one worker of a tiled CCD: then it takes
    readings from its tile's key, publishes its fixed-point sums and status for the coordinator
    (``tiled_service``) instead of serving ``ccd/map`` and ``ccd/status``, and learns the robots
    from the coordinator."""

    def __init__(self, cfg: ScenarioConfig, bus: Bus, *, with_baselines: bool = True,
                 tile: Tile | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.tile = tile
        self.core = MapCore(cfg, with_baselines=with_baselines, tile=tile)
        self.robot_ids: Callable[[], list[str]] = lambda: []
        self._readings: AsyncInbox | None = None
        self._control: AsyncInbox | None = None
        self._shed: collections.deque = collections.deque()  # batches refused under overload
        self._status_pub = None
        self._backlog: collections.deque = collections.deque()  # drained, not yet applied
        self._backlog_scheduled = False
        self._backlog_readings = 0
        self._queued_readings = 0  # readings pushed by the Zenoh thread
        self._taken_readings = 0   # readings the loop has processed

    # ---- start-up -----------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._readings = AsyncInbox(self._loop, self._on_readings, max_items=MAX_PENDING_BATCHES,
                                    on_overflow=self._overflow)
        self._control = AsyncInbox(self._loop, self._on_control)
        k = self.keys
        self.bus.subscribe(k.sensors_all, lambda key, payload: self._control.push(("announce", payload)))
        self.bus.liveliness_subscribe(
            k.nodes_all, lambda key, alive: self._control.push(("alive" if alive else "dead", k.last_segment(key))))
        if self.tile is None:
            self._update_pub = self.bus.publisher(k.ccd_map_updates, json_payload=True)
            self.bus.subscribe(k.readings_all, self._on_readings_sample)
            self.bus.subscribe(k.world_events_all, lambda key, payload: self._control.push(("world", None)))
            self.bus.queryable(k.ccd_map, lambda key, params: (self._in_loop(self.core.to_npz), False))
            self.bus.queryable(k.ccd_status, lambda key, params: (self._in_loop(self._status_bytes), True))
            self._tasks.append(announce_tiling(self.bus, k, untiled_message(self.core.grid)))
            publish = self._publish_loop
        else:
            tid = self.tile.id
            self._update_pub = self.bus.publisher(k.tile_sums(tid))
            self._status_pub = self.bus.publisher(k.tile_status(tid), json_payload=True)
            self.bus.subscribe(k.tile_readings_all(tid), self._on_readings_sample)
            self.bus.subscribe(k.ccd_robot_discs, lambda key, payload: self._control.push(("discs", payload)))
            self.bus.queryable(k.tile_sums(tid), lambda key, params: (self._in_loop(self._all_sums), False))
            self.bus.queryable(k.tile_status(tid), lambda key, params: (self._in_loop(self._status_bytes), True))
            self.bus.token(k.tile_worker(tid))  # after the queryables: whoever sees it can ask
            publish = self._publish_tile_loop
        self._tasks += [asyncio.create_task(self._expire_loop(), name="expire"),
                        asyncio.create_task(publish(), name="updates")]
        # a CCD that starts after the nodes learns their placements by asking
        self._spawn(self._ask_placements, k.sensors_all)
        if self.tile is None:
            self._spawn(self._refresh_truth)
        log.info("map service up: %d sensors configured, raster %s%s", len(self.core.sensors),
                 self.core.grid.shape, "" if self.tile is None else
                 f", tile {self.tile.id} {self.tile.region.as_list()} "
                 f"({int(self.core.in_tile.sum())} sensors reach it)")

    # ---- what the navigation service reads ------------------------------------------------------
    @property
    def grid(self):
        return self.core.grid

    @property
    def version(self) -> int:
        return self.core.version

    def sets(self, region: DirtyRegion):
        return self.core.map.sets(region)

    def set_robot_discs(self, discs: np.ndarray) -> None:
        self.core.set_robot_discs(discs)

    def status(self):
        return self.core.status(robots=self.robot_ids())

    async def stop(self) -> None:
        await self._stop_tasks()
        for inbox in (self._readings, self._control):
            if inbox is not None:
                inbox.close()

    def _on_readings_sample(self, key: str, payload: bytes) -> None:
        """Zenoh thread: queue the batch (one subscriber, one thread: the counter is safe)."""
        self._queued_readings += peek_reading_count(payload) or 0
        self._readings.push((self.keys.last_segment(key), payload))

    def _overflow(self, item: tuple[str, bytes]) -> None:
        """The inbox's hard bound on samples was hit (the loop is not draining at all): the
        newest batch is shed. Its readings count as dropped; as they are newer than what is
        queued, their sequence numbers cannot be taken into account, so the gap they leave is
        counted as lost as well. The normal bound, ``ccd.max_pending_readings``, sheds the
        oldest instead (``_on_readings``) and has no such double count."""
        self._shed.append(item)

    # ---- loop-side handlers -------------------------------------------------------------------
    def _on_readings(self, items: list[tuple[str, bytes]]) -> None:
        """A drained burst joins the loop-side backlog, applied in arrival order. Beyond
        ``ccd.max_pending_readings`` the **oldest** batches are shed (counted as dropped):
        fresh readings matter more than stale ones, and shedding in order keeps the sequence
        numbers consistent."""
        for item in items:
            self._backlog.append(item)
            self._backlog_readings += peek_reading_count(item[1]) or 0
        while self._backlog_readings > self.cfg.ccd.max_pending_readings and len(self._backlog) > 1:
            node_id, payload = self._backlog.popleft()
            self._backlog_readings -= peek_reading_count(payload) or 0
            self._account(lambda: self.core.drop_batch(node_id, payload))
        if not self._backlog_scheduled:
            self._apply_backlog()

    def _account(self, fn):
        before = self.core.counters.received
        out = fn()
        self._taken_readings += self.core.counters.received - before
        return out

    def _apply_backlog(self) -> None:
        """Apply at most ``MAX_READINGS_PER_STEP`` readings, then yield to the loop (queries,
        expiry, navigation) and continue, so a large backlog never stalls the service."""
        self._backlog_scheduled = False
        while self._shed:
            node_id, payload = self._shed.popleft()
            self._queued_readings -= peek_reading_count(payload) or 0
            self.core.drop_batch(node_id, payload, advance_seq=False)
        head, n = [], 0
        while self._backlog and n < MAX_READINGS_PER_STEP:
            item = self._backlog.popleft()
            head.append(item)
            n += peek_reading_count(item[1]) or 0
        self._backlog_readings -= n
        dirty = self._account(lambda: self.core.on_batches(head))
        if self._backlog:
            self._backlog_scheduled = True
            self._loop.call_soon(self._apply_backlog)
        self._changed(dirty)

    def _on_control(self, items: list) -> None:
        for kind, arg in items:
            if kind == "announce":
                try:
                    self.core.on_announcement(SensorAnnouncement.from_bytes(arg))
                except MessageError as err:
                    log.warning("ignored a malformed sensor announcement: %s", err)
            elif kind == "alive":
                self.core.on_node_alive(arg)
                self._spawn(self._ask_placements, self.keys.sensors(arg))
            elif kind == "dead":
                self._changed(self.core.on_node_dead(arg))
            elif kind == "world":
                self._spawn(self._refresh_truth)
            elif kind == "truth":
                self.core.truth = arg
            elif kind == "discs":
                try:
                    msg = RobotDiscs.from_bytes(arg)
                except MessageError as err:
                    log.warning("ignored malformed robot discs: %s", err)
                    continue
                self.core.set_robot_discs(np.asarray(msg.discs, dtype=np.float64).reshape(-1, 3))

    def _ask_placements(self, selector: str) -> None:
        """Executor: a CCD that starts after the nodes (or a node that just appeared) is asked."""
        for _key, payload in self.bus.get(selector, 2.0):
            self._control.push(("announce", payload))

    def _refresh_truth(self) -> None:
        """Executor, simulation only: rasterise the nodes' world as ground truth for the map file."""
        truth = fetch_truth(self.bus, self.keys, self.core.grid)
        if truth is not None:
            self._control.push(("truth", truth))

    async def _expire_loop(self) -> None:
        period = self.cfg.ccd.expire_interval_s
        while True:
            await asyncio.sleep(period)
            self._changed(self.core.expire(time.time()))

    async def _publish_tile_loop(self) -> None:
        """Tile worker: the sums of what changed (global coordinates) and the worker's status,
        every ``ccd.tile_publish_interval_s``; the first round sends the whole tile."""
        period = self.cfg.ccd.tile_publish_interval_s
        self._pending_update = DirtyRegion.full(self.core.map.shape)
        while True:
            region, self._pending_update = self._pending_update, DirtyRegion.none()
            if not region.is_empty:
                self._update_pub.put(self._sums_bytes(region))
            self._status_pub.put(self._status_bytes())
            await asyncio.sleep(period)

    def _sums_bytes(self, local: DirtyRegion) -> bytes:
        m, o = self.core.map, self.tile.region
        return encode_tile_sums(m.version, m.scale, local.shifted(o.row0, o.col0).as_list(), m.sums(local))

    def _all_sums(self) -> bytes:
        return self._sums_bytes(DirtyRegion.full(self.core.map.shape))

    # ---- queryable helpers (called on Zenoh threads) --------------------------------------------
    def _status_bytes(self) -> bytes:
        pending = max(0, self._queued_readings - self._taken_readings)
        return self.core.status(pending=pending, robots=self.robot_ids()).to_bytes()


# ---- shared with the tiled CCD's coordinator (``tiled_service``) ---------------------------------


def untiled_message(grid: Grid) -> Tiling:
    return Tiling(spec="1x1", raster_shape=list(grid.shape), tiles=[], stamp=time.time())


def tiling_message(grid: Grid, layout: TileLayout) -> Tiling:
    return Tiling(spec=layout.spec, raster_shape=list(grid.shape),
                  tiles=[TileInfo(id=t.id, region=t.region.as_list()) for t in layout.tiles],
                  stamp=time.time())


def announce_tiling(bus: Bus, keys: Keys, msg: Tiling) -> asyncio.Task:
    """Tell the nodes where to publish: on request (a node starting) and every
    ``TILING_REPEAT_S`` (a node whose query raced its connection, or that followed another
    CCD before). Returns the repeating task (cancel it to stop)."""
    payload = msg.to_bytes()
    bus.queryable(keys.ccd_tiling, lambda key, params: (payload, True))

    async def repeat():
        while True:
            bus.put(keys.ccd_tiling, payload, command=True)
            await asyncio.sleep(TILING_REPEAT_S)
    return asyncio.create_task(repeat(), name="tiling")


def map_update(version: int, region: DirtyRegion, grid: Grid, S: np.ndarray) -> MapUpdate:
    return MapUpdate(map_version=version, region=region.as_list(), shape=list(grid.shape),
                     resolution_m=grid.resolution_m,
                     safe_u8_b64=base64.b64encode(np.round(S * 255).astype(np.uint8).tobytes()).decode(),
                     stamp=time.time())


def fetch_truth(bus: Bus, keys: Keys, grid: Grid) -> np.ndarray | None:
    """Simulation only: the first node's world, rasterised (the map file's ground truth)."""

    replies = bus.get(keys.world_state_all, 2.0)
    if not replies:
        return None
    try:
        state = WorldState.from_bytes(replies[0][1])
    except MessageError:
        return None
    shapes = []
    for ob in state.obstacles:
        try:
            shapes.append(parse_shape(ob["shape"]))
        except (KeyError, ValueError, TypeError):  # a node sent a bad shape: skip it
            continue
    return rasterize_shapes(grid, shapes)
