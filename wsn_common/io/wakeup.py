"""A signal one asyncio task awaits with a timeout and another wakes, in one loop turn.

``asyncio.wait_for(event.wait(), timeout)`` wraps the wait in a task of its own, so the waiter
runs two loop turns after ``set``; under a reading flood each turn can hold a step of readings
(``ccd.max_step_s``). Awaiting a bare future costs one. Used by the navigation loop (woken by a
map change) and a tile worker's publisher (woken by a change after a quiet interval).
"""

from __future__ import annotations

import asyncio


class Wakeup:
    """``set()`` from the loop wakes the task in ``wait(timeout_s)``; a ``set`` while nobody
    waits is kept until the next ``wait`` (or ``clear``)."""

    def __init__(self) -> None:
        self._set = False
        self._fut: asyncio.Future | None = None

    def set(self) -> None:
        self._set = True
        if self._fut is not None and not self._fut.done():
            self._fut.set_result(None)

    def clear(self) -> None:
        self._set = False

    async def wait(self, timeout_s: float) -> None:
        """Until ``set`` (at once if it already was) or ``timeout_s``; clears the signal."""
        if not self._set:
            loop = asyncio.get_running_loop()
            fut = self._fut = loop.create_future()
            timer = loop.call_later(timeout_s, lambda: fut.done() or fut.set_result(None))
            try:
                await fut
            finally:
                timer.cancel()
                self._fut = None
        self._set = False


__all__ = ["Wakeup"]
