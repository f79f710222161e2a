"""``Wakeup``: a task waiting with a timeout is woken by ``set`` within one loop turn."""

from __future__ import annotations

import asyncio
import time

from wsn_common.io.wakeup import Wakeup


async def test_a_set_before_the_wait_returns_at_once_and_is_consumed():
    w = Wakeup()
    w.set()
    t0 = time.monotonic()
    await w.wait(1.0)
    assert time.monotonic() - t0 < 0.05
    t0 = time.monotonic()
    await w.wait(0.05)  # consumed: this one times out
    assert time.monotonic() - t0 >= 0.04


async def test_a_set_wakes_the_waiter_in_one_loop_turn():
    w = Wakeup()
    loop = asyncio.get_running_loop()
    order: list[str] = []

    async def waiter():
        await w.wait(5.0)
        order.append("woken")

    task = asyncio.ensure_future(waiter())
    await asyncio.sleep(0)  # the waiter is waiting now
    w.set()
    loop.call_soon(order.append, "next callback")  # queued after the wake-up
    await task
    assert order == ["woken", "next callback"]


async def test_clear_forgets_an_earlier_set():
    w = Wakeup()
    w.set()
    w.clear()
    t0 = time.monotonic()
    await w.wait(0.05)
    assert time.monotonic() - t0 >= 0.04
