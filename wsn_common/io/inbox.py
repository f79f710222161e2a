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
    the item and ``on_overflow(item)`` is called (so the owner can count what it dropped).
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        consumer: Callable[[list], None],
        *,
        max_items: int = 1_000_000,
        on_overflow: Callable[[Any], None] | None = None,
    ) -> None:
        self._loop = loop
        self._consumer = consumer
        self._lock = threading.Lock()
        self._items: list = []
        self._scheduled = False
        self._max = max_items
        self._on_overflow = on_overflow
        self._closed = False

    def push(self, item: Any) -> bool:
        with self._lock:
            if self._closed:
                return False
            if len(self._items) >= self._max:
                full = True
            else:
                full = False
                self._items.append(item)
                schedule = not self._scheduled
                self._scheduled = True
        if full:
            if self._on_overflow is not None:
                self._on_overflow(item)
            return False
        if schedule:
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed during shutdown
                return False
        return True

    def _drain(self) -> None:
        with self._lock:
            items, self._items = self._items, []
            self._scheduled = False
        if items:
            self._consumer(items)

    def close(self) -> list:
        """Stop accepting; return what was still buffered."""
        with self._lock:
            self._closed = True
            items, self._items = self._items, []
        return items
