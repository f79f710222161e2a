"""An in-process network with the ``Transport`` interface: shells tested without Zenoh.

``MemoryNetwork`` is the wire; each ``MemoryBus`` joined to it is one process's session. Like
Zenoh, every callback (subscriber, queryable, liveliness) runs on a transport thread, never on
the publisher's: one dispatcher thread per network delivers samples and liveliness changes in
publication order, and each query's handlers run on a thread of their own, so a handler may
block (as the CCD's queryables do while they wait for the event loop) without stalling
delivery. ``settle()`` waits until everything published so far has been delivered, which makes
tests deterministic without sleeps.

Closing a bus is a crash as far as its peers can tell: its tokens vanish (liveliness subscribers
see ``alive=False``) and it receives nothing more.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from wsn_common.io.keyexpr import intersects
from wsn_common.io.transport import QueryHandler

log = logging.getLogger("wsn_common.memory_bus")


@dataclass(eq=False)
class _Decl:
    """One declaration (subscriber, queryable, liveliness subscriber or token) of a bus."""

    bus: "MemoryBus"
    key: str
    callback: Callable | None = None
    network: "MemoryNetwork | None" = field(default=None, repr=False)

    def undeclare(self) -> None:
        if self.network is not None:
            self.network._undeclare(self)


@dataclass(eq=False)
class MemoryPublisher:
    """A declared publisher of a ``MemoryBus``: ``put`` publishes on its key."""

    bus: "MemoryBus"
    key: str

    def put(self, payload: bytes) -> None:
        self.bus.put(self.key, payload)

    def undeclare(self) -> None:
        pass


class MemoryNetwork:
    """The shared medium of a set of ``MemoryBus`` sessions (one per simulated process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[_Decl] = []
        self._queryables: list[_Decl] = []
        self._live_subs: list[_Decl] = []
        self._tokens: list[_Decl] = []
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._idle = threading.Condition(self._lock)
        self._in_flight = 0  # queued or running deliveries
        self.published = 0  # samples published on this network (all buses)
        self._thread = threading.Thread(target=self._deliver, name="memory-bus", daemon=True)
        self._thread.start()

    def bus(self) -> "MemoryBus":
        """A new session on this network."""
        return MemoryBus(self)

    # ---- delivery -------------------------------------------------------------------------
    def _enqueue(self, fn: Callable, *args) -> None:
        with self._lock:
            self._in_flight += 1
        self._queue.put((fn, args))

    def _deliver(self) -> None:
        while True:
            fn, args = self._queue.get()
            if fn is None:
                return
            try:
                fn(*args)
            except Exception:  # a subscriber's bug must not stop the network (Zenoh logs it too)
                log.exception("memory bus callback failed")
            finally:
                with self._lock:
                    self._in_flight -= 1
                    if self._in_flight == 0:
                        self._idle.notify_all()

    def settle(self, timeout_s: float = 5.0) -> None:
        """Wait until every sample and liveliness change published so far was delivered."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._in_flight:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"memory bus still busy after {timeout_s} s")
                self._idle.wait(left)

    def close(self) -> None:
        """Stop the dispatcher thread (after what is queued)."""
        self._queue.put((None, ()))
        self._thread.join(timeout=5.0)

    # ---- declarations ------------------------------------------------------------------------
    def _declare(self, table: list[_Decl], decl: _Decl) -> _Decl:
        decl.network = self
        with self._lock:
            table.append(decl)
        return decl

    def _undeclare(self, decl: _Decl) -> None:
        with self._lock:
            for table in (self._subs, self._queryables, self._live_subs):
                if decl in table:
                    table.remove(decl)
                    return
            if decl not in self._tokens:
                return
            self._tokens.remove(decl)
            watchers = [s for s in self._live_subs if intersects(s.key, decl.key)]
        for s in watchers:
            self._enqueue(s.callback, decl.key, False)

    def _publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.published += 1
            targets = [s for s in self._subs if not s.bus.closed and intersects(s.key, key)]
        for s in targets:
            self._enqueue(s.callback, key, bytes(payload))

    def _token(self, decl: _Decl) -> _Decl:
        with self._lock:
            decl.network = self
            self._tokens.append(decl)
            watchers = [s for s in self._live_subs if intersects(s.key, decl.key)]
        for s in watchers:
            self._enqueue(s.callback, decl.key, True)
        return decl

    def _live_subscribe(self, decl: _Decl, history: bool) -> _Decl:
        with self._lock:
            decl.network = self
            self._live_subs.append(decl)
            present = [t.key for t in self._tokens if intersects(decl.key, t.key)] if history else []
        for key in present:
            self._enqueue(decl.callback, key, True)
        return decl

    def _query(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        key, _, params = selector.partition("?")
        with self._lock:
            targets = [q for q in self._queryables if not q.bus.closed and intersects(q.key, key)]
        replies: list[tuple[str, bytes]] = []
        done = threading.Lock()

        def answer(q: _Decl) -> None:
            try:
                result = q.callback(q.key, params)
            except Exception:
                log.exception("memory bus queryable failed")
                return
            if result is not None:
                with done:
                    replies.append((q.key, bytes(result[0])))

        threads = [threading.Thread(target=answer, args=(q,), daemon=True) for q in targets]
        for t in threads:
            t.start()
        deadline = time.monotonic() + timeout_s
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        with done:
            return list(replies)

    def _leave(self, bus: "MemoryBus") -> None:
        with self._lock:
            for table in (self._subs, self._queryables, self._live_subs):
                table[:] = [d for d in table if d.bus is not bus]
            gone = [t for t in self._tokens if t.bus is bus]
            self._tokens = [t for t in self._tokens if t.bus is not bus]
            events = [(s, t.key) for t in gone for s in self._live_subs if intersects(s.key, t.key)]
        for s, key in events:
            self._enqueue(s.callback, key, False)


class MemoryBus:
    """One session on a ``MemoryNetwork``; implements ``wsn_common.io.transport.Transport``."""

    def __init__(self, network: MemoryNetwork) -> None:
        self.network = network
        self.closed = False

    def publisher(self, key: str, *, command: bool = False, json_payload: bool = False) -> MemoryPublisher:
        return MemoryPublisher(self, key)

    def put(self, key: str, payload: bytes, *, json_payload: bool = True, command: bool = False) -> None:
        if not self.closed:
            self.network._publish(key, payload)

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> _Decl:
        return self.network._declare(self.network._subs, _Decl(self, key, callback))

    def queryable(self, key: str, handler: QueryHandler) -> _Decl:
        return self.network._declare(self.network._queryables, _Decl(self, key, handler))

    def get(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        if self.closed:
            return []
        return self.network._query(selector, timeout_s)

    def token(self, key: str) -> _Decl:
        return self.network._token(_Decl(self, key))

    def liveliness_subscribe(self, key: str, callback: Callable[[str, bool], None], *,
                             history: bool = True) -> _Decl:
        return self.network._live_subscribe(_Decl(self, key, callback), history)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.network._leave(self)

    def __enter__(self) -> "MemoryBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
