"""The whole-map service over ``MemoryNetwork``: placements and readings in, map, status,
updates and the untiled announcement out; accounting under overload and at shutdown."""

from __future__ import annotations

import io
import time

import numpy as np

from ccd_server.mapping.fuzzy_map import FuzzyMap
from ccd_server.service.map_service import MapService
from wsn_common.geometry import Grid
from wsn_common.protocol import CcdStatus, Keys, MapUpdate, Tiling, decode_readings
from wsn_common.regions import DirtyRegion

from conftest import wait_for
from memory_ccd import PlayedNode, query
from test_map_service import small_cfg


async def start(cfg, network) -> tuple[MapService, object]:
    service = MapService(cfg, network.bus())
    await service.start()
    return service, network.bus()


async def status(peer) -> CcdStatus:
    return CcdStatus.from_bytes(await query(peer, Keys().ccd_status))


def balanced(st: CcdStatus) -> bool:
    return st.readings_received == (st.readings_applied + st.readings_filtered + st.readings_rejected
                                    + st.readings_dropped)


async def test_readings_in_map_status_and_updates_out(network):
    cfg = small_cfg()
    service, peer = await start(cfg, network)
    updates: list[MapUpdate] = []
    peer.subscribe(Keys().ccd_map_updates, lambda key, p: updates.append(MapUpdate.from_bytes(p)))
    node = PlayedNode(cfg, network)
    node.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        tiling = Tiling.from_bytes(await query(peer, Keys().ccd_tiling))
        assert tiling.spec == "1x1" and tiling.tiles == [] and tiling.raster_shape == list(service.grid.shape)
        now = time.time()
        sent = [node.round(now + 0.05 * k) for k in range(10)]
        for payload in sent:
            node.put(payload)
        network.settle()
        await wait_for(lambda: service.status().readings_received == 640, what="all readings counted")
        grid = Grid.from_config(cfg.area)
        offline = FuzzyMap(grid, node.sensors, cfg.sensor_model, cfg.aggregation)
        for payload in sent:
            rec = decode_readings(payload)
            offline.apply(node.sensors.index_of(rec["sensor_id"].astype(np.int64)), rec["range_m"].astype(float),
                          rec["stamp"])
        with np.load(io.BytesIO(await query(peer, Keys().ccd_map))) as z:
            live = {k: z[k] for k in z.files}
        ref = offline.sets()
        for name in "EOAISU":
            np.testing.assert_allclose(live[name], getattr(ref, name), atol=1e-9)
        assert int(live["map_version"]) == service.version > 0
        st = await status(peer)
        assert st.readings_applied == 640 and balanced(st)
        assert st.readings_rejected == st.readings_dropped == st.readings_lost == st.readings_pending == 0
        await wait_for(lambda: updates, what="a map update")
        assert updates[-1].shape == list(grid.shape) and updates[-1].map_version > 0
    finally:
        await service.stop()


async def test_a_dead_node_leaves_the_map_indeterminate(network):
    cfg = small_cfg()
    service, peer = await start(cfg, network)
    node = PlayedNode(cfg, network)
    node.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        now = time.time()
        for k in range(5):
            node.put(node.round(now + 0.05 * k, range_m=np.nan))
        network.settle()
        whole = DirtyRegion.full(service.grid.shape)
        await wait_for(lambda: (service.sets(whole).S > 0.5).any(), what="some safe area")
        node.bus.close()
        network.settle()
        await wait_for(lambda: service.status().nodes_alive == 0, what="node declared dead")
        with np.load(io.BytesIO(await query(peer, Keys().ccd_map))) as z:
            assert np.all(z["S"] == 0) and np.all(z["E"] == 0) and np.allclose(z["I"], 1.0)
        st = await status(peer)
        assert st.sensors_alive == 0
    finally:
        await service.stop()


async def test_a_burst_beyond_the_bound_sheds_the_oldest_and_accounts_for_every_reading(network):
    cfg = small_cfg(ccd={"max_pending_readings": 200})
    service, peer = await start(cfg, network)
    node = PlayedNode(cfg, network)
    node.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        now = time.time()
        for k in range(20):  # the loop is busy here: all 20 reach one drain
            node.put(node.round(now + 0.01 * k))
        network.settle()
        await wait_for(lambda: service.status().readings_received == 20 * 64, what="the burst accounted for")
        st = await status(peer)
        assert st.readings_dropped >= 20 * 64 - 200 - 64 > 0
        assert st.readings_applied + st.readings_filtered + st.readings_dropped == 20 * 64
        assert st.readings_rejected == st.readings_lost == st.readings_pending == 0 and balanced(st)
        node.put(node.round(now + 0.3))  # the newest were kept: the next round follows on, no gap
        network.settle()
        await wait_for(lambda: service.status().readings_received == 21 * 64, what="the next round")
        st = await status(peer)
        assert st.readings_lost == st.readings_rejected == 0 and balanced(st)
    finally:
        await service.stop()


async def test_malformed_and_invalid_readings_are_counted_not_fatal(network):
    cfg = small_cfg()
    service, peer = await start(cfg, network)
    node = PlayedNode(cfg, network)
    node.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        good = node.round(time.time())
        node.put(b"garbage")
        node.put(good[:-3])  # readable header, truncated body: its 63 whole records count
        node.put(good, key=Keys().readings("intruder"))  # no such node alive
        network.settle()
        await wait_for(lambda: service.core.counters.batches == 3, what="batches processed")
        st = await status(peer)
        assert st.batches_malformed == 2 and balanced(st)
        assert st.rejected_reasons == {"malformed_batch": 63, "node_not_alive": 64}
    finally:
        await service.stop()


async def test_stopping_accounts_for_the_readings_still_queued(network):
    cfg = small_cfg(ccd={"max_readings_per_step": 1})
    service, peer = await start(cfg, network)
    node = PlayedNode(cfg, network)
    node.start()
    await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
    now = time.time()
    for k in range(40):  # one batch per step: most are still queued when the service stops
        node.put(node.round(now + 0.01 * k))
    network.settle()
    await service.stop()
    st = service.status()
    assert st.readings_received == 40 * 64 and st.readings_pending == 0 and balanced(st)
    assert st.readings_dropped > 0 and st.readings_lost == st.readings_rejected == 0
