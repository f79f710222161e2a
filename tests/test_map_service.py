"""Integration: the live map service with real in-process Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import asyncio
import io
import json
import time

import numpy as np
import pytest

from wsn_common.io.zenoh_bus import Bus
from wsn_common.config import config_from_dict
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, scenario_sensors
from ccd_server.service.map_service import MapService
from wsn_common.protocol import CcdStatus, Keys, encode_readings
from sensor_nodes.node import SensorNode, node_share

from conftest import wait_for

# A small scenario: 1 m x 1 m, 16 cells, 64 sensors, one box in the top-left cell.
SMALL = {
    "name": "small",
    "area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
    "world": {"obstacles": [{"id": "box", "shape": {"type": "rect", "min": [0.05, 0.8], "max": [0.12, 0.9]}}]},
    "aggregation": {"window_s": 30.0},
}


def small_cfg(**over):
    data = json.loads(json.dumps(SMALL))
    data.update(over)
    return config_from_dict(data)


def status(bus: Bus, keys: Keys) -> CcdStatus | None:
    replies = bus.get(keys.ccd_status, timeout_s=2.0)
    return CcdStatus.model_validate_json(replies[0][1]) if replies else None


async def astatus(bus: Bus, keys: Keys) -> CcdStatus | None:
    return await asyncio.get_running_loop().run_in_executor(None, status, bus, keys)


async def amap(bus: Bus, keys: Keys) -> dict:
    replies = await asyncio.get_running_loop().run_in_executor(None, bus.get, keys.ccd_map, 3.0)
    assert replies, "no reply from ccd/map"
    with np.load(io.BytesIO(replies[0][1])) as z:
        return {k: z[k] for k in z.files}


class Harness:
    """A CCD map service and a peer session for the test to play nodes with."""

    def __init__(self, cfg, endpoint):
        self.cfg = cfg
        self.endpoint = endpoint
        self.keys = Keys(cfg.network.prefix)

    async def start_ccd(self):
        self.ccd_bus = Bus.open(self.cfg.network, listen=[self.endpoint], connect=[])
        self.service = MapService(self.cfg, self.ccd_bus)
        await self.service.start()

    def open_peer(self) -> Bus:
        return Bus.open(self.cfg.network, connect=[self.endpoint])

    async def close(self):
        if hasattr(self, "service"):
            await self.service.stop()
            self.ccd_bus.close()


@pytest.fixture
async def harness(endpoint):
    h = Harness(small_cfg(), endpoint)
    yield h
    await h.close()


async def test_readings_in_map_out_equals_offline_build(harness):
    await harness.start_ccd()
    cfg = harness.cfg
    node_bus = harness.open_peer()
    try:
        node = SensorNode(cfg, "node0", node_share(len(scenario_sensors(cfg)), 1, 0), node_bus, epoch=time.time())
        node.start()
        await wait_for(lambda: harness.service.core.registry.sensors_alive() == 64, what="placements accepted")
        # the node publishes 10 rounds; the same readings go into an offline map
        grid = Grid.from_config(cfg.area)
        sensors = scenario_sensors(cfg)
        offline = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
        sent = []
        orig_put = node._publisher.put

        def capture(payload):
            sent.append(payload)
            orig_put(payload)

        node._publisher = type("P", (), {"put": staticmethod(capture)})()
        for _ in range(10):
            node.tick()
            await asyncio.sleep(0.01)
        n_sent = node.counters.readings_sent
        st = await wait_for(lambda: harness.service.core.counters.applied >= n_sent, what="all readings applied")
        assert st
        from wsn_common.protocol import decode_readings

        for payload in sent:
            rec = decode_readings(payload)
            offline.apply(sensors.index_of(rec["sensor_id"].astype(np.int64)), rec["range_m"].astype(float),
                          rec["stamp"])
        live = await amap(node_bus, harness.keys)
        ref = offline.sets()
        for name in "EOS":
            np.testing.assert_allclose(live[name], getattr(ref, name), atol=1e-9)
        assert live["E"].shape == grid.shape and int(live["map_version"]) > 0
        st = await astatus(node_bus, harness.keys)
        assert st.readings_received == n_sent == st.readings_applied + st.readings_filtered
        assert st.readings_rejected == st.readings_dropped == st.readings_lost == 0
    finally:
        node_bus.close()


async def test_late_ccd_learns_placements_and_dead_node_goes_indeterminate(endpoint):
    cfg = small_cfg()
    h = Harness(cfg, endpoint)
    node_bus = h.open_peer()  # the node starts first, with no CCD anywhere
    try:
        node = SensorNode(cfg, "node0", node_share(64, 1, 0), node_bus, epoch=time.time())
        node.start()
        node.tick()
        await asyncio.sleep(0.3)
        await h.start_ccd()
        core = h.service.core
        await wait_for(lambda: core.registry.sensors_alive() == 64, timeout_s=10, what="late CCD learns placements")
        for _ in range(15):
            node.tick()
            await asyncio.sleep(0.02)
        await wait_for(lambda: (core.map.sets().S > 0.5).any(), what="some safe area")
        node_bus.close()  # the node dies: its token goes, its evidence must go
        t0 = time.monotonic()
        await wait_for(lambda: len(core.registry.alive_nodes) == 0, timeout_s=2.0, what="node declared dead")
        assert time.monotonic() - t0 <= 2.0
        sets = core.map.sets()
        assert np.all(sets.S == 0) and np.all(sets.E == 0) and np.allclose(sets.I, 1.0)
        peer = h.open_peer()
        try:
            st = await astatus(peer, h.keys)
            assert st is not None and st.nodes_alive == 0 and st.sensors_alive == 0
        finally:
            peer.close()
    finally:
        node_bus.close()
        await h.close()


async def test_malformed_and_invalid_readings_are_counted_not_fatal(harness):
    await harness.start_ccd()
    peer = harness.open_peer()
    try:
        node = SensorNode(harness.cfg, "node0", node_share(64, 1, 0), peer, epoch=time.time())
        node.start()
        core = harness.service.core
        await wait_for(lambda: core.registry.sensors_alive() == 64, what="placements")
        key = harness.keys.readings("node0")
        now = time.time()
        peer.put(key, b"garbage", json_payload=False)
        # truncated: of the 2 records its header claims it holds 1 whole one, and that is counted
        peer.put(key, encode_readings([0, 0], [0, 1], [now, now], [0.1, 0.1])[:-3], json_payload=False)
        peer.put(key, encode_readings([99999, 1, 2, 3], [0, 0, 0, 0], [now, np.nan, now, now],
                                      [0.1, 0.1, 5.0, np.nan]), json_payload=False)
        peer.put(harness.keys.readings("intruder"), encode_readings([4], [0], [now], [0.1]), json_payload=False)
        await wait_for(lambda: core.counters.batches >= 4, what="batches processed")
        st = await astatus(peer, harness.keys)
        assert st.batches_malformed == 2
        reasons = st.rejected_reasons
        assert reasons["unknown_sensor"] == 1 and reasons["bad_stamp"] == 1
        assert reasons["range_out_of_bounds"] == 1 and reasons["node_not_alive"] == 1
        assert reasons["malformed_batch"] == 1  # the truncated one had a readable header
        assert st.readings_applied == 1  # sensor 3, no echo
        assert st.readings_received == st.readings_applied + st.readings_filtered + st.readings_rejected + st.readings_dropped
    finally:
        peer.close()


async def test_overload_sheds_the_oldest_batches_and_accounts_for_every_reading(endpoint):
    cfg = small_cfg(ccd={"max_pending_readings": 200})
    h = Harness(cfg, endpoint)
    await h.start_ccd()
    peer = h.open_peer()
    try:
        node = SensorNode(cfg, "node0", node_share(64, 1, 0), peer, epoch=time.time())
        node.start()
        core = h.service.core
        await wait_for(lambda: core.registry.sensors_alive() == 64, what="placements")
        sensors = scenario_sensors(cfg)
        now = time.time()
        # 20 rounds of all 64 sensors arrive in one burst: more than the 200 readings allowed
        burst = [("node0", encode_readings(sensors.ids, np.full(64, k), np.full(64, now + 0.01 * k),
                                           np.full(64, np.nan))) for k in range(20)]
        h.service.accept_burst(burst)
        await wait_for(lambda: core.counters.received == 20 * 64, what="the burst accounted for")
        c = core.counters
        assert c.dropped >= 20 * 64 - 200 - 64 and c.applied + c.dropped == 20 * 64
        assert c.rejected == 0 and c.lost == 0  # shed oldest first: sequence numbers stay consistent
        # the readings kept are the newest: the next round follows on without a gap
        h.service.accept_burst([("node0", encode_readings(sensors.ids, np.full(64, 20), np.full(64, now + 0.3),
                                                          np.full(64, np.nan)))])
        assert c.lost == 0 and c.rejected == 0
    finally:
        peer.close()
        await h.close()
