"""Issue 12, case 3: load does not make the CCD drop healthy nodes.

A node is dropped when its Zenoh link goes: the lease expires because the CCD's receive thread
read nothing for ``network.lease_s`` (it waits for the GIL inside our callback while the loop
holds it), or a publisher blocked longer than ``network.block_wait_before_close_s`` closes its
link. So the CCD's loop must stay responsive under a flood (it applies readings in steps of
about ``ccd.max_step_s`` and sheds the rest), and the Zenoh settings must leave room for the
GIL-holding stretches a loaded machine still has (a long kernel, a plan, a map build).
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from numba import njit

from ccd_server.service.map_service import MapService
from wsn_common.config import NetworkConfig
from wsn_common.io.zenoh_bus import Bus, zenoh_config

from conftest import wait_for
from test_load_accounting import Flooder
from test_map_service import small_cfg


@njit(cache=False)
def _spin(n: int) -> float:  # holds the GIL, as a numba kernel without nogil does
    x = 0.0
    for i in range(n):
        x += (i % 7) * 1e-9
    return x


def gil_stall(seconds: float) -> None:
    """Hold the GIL for about ``seconds`` (calibrated once)."""
    if not hasattr(gil_stall, "per_s"):
        _spin(10)
        t = time.perf_counter()
        _spin(20_000_000)
        gil_stall.per_s = 20_000_000 / max(time.perf_counter() - t, 1e-6)
    _spin(int(gil_stall.per_s * seconds))


def test_zenoh_gets_the_lease_keep_alive_and_block_timeout_of_the_config():
    net = NetworkConfig(lease_s=2.5, keep_alive=8, block_wait_before_close_s=30.0)
    conf = zenoh_config(net)
    assert conf.get_json("transport/link/tx/lease") == "2500"
    assert conf.get_json("transport/link/tx/keep_alive") == "8"
    assert conf.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close") == "30000000"


@pytest.mark.timeout(90)
async def test_a_flooded_and_stalled_ccd_keeps_its_healthy_nodes(endpoint):
    """Two nodes flood a CCD (on two links) whose loop also stalls with the GIL held, as a
    long plan or map build does: the loop stays responsive between stalls, the CCD sheds
    readings (counted), and no node is ever declared dead."""
    cfg = small_cfg(area={"width_m": 2.0, "height_m": 2.0, "cell_m": 0.25, "resolution_m": 0.01})
    ccd_bus = Bus.open(cfg.network, listen=[endpoint], connect=[])
    service = MapService(cfg, ccd_bus)
    dead: list[str] = []
    real_dead = service.core.on_node_dead

    def spy(node_id: str):
        dead.append(node_id)
        return real_dead(node_id)
    service.core.on_node_dead = spy
    await service.start()
    n = len(service.core.sensors)
    peers = [Bus.open(cfg.network, connect=[endpoint]) for _ in range(2)]
    nodes = [Flooder(cfg, peers[0], "n0", np.arange(0, n // 2)), Flooder(cfg, peers[1], "n1", np.arange(n // 2, n))]
    gil_stall(0.01)  # calibrate (and compile) before the clock starts
    try:
        for node in nodes:
            node.start()
        await wait_for(lambda: service.status().sensors_alive == n, timeout_s=15, what="placements")
        for node in nodes:
            node.flood()
        lags, alive = [], []
        t_end = time.monotonic() + 4.0
        k = 0
        while time.monotonic() < t_end:
            t = time.monotonic()
            await asyncio.sleep(0.01)
            lags.append(time.monotonic() - t - 0.01)
            alive.append(service.status().nodes_alive)
            k += 1
            if k % 100 == 0:  # about every second: a stall at 60 % of the lease
                gil_stall(0.6 * cfg.network.lease_s)
        st = service.status()
        assert st.readings_dropped > 0, "the CCD kept up: not a flood, the test proves nothing"
        assert dead == [] and min(alive) == 2
        lags.sort()
        # loose (a shared 2-core machine): the loop turns over well within the lease between stalls
        assert lags[len(lags) // 2] < 0.25 and lags[int(0.9 * len(lags))] < 0.5, f"loop lag tail {lags[-5:]}"
    finally:
        for node in nodes:
            node.stop()
        await service.stop()
        for p in peers:
            p.close()
        ccd_bus.close()
