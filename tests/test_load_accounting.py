"""Issue 12, case 4: exact accounting under a flood, under shedding and at shutdown.

Every reading a node sent is, at the CCD, exactly one of applied, filtered, rejected, dropped or
pending, including batches the inbox refused, batches shed for age, batches still in flight in
the inbox when the service stops, and samples that arrive after it stopped. Over real Zenoh
two nodes publish on two links, so the CCD's subscriber callback runs on two threads at once.
"""

from __future__ import annotations

import asyncio
import threading
import time
import types

import numpy as np
import pytest

from ccd_server.service.map_service import MapService
from wsn_common.io.inbox import AsyncInbox
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import CcdStatus, peek_reading_count

from conftest import wait_for
from memory_ccd import PlayedNode, played_map_service
from test_map_service import small_cfg


def accounted(st: CcdStatus) -> int:
    return (st.readings_applied + st.readings_filtered + st.readings_rejected + st.readings_dropped
            + st.readings_pending)


class Flooder:
    """A played node on a real Zenoh session publishing rounds as fast as it can, on a thread."""

    def __init__(self, cfg, bus: Bus, node_id: str, positions) -> None:
        self.node = PlayedNode(cfg, types.SimpleNamespace(bus=lambda: bus), node_id, positions=positions)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"flood-{node_id}", daemon=True)

    def start(self) -> None:
        self.node.start()

    def flood(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            payload = self.node.round(time.time(), range_m=float("nan"))
            self.node.put(payload)
            self.sent += peek_reading_count(payload)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)


async def test_inbox_refusals_are_handed_over_on_the_loop_exactly_once():
    """Many threads push into a small inbox while the loop is slow: consumed + refused +
    left at close == pushed, and refusals reach the owner on the loop thread only."""
    loop = asyncio.get_running_loop()
    got, refused, threads_seen = [], [], set()

    def consume(items):
        time.sleep(0.001)  # a slow consumer: the inbox fills up
        got.extend(items)

    def overflow(items):
        threads_seen.add(threading.get_ident())
        refused.extend(items)

    inbox = AsyncInbox(loop, consume, max_items=20, on_overflow=overflow)
    pushed = [0] * 4

    def pusher(k: int) -> None:
        for i in range(3000):
            inbox.push((k, i))
            pushed[k] += 1
    workers = [threading.Thread(target=pusher, args=(k,)) for k in range(4)]
    for w in workers:
        w.start()
    while any(w.is_alive() for w in workers):
        await asyncio.sleep(0.001)
    left = inbox.close()
    assert inbox.push(("late", 0)) is False
    await asyncio.sleep(0.01)
    assert refused, "the bound was never reached: the test proves nothing"
    assert threads_seen == {threading.get_ident()}
    everything = got + refused + left
    assert len(everything) == sum(pushed) == 12_000 and len(set(everything)) == 12_000


async def test_memory_flood_stop_mid_burst_and_late_samples_are_all_accounted():
    cfg = small_cfg(ccd={"max_pending_readings": 300, "max_pending_batches": 8, "max_readings_per_step": 64})
    async with played_map_service(cfg) as (net, service, node):  # its own stop again at the end: a no-op
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        sent = 0
        for k in range(200):  # the loop does not run meanwhile: the inbox refuses beyond 8
            node.put(node.round(time.time()))
            sent += 64
        net.settle()
        await asyncio.sleep(0)  # one drain, one step: most are still queued when it stops
        await service.stop()
        for k in range(5):  # arrive after the stop
            node.put(node.round(time.time()))
            sent += 64
        net.settle()
        st = service.status()
        assert service.backlog.counters.batches_refused > 0 and service.backlog.counters.batches_shed > 0
        assert st.readings_pending == 0 and st.readings_received == sent
        assert accounted(st) == sent and st.readings_lost == 0


@pytest.mark.timeout(60)
async def test_zenoh_flood_from_two_links_stop_while_flooding_is_exact(endpoint):
    """The flood test of the issue: two nodes on their own links flood a CCD that sheds
    (backlog and age bound); the CCD stops while they still publish; then they stop. Every
    reading sent is accounted for, exactly, with nothing lost in transit."""
    cfg = small_cfg(ccd={"max_pending_readings": 2000, "max_backlog_age_s": 0.05})
    ccd_bus = Bus.open(cfg.network, listen=[endpoint], connect=[])
    service = MapService(cfg, ccd_bus)
    await service.start()
    peers = [Bus.open(cfg.network, connect=[endpoint]) for _ in range(2)]
    nodes = [Flooder(cfg, peers[0], "n0", np.arange(0, 32)), Flooder(cfg, peers[1], "n1", np.arange(32, 64))]
    try:
        for n in nodes:
            n.start()
        await wait_for(lambda: service.status().sensors_alive == 64, timeout_s=10, what="placements")
        for n in nodes:
            n.flood()
        await asyncio.sleep(1.5)
        await service.stop()      # mid-flood: batches in the inbox and the backlog, more coming
        await asyncio.sleep(0.3)  # these arrive after the stop
        for n in nodes:
            n.stop()
        sent = sum(n.sent for n in nodes)

        def settled() -> bool:
            return service.core.counters.received == sent
        await wait_for(settled, timeout_s=20, what=f"all {sent} readings received")
        st = service.status()
        assert st.readings_dropped > 0, "no shedding: the test proves nothing"
        assert st.readings_applied > 0 and st.readings_lost == 0 and st.readings_pending == 0
        assert accounted(st) == sent
    finally:
        for n in nodes:
            n.stop()
        for p in peers:
            p.close()
        ccd_bus.close()
