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

from .bus import AsyncInbox, Bus
from .config import ScenarioConfig
from .errors import MessageError
from .map_core import MapCore
from .protocol import Keys, MapUpdate, SensorAnnouncement, WorldState, peek_reading_count
from .regions import DirtyRegion

log = logging.getLogger("ccd_server.service")

QUERY_REPLY_TIMEOUT_S = 5.0
MAX_PENDING_BATCHES = 200_000  # a hard bound on queued samples; readings are bounded by config
MAX_READINGS_PER_STEP = 50_000  # readings applied per event-loop step


class MapService:
    def __init__(self, cfg: ScenarioConfig, bus: Bus, *, with_baselines: bool = True) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.core = MapCore(cfg, with_baselines=with_baselines)
        self.map_listeners: list[Callable[[DirtyRegion], None]] = []
        self.robot_ids: Callable[[], list[str]] = lambda: []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._readings: AsyncInbox | None = None
        self._control: AsyncInbox | None = None
        self._shed: collections.deque = collections.deque()  # batches refused under overload
        self._pending_update = DirtyRegion.none()
        self._tasks: list[asyncio.Task] = []
        self._update_pub = None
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
        self._update_pub = self.bus.publisher(k.ccd_map_updates, json_payload=True)
        self.bus.subscribe(k.readings_all, self._on_readings_sample)
        self.bus.subscribe(k.sensors_all, lambda key, payload: self._control.push(("announce", payload)))
        self.bus.subscribe(k.world_events_all, lambda key, payload: self._control.push(("world", None)))
        self.bus.liveliness_subscribe(
            k.nodes_all, lambda key, alive: self._control.push(("alive" if alive else "dead", k.last_segment(key))))
        self.bus.queryable(k.ccd_map, lambda key, params: (self._in_loop(self.core.to_npz), False))
        self.bus.queryable(k.ccd_status, lambda key, params: (self._in_loop(self._status_bytes), True))
        self._tasks = [asyncio.create_task(self._expire_loop(), name="expire"),
                       asyncio.create_task(self._publish_loop(), name="updates")]
        # a CCD that starts after the nodes learns their placements by asking
        self._spawn_query(k.sensors_all)
        self._spawn_world_refresh()
        log.info("map service up: %d sensors configured, raster %s", len(self.core.sensors),
                 self.core.grid.shape)

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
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

    def _changed(self, dirty: DirtyRegion) -> None:
        if dirty.is_empty:
            return
        self._pending_update = self._pending_update.union(dirty)
        for fn in self.map_listeners:
            fn(dirty)

    def _on_control(self, items: list) -> None:
        for kind, arg in items:
            if kind == "announce":
                try:
                    self.core.on_announcement(SensorAnnouncement.from_bytes(arg))
                except MessageError as err:
                    log.warning("ignored a malformed sensor announcement: %s", err)
            elif kind == "alive":
                self.core.on_node_alive(arg)
                self._spawn_query(self.keys.sensors(arg))
            elif kind == "dead":
                self._changed(self.core.on_node_dead(arg))
            elif kind == "world":
                self._spawn_world_refresh()
            elif kind == "truth":
                self.core.truth = arg

    def _spawn_query(self, selector: str) -> None:
        async def run():
            replies = await self._loop.run_in_executor(None, self.bus.get, selector, 2.0)
            for _key, payload in replies:
                self._control.push(("announce", payload))
        asyncio.ensure_future(run())

    def _spawn_world_refresh(self) -> None:
        """Simulation only: rasterise the nodes' world as ground truth for the map file."""
        from sensor_nodes.world import parse_shape, rasterize_shapes

        grid = self.core.grid

        def fetch():
            replies = self.bus.get(self.keys.world_state_all, 2.0)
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

        async def run():
            truth = await self._loop.run_in_executor(None, fetch)
            if truth is not None:
                self._control.push(("truth", truth))
        asyncio.ensure_future(run())

    async def _expire_loop(self) -> None:
        period = self.cfg.ccd.expire_interval_s
        while True:
            await asyncio.sleep(period)
            self._changed(self.core.expire(time.time()))

    async def _publish_loop(self) -> None:
        period = self.cfg.ccd.update_publish_interval_s
        while True:
            await asyncio.sleep(period)
            region, self._pending_update = self._pending_update, DirtyRegion.none()
            if region.is_empty:
                continue
            S = self.core.map.sets(region).S
            msg = MapUpdate(map_version=self.core.version, region=region.as_list(),
                            shape=list(self.core.grid.shape), resolution_m=self.core.grid.resolution_m,
                            safe_u8_b64=base64.b64encode(np.round(S * 255).astype(np.uint8).tobytes()).decode(),
                            stamp=time.time())
            self._update_pub.put(msg.to_bytes())

    # ---- queryable helpers (called on Zenoh threads) --------------------------------------------
    def _status_bytes(self) -> bytes:
        pending = max(0, self._queued_readings - self._taken_readings)
        return self.core.status(pending=pending, robots=self.robot_ids()).to_bytes()

    def _in_loop(self, fn: Callable[[], bytes]) -> bytes:
        async def call():
            return fn()
        fut = asyncio.run_coroutine_threadsafe(call(), self._loop)
        return fut.result(timeout=QUERY_REPLY_TIMEOUT_S)
