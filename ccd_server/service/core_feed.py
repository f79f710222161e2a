"""The shell around one ``MapCore``: readings, placements and node liveliness in (asyncio).

Both the whole-map service (``map_service.MapService``) and a tiled CCD's worker
(``tile_worker.TileWorkerService``) own a ``MapCore`` and feed it the same way; they differ
only in which keys they read and what they serve. ``MapCoreFeed`` is that common intake:

- reading samples go from the transport thread into a bounded ``AsyncInbox``, and from its
  drain into a ``ReadingBacklog`` (load shedding and accounting, sans-IO), which is applied
  in steps of about ``ccd.max_step_s`` (``StepSizer``) with a yield to the loop between them;
  batches older than ``ccd.max_backlog_age_s`` are shed first. So under a flood the readings
  are shed (and counted) before the loop's other work suffers: liveliness, status, plans. The
  short steps also bound how long the loop holds the GIL, so Zenoh's receive threads keep
  reading (a receive thread stuck waiting for the GIL beyond the lease drops a healthy node);
- placements (``sensors/*``, published or asked for) and node liveliness go through a second
  inbox as ``feed_messages`` dataclasses; a subclass handles its own extra messages first;
- stale evidence is expired every ``ccd.expire_interval_s``.

Every state change happens on the event loop; blocking queries run in the executor.

Accounting (``docs/PROTOCOL.md``): every reading that reaches the subscriber, counted by its
batch header under one lock (Zenoh calls the callback from one thread per link, so several at
once), is pending or in the core's counters. Batches the inbox refuses come back on the loop
(``AsyncInbox``), and after ``stop`` a late sample is counted as dropped at once.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import numpy as np

from ccd_server.mapping.backlog import Batch, ReadingBacklog, StepSizer
from ccd_server.mapping.map_core import MapCore
from ccd_server.planning.baseline_costs import PlanningMap
from ccd_server.service.feed_messages import NodeLiveliness, PlacementsArrived
from ccd_server.service.map_feed import MapFeed
from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError
from wsn_common.io.inbox import AsyncInbox
from wsn_common.io.transport import Transport
from wsn_common.protocol import CcdStatus, Keys, SensorAnnouncement, peek_reading_count
from wsn_common.regions import DirtyRegion

log = logging.getLogger("ccd_server.service")


class MapCoreFeed(MapFeed):
    """Readings and placements into ``core``; a subclass's ``start`` calls this one first and
    then declares its own keys, subscribing its readings key to ``_on_readings_sample``."""

    def __init__(self, cfg: ScenarioConfig, bus: Transport, core: MapCore) -> None:
        super().__init__(cfg)
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.core = core
        self.planning = PlanningMap(cfg, core.grid, core.map, core.logodds)  # planner.map.kind
        ccd = cfg.ccd
        self.backlog = ReadingBacklog(core, max_pending_readings=ccd.max_pending_readings,
                                      max_readings_per_step=ccd.max_readings_per_step,
                                      max_age_s=ccd.max_backlog_age_s, latest_first=ccd.backlog_latest_first)
        self.steps = StepSizer(ccd.max_step_s, ccd.max_readings_per_step)
        self._readings: AsyncInbox | None = None
        self._control: AsyncInbox | None = None
        self._arrival_lock = threading.Lock()  # transport threads (one per link) vs each other and stop
        self._arrived_readings = 0  # by header, under _arrival_lock
        self._stopped = False
        self._step_scheduled = False
        self._asking: dict[str, asyncio.Task] = {}  # per live node: asking for its placements

    # ---- start-up and shutdown ---------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._readings = AsyncInbox(self._loop, self.accept_burst, max_items=self.cfg.ccd.max_pending_batches,
                                    on_overflow=self._on_refused)
        self._control = AsyncInbox(self._loop, self._on_control)
        k = self.keys
        self.bus.subscribe(k.sensors_all, lambda key, payload: self._control.push(PlacementsArrived(key, payload)))
        self.bus.liveliness_subscribe(
            k.nodes_all, lambda key, alive: self._control.push(NodeLiveliness(k.last_segment(key), alive)))
        self._tasks.append(self.guard.supervise("expire", self._expire_loop))
        # a CCD that starts after the nodes learns their placements by asking
        self._spawn(self._ask_placements, k.sensors_all)

    async def stop(self) -> None:
        """Stop the loops; readings still queued, in the inbox or the backlog, are counted as
        dropped, and so are those that arrive later (none go unaccounted)."""
        await self._stop_tasks()
        for task in self._asking.values():
            task.cancel()
        await asyncio.gather(*self._asking.values(), return_exceptions=True)
        with self._arrival_lock:  # from here on a sample is counted by _on_readings_sample itself
            self._stopped = True
            unread = self._readings.close() if self._readings is not None else []  # refusals: _on_refused
            self.backlog.shutdown(unread)
        if self._control is not None:
            self._control.close()
        self._refresh_status()

    # ---- what the navigation service reads --------------------------------------------------------
    @property
    def grid(self):
        return self.core.grid

    @property
    def version(self) -> int:
        return self.core.version

    def sets(self, region: DirtyRegion):
        """What the navigation plans on (``planner.map.kind``): the fuzzy sets, or a baseline's S and U."""
        return self.planning.sets(region)

    def _changed(self, dirty: DirtyRegion, *, urgent: bool = False, step_follows: bool = False) -> None:
        super()._changed(self.planning.widen(dirty), urgent=urgent, step_follows=step_follows)  # binary: whole cells

    def set_robot_discs(self, discs: np.ndarray) -> None:
        self.core.set_robot_discs(discs)

    def status(self) -> CcdStatus:
        return self.core.status(pending=self.pending_readings(), robots=self.robot_ids(),
                                **self.guard.status_fields())

    def pending_readings(self) -> int:
        """Readings (by header) that arrived and are not yet counted by the core."""
        with self._arrival_lock:
            return max(0, self._arrived_readings - self.backlog.counters.readings_out)

    # ---- readings ----------------------------------------------------------------------------------
    def _on_readings_sample(self, key: str, payload: bytes) -> None:
        """Transport thread: count the batch and queue it. After ``stop`` it is counted as
        dropped here (the loop no longer touches the backlog; the lock orders us with it)."""
        batch = (self.keys.last_segment(key), payload)
        with self._arrival_lock:
            self._arrived_readings += peek_reading_count(payload) or 0
            if self._stopped:
                self.backlog.shutdown([batch])
            else:
                self._readings.push(batch)

    def _on_refused(self, batches: list[Batch]) -> None:
        """On the loop: batches the inbox refused at its hard bound (``ccd.max_pending_batches``)."""
        for node_id, payload in batches:
            self.backlog.refuse(node_id, payload)

    def accept_burst(self, batches: list[Batch]) -> None:
        """On the loop: a burst of ``(node_id, payload)`` batches as drained from the transport.
        It joins the backlog (shedding the oldest under overload) and a step is scheduled
        unless one is. Scheduled, not applied here: this drain may run just ahead of a
        navigation pass the previous step woke, and a step applied now would hold that pass
        for its whole length."""
        self.backlog.push(batches, time.monotonic())
        if not self._step_scheduled:
            self._step_scheduled = True
            self._loop.call_soon(self._apply_step)

    def _apply_step(self) -> None:
        """Shed what waited too long, apply one step of about ``ccd.max_step_s``, then yield to
        the loop (queries, expiry, navigation) and continue, so a backlog never stalls it."""
        if self._listeners_owed():  # e.g. expiry's change, whose timer fires behind this step
            self._notify_listeners()  # the pass it wakes runs first, then this step
            self._step_scheduled = True
            self._loop.call_soon(self._apply_step)
            return
        self._step_scheduled = False
        t0 = time.monotonic()
        self.backlog.shed_older_than(t0)
        dirty = self.backlog.step(self.steps.size)
        self.steps.observe(self.backlog.last_step_readings, time.monotonic() - t0)
        more = bool(self.backlog.pending_batches)
        # listeners first: a navigation pass woken here runs before the next step, not after it
        self._changed(dirty, urgent=not more, step_follows=more)  # nothing queued behind: no reason to wait
        if more:
            self._step_scheduled = True
            self._loop.call_soon(self._apply_step)

    # ---- control messages (on the loop) ------------------------------------------------------------
    def _on_control(self, items: list) -> None:
        for msg in items:
            self._handle(msg)

    def _handle(self, msg: object) -> None:
        """One control message; a subclass handles its own types and passes the rest here."""
        if isinstance(msg, PlacementsArrived):
            try:
                ann = SensorAnnouncement.from_bytes(msg.payload)
            except MessageError as err:
                self.guard.count_malformed("sensors")
                log.warning("ignored a malformed sensor announcement: %s", err)
                return
            res = self.core.on_announcement(ann, self.keys.last_segment(msg.key))
            if res.refused is not None:
                self.guard.count_refused("sensors", res.refused)
        elif isinstance(msg, NodeLiveliness):
            if msg.alive:
                self.core.on_node_alive(msg.node_id)
                self._start_asking(msg.node_id)
            else:
                self._changed(self.core.on_node_dead(msg.node_id), urgent=True)
        else:
            log.error("no handler for control message %r", msg)

    def _start_asking(self, node_id: str) -> None:
        task = self._asking.get(node_id)
        if task is None or task.done():
            self._asking[node_id] = asyncio.ensure_future(self._ask_until_answered(node_id))

    def _waiting_for(self, node_id: str) -> bool:
        """The node is alive and the core holds none of its sensors yet (none of its
        announcements was taken)."""
        registry = self.core.registry
        return node_id in registry.alive_nodes and registry.hosted_by(node_id).size == 0

    async def _ask_until_answered(self, node_id: str) -> None:
        """Ask a node that appeared for its placements, and again while it is alive and none
        was taken: one query can miss its deadline on a busy host (``network.query_timeout_s``),
        and a node publishes its placements once, so without this the map would reject all its
        readings (``sensor_not_hosted_by_node``) for as long as it lives. The waits double from
        ``ccd.placement_retry_s[0]`` up to ``[1]``."""
        wait_s, cap_s = self.cfg.ccd.placement_retry_s
        key = self.keys.sensors(node_id)
        try:
            while True:
                await self._loop.run_in_executor(None, self._ask_placements, key)
                await asyncio.sleep(wait_s)  # the replies are handled on the loop meanwhile
                if not self._waiting_for(node_id):
                    return
                log.warning("node %s: no placements taken yet, asking again", node_id)
                wait_s = min(2.0 * wait_s, cap_s)
        finally:
            if self._asking.get(node_id) is asyncio.current_task():
                del self._asking[node_id]

    def _ask_placements(self, selector: str) -> None:
        """Executor: a CCD that starts after the nodes (or a node that just appeared) is asked."""
        for key, payload in self.bus.get(selector, self.cfg.network.query_timeout_s):
            self._control.push(PlacementsArrived(key, payload))

    async def _expire_loop(self) -> None:
        period = self.cfg.ccd.expire_interval_s
        while True:
            await asyncio.sleep(period)
            self._changed(self.core.expire(time.time()))


__all__ = ["MapCoreFeed"]
