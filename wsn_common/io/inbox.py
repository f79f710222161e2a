"""The bridge from transport threads into asyncio: one drain per burst.

zenoh-python 1.x has no asyncio API; callbacks run on Zenoh's own threads. ``AsyncInbox``
buffers items under a lock in the callback and schedules **one** drain per burst on the event
loop, handing the consumer a list: a ``call_soon_threadsafe`` per sample is about half as fast
on this kind of machine (``docs/ZENOH.md``).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import Any


class AsyncInbox:
    """Thread-safe buffer drained on the event loop, one drain per burst.

    ``push`` is called from Zenoh threads; ``consumer(items)`` runs on the loop with everything
    buffered since the previous drain. ``max_items`` bounds memory: beyond it ``push`` refuses
    the item and keeps it aside; ``on_overflow(refused)`` then runs **on the loop**, in the next
    drain (before the consumer) or in ``close``. Handing refusals over in the drain, not from
    the transport thread, means none can be left behind when the last drain has already run
    (the owner counts each exactly once, and never from two threads at once).
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        consumer: Callable[[list], None],
        *,
        max_items: int = 1_000_000,
        on_overflow: Callable[[list], None] | None = None,
    ) -> None:
        self._loop = loop
        self._consumer = consumer
        self._lock = threading.Lock()
        self._items: list = []
        self._refused: list = []
        self._scheduled = False
        self._max = max_items
        self._on_overflow = on_overflow
        self._closed = False

    def push(self, item: Any) -> bool:
        """Queue ``item``; False if it was refused (full: it reaches ``on_overflow``) or the
        inbox is closed (then nobody will ever see it)."""
        with self._lock:
            if self._closed:
                return False
            full = len(self._items) >= self._max
            if full:
                if self._on_overflow is not None:
                    self._refused.append(item)
            else:
                self._items.append(item)
            schedule = not self._scheduled
            self._scheduled = True
        if schedule:
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed during shutdown: close() still returns the items
                pass
        return not full

    def _drain(self) -> None:
        with self._lock:
            items, self._items = self._items, []
            refused, self._refused = self._refused, []
            self._scheduled = False
        if refused and self._on_overflow is not None:
            self._on_overflow(refused)
        if items:
            self._consumer(items)

    def close(self) -> list:
        """Stop accepting; hand refused items to ``on_overflow`` and return what was still
        buffered (on the loop)."""
        with self._lock:
            self._closed = True
            items, self._items = self._items, []
            refused, self._refused = self._refused, []
        if refused and self._on_overflow is not None:
            self._on_overflow(refused)
        return items
