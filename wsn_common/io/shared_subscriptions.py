"""A ``Transport`` whose subscriptions to the same key share one subscription of the transport
under it.

Why: many clients in one process (the warehouse's 20 simulated robots, each a ``RobotLink``)
each subscribe to every robot's pose. On Zenoh that is one Python callback per subscriber per
sample: 20 x 400 poses/s = 8,000 callbacks a second on Zenoh's threads, whose GIL hand-offs made
each of the robots' own pose publications wait ~1 ms (cProfile of a live run). Here a key is
subscribed once and each sample is handed to the callbacks in the order they subscribed, on the
same transport thread. Everything else passes through unchanged.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from wsn_common.io.transport import Handle, Publisher, QueryHandler, Transport

Callback = Callable[[str, bytes], None]


class _Shared:
    """One subscription underneath and the callbacks that share it (copied on change: the
    transport thread reads the tuple without the lock)."""

    def __init__(self) -> None:
        self.callbacks: tuple[Callback, ...] = ()
        self.handle: Handle | None = None

    def __call__(self, key: str, payload: bytes) -> None:
        for cb in self.callbacks:
            cb(key, payload)


class _SharedHandle:
    def __init__(self, owner: SharedSubscriptions, key: str, callback: Callback) -> None:
        self._owner, self._key, self._callback = owner, key, callback
        self._done = False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._owner._drop(self._key, self._callback)


class SharedSubscriptions:
    """``Transport`` over ``inner``: ``subscribe`` shares one underlying subscription per key
    expression (exactly the same string); ``close`` closes ``inner``."""

    def __init__(self, inner: Transport) -> None:
        self.inner = inner
        self._lock = threading.Lock()
        self._shared: dict[str, _Shared] = {}

    def subscribe(self, key: str, callback: Callback) -> Handle:
        with self._lock:
            shared = self._shared.get(key)
            if shared is None:
                shared = self._shared[key] = _Shared()
            shared.callbacks = (*shared.callbacks, callback)
            if shared.handle is None:
                shared.handle = self.inner.subscribe(key, shared)
        return _SharedHandle(self, key, callback)

    def _drop(self, key: str, callback: Callback) -> None:
        with self._lock:
            shared = self._shared.get(key)
            if shared is None:
                return
            left = list(shared.callbacks)
            if callback in left:
                left.remove(callback)
            shared.callbacks = tuple(left)
            if left:
                return
            del self._shared[key]
            handle = shared.handle
        if handle is not None:
            handle.undeclare()

    def publisher(self, key: str, *, command: bool = False, json_payload: bool = False) -> Publisher:
        return self.inner.publisher(key, command=command, json_payload=json_payload)

    def put(self, key: str, payload: bytes, *, json_payload: bool = True, command: bool = False) -> None:
        self.inner.put(key, payload, json_payload=json_payload, command=command)

    def queryable(self, key: str, handler: QueryHandler) -> Handle:
        return self.inner.queryable(key, handler)

    def get(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        return self.inner.get(selector, timeout_s)

    def token(self, key: str) -> Handle:
        return self.inner.token(key)

    def liveliness_subscribe(self, key: str, callback: Callable[[str, bool], None], *,
                             history: bool = True) -> Handle:
        return self.inner.liveliness_subscribe(key, callback, history=history)

    def close(self) -> None:
        self.inner.close()


__all__ = ["SharedSubscriptions"]
