"""What every map-serving shell shares: change listeners, rate-bounded updates, loop plumbing.

The whole-map service (``map_service.MapService``), a tile worker
(``tile_worker.TileWorkerService``) and the tiled CCD's coordinator
(``coordinator.TiledMapService``) all change their map on the event loop, tell listeners (the
navigation service) what changed, answer queryables from transport threads by computing the
reply on the loop, and run blocking queries in the executor. ``MapFeed`` holds that plumbing.

``ccd/status`` has its own budget: an operator must see a CCD in trouble exactly when its loop
is flooded. A status query asks the loop for a fresh reply but waits at most
``ccd.status_fresh_wait_s``; otherwise it gets the snapshot a supervised task refreshes every
``ccd.status_refresh_s`` (``_serve_status``). So a reply never waits behind a burst of
readings, and it is at most one loop step plus ``status_refresh_s`` old.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections.abc import Awaitable, Callable
from typing import Protocol

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.geometry import Grid
from wsn_common.io.transport import Transport
from wsn_common.protocol import AreaInfo, FleetRobot, MapUpdate
from wsn_common.regions import DirtyRegion

log = logging.getLogger("ccd_server.service")


class TaskGuard:
    """What the CCD's shells tell ``ccd/status`` about the messages and tasks they survived.

    ``supervise`` runs a long-running coroutine as a task that, when it dies of anything but
    cancellation, is logged with its traceback, counted in ``restarts`` and started again after
    ``restart_delay_s``: one bad message must never silently stop the navigation or the expiry.
    ``malformed`` counts JSON messages that failed validation, ``refused`` well-formed ones
    that were not taken, both by key class (``CcdStatus.messages_malformed`` /
    ``messages_refused``)."""

    def __init__(self, restart_delay_s: float) -> None:
        self.restart_delay_s = restart_delay_s
        self.restarts: dict[str, int] = {}
        self.malformed: dict[str, int] = {}
        self.refused: dict[str, int] = {}

    def supervise(self, name: str, run: Callable[[], Awaitable[None]]) -> asyncio.Task:
        async def forever() -> None:
            while True:
                try:
                    await run()
                    return
                except asyncio.CancelledError:
                    raise
                except Exception:
                    self.restarts[name] = self.restarts.get(name, 0) + 1
                    log.exception("task %s died (restart %d)", name, self.restarts[name])
                    await asyncio.sleep(self.restart_delay_s)
        return asyncio.create_task(forever(), name=name)

    def count_malformed(self, key_class: str) -> None:
        self.malformed[key_class] = self.malformed.get(key_class, 0) + 1

    def count_refused(self, key_class: str, reason: str) -> None:
        k = f"{key_class}:{reason}"
        self.refused[k] = self.refused.get(k, 0) + 1

    def status_fields(self) -> dict[str, dict[str, int]]:
        """The ``CcdStatus`` fields this guard fills."""
        return {"messages_malformed": dict(self.malformed), "messages_refused": dict(self.refused),
                "task_restarts": dict(self.restarts)}


class NavigableMap(Protocol):
    """What the navigation service reads of a map service (whole-map or tiled coordinator)."""

    grid: Grid
    map_listeners: list[Callable[[DirtyRegion], None]]
    robot_ids: Callable[[], list[str]]
    ccd_epoch: str
    guard: TaskGuard

    @property
    def version(self) -> int: ...

    def sets(self, region: DirtyRegion): ...

    def changed_sets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None: ...

    def set_robot_discs(self, discs: np.ndarray) -> None: ...


class MapFeed:
    """The shell plumbing map services share. A subclass sets ``cfg`` and provides ``grid``,
    ``version`` and ``sets(region)``; ``_update_pub`` is where ``_map_updates_loop`` publishes.

    ``ccd_epoch`` is this start's random id: the CCD (not a tile worker) declares it as its
    token ``{prefix}/ccd/alive/{epoch}`` and stamps its plans and tiling with it, so robots and
    nodes follow only a live CCD and a restarted CCD is a new stream (docs/PROTOCOL.md §7).
    ``guard`` supervises the long-running tasks and counts the messages refused."""

    cfg: ScenarioConfig
    bus: Transport

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        self.ccd_epoch = secrets.token_hex(8)
        self.guard = TaskGuard(cfg.ccd.task_restart_delay_s)
        self.map_listeners: list[Callable[[DirtyRegion], None]] = []
        self.robot_ids: Callable[[], list[str]] = lambda: []
        self.fleet_summary: Callable[[], list[FleetRobot]] = lambda: []  # set by the navigation
        self._pending_update = DirtyRegion.none()
        self._pending_listen = DirtyRegion.none()
        self._listen_at = 0.0  # monotonic time the listeners were last told
        self._listen_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._update_pub = None
        self._status_snapshot: bytes | None = None  # replaced whole (one reference): thread-safe to read

    def changed_sets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(flat, S, U)``: the row-major raster indices of every point whose sums changed since
        the navigation last asked, and their S and U; or None when this map does not know its
        changes point by point (the dirty regions its listeners were told then say where)."""
        return None

    def _changed(self, dirty: DirtyRegion, *, urgent: bool = False, step_follows: bool = False) -> None:
        """On the loop: the map changed in ``dirty``; remember it for the next update and tell
        the listeners, at most every ``ccd.map_notify_interval_s`` (the changes in between are
        joined): under a flood the map changes after every short step, and each change costs
        the navigation a costmap update and a replan. ``urgent`` tells them at once: evidence lost (a dead
        node or tile worker: what no live sensor sees must never stay safe), or a step with
        nothing queued behind it (nothing to join it with; waiting would only delay a reroute).
        ``step_follows``: another step of readings is scheduled and will call this again, so no
        timer is set; the first step to end after the interval tells the listeners, before the
        next step starts (a timer would fire behind that step and hold the pass for its length).
        ``ccd.map_join_s`` > 0 delays a change after a quiet interval by that much, to join the
        other tiles' updates of the same node round (the tiled coordinator's setting)."""
        if not dirty.is_empty:
            self._pending_update = self._pending_update.union(dirty)
            self._pending_listen = self._pending_listen.union(dirty)
        if self._pending_listen.is_empty:
            return
        ccd = self.cfg.ccd
        wait = self._listen_at + ccd.map_notify_interval_s - time.monotonic()
        if urgent or self._loop is None or (wait <= 0 and ccd.map_join_s <= 0):
            self._notify_listeners()
        elif not self._listen_scheduled and not step_follows:
            self._listen_scheduled = True
            self._loop.call_later(max(wait, ccd.map_join_s), self._notify_listeners)

    def _listeners_owed(self) -> bool:
        """A change is waiting for the listeners and ``ccd.map_notify_interval_s`` has passed
        (a timer for it is due, or overdue behind a step of readings)."""
        return (not self._pending_listen.is_empty
                and time.monotonic() >= self._listen_at + self.cfg.ccd.map_notify_interval_s)

    def _notify_listeners(self) -> None:
        self._listen_scheduled = False
        region, self._pending_listen = self._pending_listen, DirtyRegion.none()
        if region.is_empty:  # told already (a step after the interval): the bound starts then
            return
        self._listen_at = time.monotonic()
        for fn in self.map_listeners:
            fn(region)

    async def _map_updates_loop(self) -> None:
        """``ccd/map/updates``: the blocks whose 8-bit safe levels changed since the previous
        update, at most every ``ccd.update_publish_interval_s``. ``sent`` is the raster the
        viewers were last told (docs/PROTOCOL.md §6), ``base`` its version."""
        ccd = self.cfg.ccd
        sent = quantise_safe(self.sets(DirtyRegion.full(self.grid.shape)).S)
        base = self.version
        while True:
            await asyncio.sleep(ccd.update_publish_interval_s)
            region, self._pending_update = self._pending_update, DirtyRegion.none()
            if not region.is_empty:
                msg = self._map_update_message(region, sent, base)
                self._update_pub.put(msg.to_bytes())
                base = msg.map_version

    def _map_update_message(self, region: DirtyRegion, sent: np.ndarray, base: int) -> MapUpdate:
        """The ``ccd/map/updates`` message for a change within ``region`` (``map_update``); the
        tiled coordinator, which knows the changed points, overrides it."""
        ccd = self.cfg.ccd
        return map_update(self.version, base, region, self.grid, self.sets(region).S, sent,
                          block_points=ccd.update_block_points, compress=ccd.update_compress)

    def _status_bytes(self) -> bytes:
        status = self.status()  # type: ignore[attr-defined]  # each subclass's status()
        status.area = AreaInfo.of(self.cfg.area)
        status.fleet = self.fleet_summary()
        return status.to_bytes()

    def _refresh_status(self) -> bytes:
        """On the loop: compute ``ccd/status`` and keep it as the snapshot."""
        snap = self._status_bytes()
        self._status_snapshot = snap
        return snap

    def _serve_status(self, key: str) -> None:
        """Declare the ``ccd/status`` queryable (``key``) and start its snapshot task."""
        self._refresh_status()
        self.bus.queryable(key, lambda _key, _params: (self._status_reply(), True))
        self._tasks.append(self.guard.supervise("status", self._status_loop))

    async def _status_loop(self) -> None:
        period = self.cfg.ccd.status_refresh_s
        while True:
            await asyncio.sleep(period)
            self._refresh_status()

    def _status_reply(self) -> bytes:
        """Transport thread: a fresh status if the loop computes it within
        ``ccd.status_fresh_wait_s``, else the latest snapshot (see the module docstring)."""
        async def call():
            return self._refresh_status()
        fut = asyncio.run_coroutine_threadsafe(call(), self._loop)
        try:
            return fut.result(timeout=self.cfg.ccd.status_fresh_wait_s)
        except TimeoutError:
            fut.cancel()
            snap = self._status_snapshot
            if snap is None:  # not up yet: only possible before _serve_status
                raise
            return snap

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


def quantise_safe(S: np.ndarray) -> np.ndarray:
    """``round(S * 255)`` as uint8: the levels ``ccd/map/updates`` carry."""
    return np.round(np.clip(S, 0.0, 1.0) * 255.0).astype(np.uint8)


def map_update(version: int, base_version: int, region: DirtyRegion, grid: Grid, S: np.ndarray,
               sent: np.ndarray, *, block_points: int = 32, compress: bool = True) -> MapUpdate:
    """The ``ccd/map/updates`` message for the change ``S`` (the sets' S over ``region``) makes
    to ``sent`` (the full 8-bit raster last described, updated in place): the blocks of
    ``block_points`` a side, aligned to the raster, whose levels differ, with horizontally
    adjacent changed blocks joined into one rectangle; none when no level changed (the update
    then only tells viewers the version)."""
    new = quantise_safe(S)
    rows, cols = grid.shape
    b = int(block_points)
    ar0, ac0 = (region.row0 // b) * b, (region.col0 // b) * b
    ar1, ac1 = min(rows, -(-region.row1 // b) * b), min(cols, -(-region.col1 // b) * b)
    cur = sent[ar0:ar1, ac0:ac1].copy()
    inner = (slice(region.row0 - ar0, region.row1 - ar0), slice(region.col0 - ac0, region.col1 - ac0))
    changed = np.zeros(cur.shape, dtype=bool)
    changed[inner] = new != cur[inner]
    cur[inner] = new
    nbr, nbc = -(-cur.shape[0] // b), -(-cur.shape[1] // b)
    padded = np.zeros((nbr * b, nbc * b), dtype=bool)
    padded[:cur.shape[0], :cur.shape[1]] = changed
    blocks = np.asarray(padded.reshape(nbr, b, nbc, b).any(axis=(1, 3)))
    patches = []
    for i in range(nbr):
        j = 0
        while j < nbc:
            if not blocks[i, j]:
                j += 1
                continue
            k = j
            while k < nbc and blocks[i, k]:
                k += 1
            r0, r1 = i * b, min((i + 1) * b, cur.shape[0])
            c0, c1 = j * b, min(k * b, cur.shape[1])
            patches.append(([ar0 + r0, ar0 + r1, ac0 + c0, ac0 + c1], cur[r0:r1, c0:c1]))
            j = k
    sent[ar0:ar1, ac0:ac1] = cur
    return MapUpdate.of_patches(map_version=version, base_version=base_version, shape=grid.shape,
                                resolution_m=grid.resolution_m, patches=patches, stamp=time.time(),
                                compress=compress)


def map_update_at(version: int, base_version: int, flat: np.ndarray, grid: Grid, S: np.ndarray,
                  sent: np.ndarray, *, block_points: int = 32, compress: bool = True) -> MapUpdate:
    """``map_update`` for a change known point by point: ``flat`` (increasing row-major raster
    indices) are the only points whose sums changed, ``S`` their safe degrees. The same message
    as ``map_update`` over any region holding them (every other point's level is unchanged),
    without deriving the sets of the points that did not change: at 20 Hz on the 160,000-sensor
    floor every update's bounding box is the whole 2000 x 2000 raster, of which ~14 % changed."""
    rows, cols = grid.shape
    b = int(block_points)
    flat = np.asarray(flat, dtype=np.int64)
    levels = sent.reshape(-1)  # a view: sent is the C-contiguous full raster
    new = quantise_safe(np.asarray(S))
    moved = flat[new != levels[flat]]
    levels[flat] = new
    r, c = np.divmod(moved, cols)
    blocks = np.unique((r // b) * (-(-cols // b)) + c // b)  # sorted: row of blocks, then column
    patches = []
    i = 0
    nbc = -(-cols // b)
    while i < blocks.size:
        k = i
        while k + 1 < blocks.size and blocks[k + 1] == blocks[k] + 1 and (blocks[k + 1] % nbc) != 0:
            k += 1
        br, bc0 = divmod(int(blocks[i]), nbc)
        bc1 = int(blocks[k]) % nbc + 1
        r0, r1, c0, c1 = br * b, min((br + 1) * b, rows), bc0 * b, min(bc1 * b, cols)
        patches.append(([r0, r1, c0, c1], sent[r0:r1, c0:c1].copy()))
        i = k + 1
    return MapUpdate.of_patches(map_version=version, base_version=base_version, shape=grid.shape,
                                resolution_m=grid.resolution_m, patches=patches, stamp=time.time(),
                                compress=compress)


__all__ = ["MapFeed", "NavigableMap", "TaskGuard", "map_update", "map_update_at", "quantise_safe"]
