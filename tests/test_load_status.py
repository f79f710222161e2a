"""Issue 12, case 5: ``ccd/status`` keeps answering while readings flood in.

A status query waits at most ``ccd.status_fresh_wait_s`` for the loop and otherwise gets the
snapshot the loop refreshes every ``ccd.status_refresh_s``: a busy loop delays the snapshot's
freshness, never the reply. The latencies here are asserted loosely (the machine is shared);
``benchmarks/bench_load.py`` measures the real numbers.
"""

from __future__ import annotations

import asyncio
import statistics
import time

import numpy as np
import pytest

from ccd_server.service.map_service import MapService
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import CcdStatus, Keys

from conftest import wait_for
from memory_ccd import played_map_service
from test_load_accounting import Flooder
from test_map_service import small_cfg


def timed_status(bus, key: str, timeout_s: float = 5.0) -> tuple[float, CcdStatus | None]:
    t = time.perf_counter()
    replies = bus.get(key, timeout_s)
    dt = time.perf_counter() - t
    return dt, (CcdStatus.from_bytes(replies[0][1]) if replies else None)


async def test_a_blocked_loop_still_answers_status_at_once_from_the_snapshot():
    cfg = small_cfg()
    async with played_map_service(cfg) as (net, service, node):
        peer = net.bus()
        loop = asyncio.get_running_loop()
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        node.put(node.round(time.time()))
        net.settle()
        await wait_for(lambda: service.status().readings_applied == 64, what="one round applied")
        # an idle loop answers fresh
        dt, st = await loop.run_in_executor(None, timed_status, peer, Keys().ccd_status)
        assert st is not None and st.readings_applied == 64
        await asyncio.sleep(2 * cfg.ccd.status_refresh_s)
        # now the loop is stuck in one long callback (a huge burst, a slow map build)
        query = loop.run_in_executor(None, timed_status, peer, Keys().ccd_status)
        await asyncio.sleep(0.02)
        time.sleep(0.8)
        dt, st = await query
        assert st is not None and st.readings_applied == 64 and st.sensors_alive == 64
        assert dt < 0.4, f"status waited {dt:.3f} s behind the blocked loop"


@pytest.mark.timeout(60)
async def test_status_latency_under_a_reading_flood_stays_low(endpoint):
    cfg = small_cfg()
    ccd_bus = Bus.open(cfg.network, listen=[endpoint], connect=[])
    service = MapService(cfg, ccd_bus)
    await service.start()
    peers = [Bus.open(cfg.network, connect=[endpoint]) for _ in range(3)]
    nodes = [Flooder(cfg, peers[0], "n0", np.arange(0, 32)), Flooder(cfg, peers[1], "n1", np.arange(32, 64))]
    loop = asyncio.get_running_loop()
    try:
        for n in nodes:
            n.start()
        await wait_for(lambda: service.status().sensors_alive == 64, timeout_s=10, what="placements")
        for n in nodes:
            n.flood()
        await asyncio.sleep(0.3)

        def probe() -> list[float]:
            out = []
            for _ in range(40):
                dt, st = timed_status(peers[2], Keys().ccd_status)
                assert st is not None, "status did not answer under the flood"
                out.append(dt)
                time.sleep(0.02)
            return out
        lat = await loop.run_in_executor(None, probe)
        assert service.core.counters.received > 0
        assert statistics.median(lat) < 0.1 and max(lat) < 1.0, f"status latencies {sorted(lat)[-5:]}"
    finally:
        for n in nodes:
            n.stop()
        await service.stop()
        for p in peers:
            p.close()
        ccd_bus.close()
