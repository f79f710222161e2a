"""The CCD's reading backlog, sans-IO: load shedding and accounting between transport and map.

Theory of operation. The transport hands the map service bursts of ``(node_id, payload)``
reading batches faster than the map may be able to apply them. ``ReadingBacklog`` queues them
in arrival order and applies them to a ``MapCore`` in steps of about
``max_readings_per_step`` readings, so the service can yield to its event loop (queries,
expiry, navigation) between steps. Bounds and an order of shedding protect memory and freshness:

- ``max_pending_readings`` (normal overload): beyond it the **oldest** batches are shed, except
  a node's newest queued batch (every node keeps its freshest readings). Fresh
  readings matter more than stale ones, and shedding in order lets the registry advance the
  sequence numbers past them, so the readings shed are counted once, as ``dropped``.
- ``max_age_s`` (latency): batches queued longer than this are shed the same way, oldest first,
  so under a flood the map follows the newest readings and the loop's time goes to liveliness,
  status and plans rather than to a backlog of the past (``shed_older_than``).
- ``latest_first`` (overload, freshness): when a step cannot take everything queued, every
  batch that a newer queued batch of the same *stream* supersedes is shed first (a stream: one
  node's batches over the same sensors, told apart by their headers and first and last sensor
  ids; a node that publishes whole rounds is one stream). So under a flood a step applies the
  newest readings of every sensor, not the oldest that are still within ``max_age_s``: with FIFO
  the readings applied were always about ``max_age_s`` old, and an obstacle reached the map,
  and the plans, that much later. The newest batch of a stream takes its stream's place in the
  queue (that of its oldest batch), so streams are served in turn and none is starved by its
  own newer batches. Shed before the newer batch is applied, the superseded readings advance
  the sequence numbers: they are ``dropped``, never ``lost`` or ``rejected``.
- the transport's hard bound on queued samples (the loop is not draining at all): the
  **newest** batch is refused (``refuse``). Its sequence numbers cannot be taken into account
  (older readings are still queued), so the gap it leaves is counted as ``lost`` as well.

Accounting invariant (checked by tests): every reading pushed or refused, counted by its batch
header, is at any moment either pending here or counted by the core as ``received`` (hence in
exactly one of ``applied``, ``filtered``, ``rejected`` or ``dropped``)::

    counters.readings_in == pending_readings + counters.readings_out

``shutdown`` empties the backlog as ``dropped``, so after it nothing is unaccounted.

``StepSizer`` sizes the steps: the number of readings a step may take so it lasts about a
target time, learned from the steps measured so far (the map's cost per reading depends on the
raster, the cones and the machine's load).
"""

from __future__ import annotations

import collections
import struct
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

from ccd_server.mapping.map_core import MapCore
from wsn_common.protocol import READING_SIZE, READINGS_HEADER_SIZE, peek_reading_count
from wsn_common.regions import DirtyRegion

Batch = tuple[str, bytes]
"""One reading sample: the publishing node's id and the binary batch (``encode_readings``)."""


@dataclass
class BacklogCounters:
    """Readings (by batch header) that entered and left the backlog, and what was shed."""

    readings_in: int = 0    # pushed or refused
    readings_out: int = 0   # counted by the core (applied, filtered, rejected or dropped)
    batches_shed: int = 0   # oldest batches dropped beyond ``max_pending_readings`` or at shutdown
    batches_refused: int = 0  # newest batches refused by the transport's hard bound
    batches_aged: int = 0   # of batches_shed: shed because they waited longer than max_age_s
    batches_superseded: int = 0  # of batches_shed: a newer batch of the same stream was queued (latest_first)


def _count(payload: bytes) -> int:
    return peek_reading_count(payload) or 0


_SENSOR_ID = struct.Struct("<I")  # a record's first field (protocol.READING_DTYPE)


def stream_of(node_id: str, payload: bytes) -> Hashable:
    """The stream a batch belongs to: its node, its reading count and its first and last sensor
    ids, read from the bytes without decoding. Two batches of one stream cover the same sensors
    (a node sends its share, or each tile's part of it, every round), so the newer supersedes the
    older. A batch without a readable header is its node's garbage stream: the newer garbage
    supersedes the older (still counted, as ``malformed_batch``), and a node cannot make its
    garbage unsheddable by varying it."""
    n = _count(payload)
    if n == 0:
        return (node_id,)
    first = _SENSOR_ID.unpack_from(payload, READINGS_HEADER_SIZE)[0]
    last = _SENSOR_ID.unpack_from(payload, READINGS_HEADER_SIZE + (n - 1) * READING_SIZE)[0]
    return (node_id, n, first, last)


class ReadingBacklog:
    """Batches waiting for a ``MapCore``, applied in bounded steps; see the module docstring.

    Parameters
    ----------
    core
        The map the batches are applied to (and the counters they end in).
    max_pending_readings
        Readings (by header) kept queued; beyond it the oldest batches are shed.
    max_readings_per_step
        A step takes whole batches until it holds at least this many readings (a batch is
        never split, so a step takes at least one batch).
    max_age_s
        Batches queued longer than this are shed (``shed_older_than``).
    latest_first
        A step that cannot take everything queued first sheds the superseded batches (see the
        module docstring); off: plain FIFO within the bounds.
    """

    def __init__(self, core: MapCore, *, max_pending_readings: int, max_readings_per_step: int,
                 max_age_s: float = float("inf"), latest_first: bool = False) -> None:
        self.core = core
        self.max_pending_readings = max_pending_readings
        self.max_readings_per_step = max_readings_per_step
        self.max_age_s = max_age_s
        self.latest_first = latest_first
        self.counters = BacklogCounters()
        self._queue: collections.deque[Batch] = collections.deque()
        self._arrived: collections.deque[float] = collections.deque()  # arrival time of each queued batch
        self._queued_readings = 0
        self._per_node: collections.Counter[str] = collections.Counter()  # queued batches by node
        self.last_step_readings = 0  # readings (by header) the last step handed to the core

    @property
    def pending_batches(self) -> int:
        return len(self._queue)

    @property
    def pending_readings(self) -> int:
        """Readings (by header) queued and not yet counted by the core."""
        return self._queued_readings

    @property
    def oldest_arrival(self) -> float | None:
        """When the batch at the head of the queue arrived (the caller's clock), None when empty:
        the oldest, unless ``shed_superseded`` put a stream's newest batch in its stream's place."""
        return self._arrived[0] if self._arrived else None

    def push(self, batches: list[Batch], now: float = 0.0) -> None:
        """A burst joins the queue in arrival order (``now``: its arrival, the caller's clock);
        the oldest batches beyond ``max_pending_readings`` are shed (the newest batch is always
        kept)."""
        for item in batches:
            n = _count(item[1])
            self._queue.append(item)
            self._arrived.append(now)
            self._per_node[item[0]] += 1
            self._queued_readings += n
            self.counters.readings_in += n
        if self._queued_readings > self.max_pending_readings:
            self._shed_while(lambda: self._queued_readings > self.max_pending_readings)

    def shed_older_than(self, now: float) -> int:
        """Shed (as dropped) the batches that arrived more than ``max_age_s`` before ``now``,
        from the head of the queue (oldest first), keeping every node's newest batch; returns
        how many were shed."""
        cutoff = now - self.max_age_s
        if not self._arrived or self._arrived[0] >= cutoff:
            return 0
        shed = self._shed_while(lambda: self._arrived[0] < cutoff)
        self.counters.batches_aged += shed
        return shed

    def _shed_while(self, more: Callable[[], bool]) -> int:
        """Shed from the oldest while ``more()``, but never a node's newest queued batch: under
        a flood every node keeps its latest readings in the map (one node's burst cannot make
        another's evidence expire), and each node's batches still leave in its own order."""
        kept: list[tuple[Batch, float]] = []
        shed: list[Batch] = []
        while self._queue and more():
            node_id = self._queue[0][0]
            if self._per_node[node_id] == 1:
                kept.append((self._queue.popleft(), self._arrived.popleft()))
                continue
            shed.append(self._pop_oldest())
        for item, t in reversed(kept):
            self._queue.appendleft(item)
            self._arrived.appendleft(t)
        self._drop(shed)
        return len(shed)

    def shed_superseded(self) -> int:
        """Shed (as dropped) every queued batch a newer queued batch of its stream (``stream_of``)
        supersedes; each stream's newest batch moves to its stream's place in the queue (that of
        its oldest batch), so the streams keep their turn. Returns how many were shed."""
        streams = [stream_of(node_id, payload) for node_id, payload in self._queue]
        newest = {key: i for i, key in enumerate(streams)}  # the last index of every stream
        if len(newest) == len(streams):
            return 0
        items, arrived = list(self._queue), list(self._arrived)
        order: list[int] = []  # the kept batches, in the order of their streams' oldest batch
        shed: list[Batch] = []
        seen: set[Hashable] = set()
        for i, key in enumerate(streams):
            if key not in seen:
                seen.add(key)
                order.append(newest[key])
            if newest[key] != i:
                shed.append(items[i])
        self._queue = collections.deque(items[i] for i in order)
        self._arrived = collections.deque(arrived[i] for i in order)
        for node_id, payload in shed:
            self._drop_node_count(node_id)
            self._queued_readings -= _count(payload)
        self.counters.batches_superseded += len(shed)
        self._drop(shed)  # oldest first, before the newer batches are applied
        return len(shed)

    def refuse(self, node_id: str, payload: bytes) -> None:
        """A batch the transport could not even queue (newer than everything pending): dropped,
        its sequence numbers not taken into account (the gap shows as ``lost`` later)."""
        self.counters.readings_in += _count(payload)
        self.counters.batches_refused += 1
        self._through_core(lambda: self.core.drop_batch(node_id, payload, advance_seq=False))

    def step(self, max_readings: int | None = None) -> DirtyRegion:
        """Apply the oldest batches, about ``max_readings`` readings (at most, and by default,
        ``max_readings_per_step``); the map's change. With ``latest_first``, a step that cannot
        take everything first sheds the superseded batches (``shed_superseded``)."""
        limit = self.max_readings_per_step if max_readings is None else min(max_readings, self.max_readings_per_step)
        if self.latest_first and self._queued_readings > limit:
            self.shed_superseded()
        head: list[Batch] = []
        n = 0
        while self._queue and n < limit:
            item = self._queue.popleft()
            self._arrived.popleft()
            self._drop_node_count(item[0])
            head.append(item)
            n += _count(item[1])
        self._queued_readings -= n
        self.last_step_readings = n  # what the step sizer learns from (not what was shed before it)
        return self._through_core(lambda: self.core.on_batches(head))

    def shutdown(self, unread: Sequence[Batch] = ()) -> None:
        """The service stops: ``unread`` (still in the transport's buffer) and everything
        pending are counted as dropped, so no reading is left unaccounted."""
        for item in unread:
            self.counters.readings_in += _count(item[1])
            self._queue.append(item)
            self._arrived.append(float("inf"))
            self._per_node[item[0]] += 1
            self._queued_readings += _count(item[1])
        self._drop([self._pop_oldest() for _ in range(len(self._queue))])

    def _pop_oldest(self) -> Batch:
        item = self._queue.popleft()
        self._arrived.popleft()
        self._drop_node_count(item[0])
        self._queued_readings -= _count(item[1])
        return item

    def _drop(self, shed: list[Batch]) -> None:
        """Count ``shed`` (oldest first) as dropped, node by node (cheap: a flood sheds
        thousands of batches a second). Only the newest shed batch of each stream advances the
        sequence numbers (the registry keeps a sensor's highest, so the older ones would not
        move it): the others are counted from their headers, without decoding. Every shed batch
        is older than anything of its stream still queued, so nothing applied later is counted
        as lost or rejected as stale."""
        if not shed:
            return
        self.counters.batches_shed += len(shed)
        newest: dict[Hashable, int] = {}
        for i, (node_id, payload) in enumerate(shed):
            newest[stream_of(node_id, payload)] = i
        advancing = set(newest.values())
        by_node: dict[str, tuple[list[bytes], list[bytes]]] = {}
        for i, (node_id, payload) in enumerate(shed):
            by_node.setdefault(node_id, ([], []))[i in advancing].append(payload)
        for node_id, (counted, advance) in by_node.items():
            if counted:
                self._through_core(lambda: self.core.drop_batches(node_id, counted, advance_seq=False))
            self._through_core(lambda: self.core.drop_batches(node_id, advance))  # never empty

    def _drop_node_count(self, node_id: str) -> None:
        left = self._per_node[node_id] - 1
        if left:
            self._per_node[node_id] = left
        else:
            del self._per_node[node_id]

    def _through_core(self, fn):
        before = self.core.counters.received
        out = fn()
        self.counters.readings_out += self.core.counters.received - before
        return out


class StepSizer:
    """How many readings the next step may take so that it lasts about ``target_s``.

    The cost per reading is an exponential average over the steps measured (``observe``); a
    step may grow at most ``growth`` times over the previous size, so one cheap little step
    (fixed costs dominate it) cannot make the next one huge. Sizes stay within
    ``[1, max_readings]``; the first step takes ``initial``."""

    def __init__(self, target_s: float, max_readings: int, *, initial: int = 1000,
                 smoothing: float = 0.3, growth: float = 2.0) -> None:
        self.target_s = target_s
        self.max_readings = max_readings
        self.smoothing = smoothing
        self.growth = growth
        self._size = max(1, min(initial, max_readings))
        self._s_per_reading: float | None = None

    @property
    def size(self) -> int:
        return self._size

    def observe(self, readings: int, seconds: float) -> None:
        """A step of ``readings`` took ``seconds``: update the cost and the next size."""
        if readings <= 0:
            return
        cost = max(seconds, 0.0) / readings
        a = self.smoothing
        self._s_per_reading = cost if self._s_per_reading is None else (1 - a) * self._s_per_reading + a * cost
        ideal = self.target_s / self._s_per_reading if self._s_per_reading > 0 else float(self.max_readings)
        self._size = int(max(1, min(ideal, self.max_readings, self._size * self.growth)))


__all__ = ["Batch", "BacklogCounters", "ReadingBacklog", "StepSizer", "stream_of"]
