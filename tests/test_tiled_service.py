"""Integration: a tiled CCD (coordinator + two tile workers) over real in-process Zenoh sessions."""

from __future__ import annotations

import asyncio
import io
import time

import numpy as np
import pytest

from wsn_common.io.zenoh_bus import Bus
from wsn_common.cone_footprints import ConeFootprints
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, scenario_sensors
from ccd_server.service.tile_worker import TileWorkerService
from ccd_server.service.tiling_announcer import untiled_message
from ccd_server.service.nav_service import NavService
from wsn_common.protocol import (
    CcdStatus,
    Goal,
    Keys,
    PathMsg,
    Pose,
    TileInfo,
    Tiling,
    decode_readings,
    encode_readings,
)
from ccd_server.service.coordinator import UNROUTED, TiledMapService
from wsn_common.tiling import TileLayout
from sensor_nodes.node import SensorNode, node_share
from sensor_nodes.routing import RouteStatus

from conftest import wait_for
from test_map_service import small_cfg


class TiledHarness:
    def __init__(self, cfg, endpoint, spec="2x1"):
        self.cfg = cfg
        self.endpoint = endpoint
        self.keys = Keys(cfg.network.prefix)
        self.grid = Grid.from_config(cfg.area)
        self.layout = TileLayout.of(self.grid, spec)
        self.buses: list[Bus] = []
        self.workers: dict[str, TileWorkerService] = {}

    def bus(self, **kw) -> Bus:
        b = Bus.open(self.cfg.network, **kw)
        self.buses.append(b)
        return b

    async def start(self):
        self.ccd_bus = self.bus(listen=[self.endpoint], connect=[])
        self.ccd = TiledMapService(self.cfg, self.ccd_bus, self.layout)
        await self.ccd.start()
        for t in self.layout.tiles:
            await self.start_worker(t.id)
        await wait_for(lambda: self.ccd.workers_alive == set(self.layout.ids), what="workers up")

    async def start_worker(self, tile_id):
        w = TileWorkerService(self.cfg, self.bus(connect=[self.endpoint]), self.layout.tile(tile_id))
        await w.start()
        self.workers[tile_id] = w

    async def stop_worker(self, tile_id):
        w = self.workers.pop(tile_id)
        await w.stop()
        w.bus.close()

    async def close(self):
        for w in self.workers.values():
            await w.stop()
        await self.ccd.stop()
        for b in reversed(self.buses):
            b.close()


@pytest.fixture
async def tiled(endpoint):
    h = TiledHarness(small_cfg(), endpoint)
    await h.start()
    yield h
    await h.close()


async def _query(bus: Bus, key: str, timeout_s: float = 3.0) -> bytes:
    replies = await asyncio.get_running_loop().run_in_executor(None, bus.get, key, timeout_s)
    assert replies, f"no reply from {key}"
    return replies[0][1]


def _routed_node(h: TiledHarness, bus: Bus) -> SensorNode:
    cfg = h.cfg
    node = SensorNode(cfg, "node0", node_share(len(scenario_sensors(cfg)), 1, 0), bus, epoch=time.time())
    node.start()
    return node


async def _learn_tiling(node: SensorNode):
    def routed():
        node.apply_inbox()
        return node.routing.tiled
    await wait_for(routed, what="node learnt the tiling")


async def test_two_tiles_stitch_into_exactly_the_single_process_map(tiled):
    h, cfg = tiled, tiled.cfg
    node_bus = h.bus(connect=[h.endpoint])
    node = _routed_node(h, node_bus)
    await _learn_tiling(node)
    n = len(scenario_sensors(cfg))
    await wait_for(lambda: all(w.core.registry.sensors_alive() == n for w in h.workers.values())
                   and h.ccd.registry.sensors_alive() == n, what="placements accepted everywhere")
    sent: list[bytes] = []  # every batch the node puts, as its own session delivers them
    for key in node.routing.keys:
        node_bus.subscribe(key, lambda _key, payload: sent.append(payload))
    for _ in range(12):
        node.tick()
        await asyncio.sleep(0.01)
    await wait_for(lambda: len(sent) == node.counters.batches_sent, what="every batch captured")
    deliveries = sum(decode_readings(p).shape[0] for p in sent)
    assert deliveries > node.counters.readings_sent  # border sensors reach both tiles
    await wait_for(lambda: sum(w.core.counters.received for w in h.workers.values()) == deliveries,
                   what="every delivery received")
    # the same readings, each once, into one whole-raster map
    sensors = scenario_sensors(cfg)
    one = FuzzyMap(h.grid, sensors, cfg.sensor_model, cfg.aggregation)
    seen = set()
    for payload in sent:
        for rec in decode_readings(payload):
            key = (int(rec["sensor_id"]), int(rec["seq"]))
            if key not in seen:
                seen.add(key)
                one.apply(sensors.index_of(np.array([rec["sensor_id"]], dtype=np.int64)),
                          [float(rec["range_m"])], [float(rec["stamp"])])
    assert len(seen) == node.counters.readings_sent
    want = one.sums()
    await wait_for(lambda: np.array_equal(h.ccd.map.sums(), want), timeout_s=5.0,
                   what="stitched sums equal the single map's")
    with np.load(io.BytesIO(await _query(node_bus, h.keys.ccd_map))) as z:
        live = {k: z[k] for k in z.files}
    ref = one.sets()
    for name in "EOAISU":
        np.testing.assert_array_equal(live[name], getattr(ref, name))
    st = CcdStatus.from_bytes(await _query(node_bus, h.keys.ccd_status))
    assert [t.id for t in st.tiles] == h.layout.ids and all(t.alive for t in st.tiles)
    await wait_for(lambda: CcdStatus.from_bytes(h.ccd.status().to_bytes()).readings_received == deliveries,
                   what="workers' status reached the coordinator")
    st = h.ccd.status()
    assert st.readings_received == st.readings_applied + st.readings_filtered + st.readings_rejected + st.readings_dropped
    assert st.readings_rejected == 0 and st.readings_lost == 0
    assert st.nodes_alive == 1 and st.sensors_alive == n


async def test_a_dead_worker_leaves_its_tile_indeterminate_and_a_restart_refills_it(tiled):
    h = tiled
    node = _routed_node(h, h.bus(connect=[h.endpoint]))
    await _learn_tiling(node)
    n = len(scenario_sensors(h.cfg))
    await wait_for(lambda: all(w.core.registry.sensors_alive() == n for w in h.workers.values()),
                   what="placements accepted")
    right = h.layout.tile("r0c1").region
    for _ in range(5):
        node.tick()
        await asyncio.sleep(0.02)
    await wait_for(lambda: h.ccd.sets(right).I.mean() < 0.9, what="the right tile has evidence")
    await h.stop_worker("r0c1")
    t0 = time.monotonic()  # its session is closed: from here the coordinator must notice
    await wait_for(lambda: "r0c1" not in h.ccd.workers_alive and (h.ccd.sets(right).I == 1.0).all(),
                   timeout_s=3.0, what="the right tile is indeterminate")
    assert time.monotonic() - t0 < 2.0
    left = h.layout.tile("r0c0").region
    assert h.ccd.sets(left).I.mean() < 0.9  # the other tile keeps its map
    await h.start_worker("r0c1")
    await wait_for(lambda: h.workers["r0c1"].core.registry.sensors_alive() == n, what="restart knows placements")
    for _ in range(5):
        node.tick()
        await asyncio.sleep(0.02)
    await wait_for(lambda: h.ccd.sets(right).I.mean() < 0.9, what="the restarted tile is back")


async def test_readings_on_the_untiled_key_are_counted_not_lost(tiled):
    h = tiled
    peer = h.bus(connect=[h.endpoint])
    peer.publisher(h.keys.readings("node0")).put(encode_readings([0, 1, 2], [0, 0, 0], [1.0] * 3, [0.1] * 3))
    await wait_for(lambda: h.ccd.status().rejected_reasons.get(UNROUTED) == 3, what="unrouted readings counted")
    st = h.ccd.status()
    assert st.readings_received == 3 and st.readings_rejected == 3


async def test_node_routing_follows_the_ccd_announcement(tiled):
    h = tiled
    node = _routed_node(h, h.bus(connect=[h.endpoint]))
    await _learn_tiling(node)
    ids = [r.name for r in node.routing.routes]
    assert ids == h.layout.ids
    assert node.routing.keys == [h.keys.tile_readings(t, "node0") for t in h.layout.ids]
    fp = ConeFootprints.of(h.grid, node.sensors, h.cfg.sensor_model)
    for k, t in enumerate(h.layout.tiles):  # exactly the sensors whose cones meet the tile
        b = fp.bbox
        want = (b[:, 1] > b[:, 0]) & (b[:, 0] < t.region.row1) & (b[:, 1] > t.region.row0) \
            & (b[:, 2] < t.region.col1) & (b[:, 3] > t.region.col0)
        np.testing.assert_array_equal(node.routing.routes[k].member, want)
    node.follow_tiling(untiled_message(h.grid))
    assert node.routing.status == RouteStatus.UNTILED  # a single-process CCD took over
    assert node.routing.keys == [h.keys.readings("node0")]
    wrong = Tiling(spec="1x1", raster_shape=[40, 80], tiles=[TileInfo(id="r0c0", region=[0, 40, 0, 80])],
                   stamp=time.time())
    node.follow_tiling(wrong)
    # another scenario's raster: keep the untiled key, say so
    assert node.routing.status == RouteStatus.RASTER_MISMATCH and "raster" in node.routing.reason
    assert node.routing.keys == [h.keys.readings("node0")]


async def test_navigation_plans_on_the_stitched_map(tiled):
    h, cfg = tiled, tiled.cfg
    node = _routed_node(h, h.bus(connect=[h.endpoint]))
    await _learn_tiling(node)
    nav = NavService(cfg, h.ccd_bus, h.ccd)
    await nav.start()
    robot = h.bus(connect=[h.endpoint])
    plans: list[PathMsg] = []
    robot.subscribe(h.keys.robot_path("r1"), lambda key, p: plans.append(PathMsg.from_bytes(p)))
    try:
        n = len(scenario_sensors(cfg))
        await wait_for(lambda: all(w.core.registry.sensors_alive() == n for w in h.workers.values()),
                       what="placements accepted")
        for _ in range(10):
            node.tick()
            await asyncio.sleep(0.02)
        # from the left tile into the right one: the path crosses the border
        robot.put(h.keys.robot_pose("r1"), Pose(x=0.375, y=0.375, stamp=time.time()).to_bytes(), command=True)
        await asyncio.sleep(0.1)
        robot.put(h.keys.robot_goal("r1"), Goal(x=0.875, y=0.375).to_bytes(), command=True)
        await wait_for(lambda: any(p.waypoints for p in plans), timeout_s=5.0, what="a plan")
        plan = next(p for p in plans if p.waypoints)
        assert plan.waypoints[-1][0] > 0.5 and plan.cost > 0
        # the coordinator told the workers where the robot is (their echo filters need it)
        await wait_for(lambda: all(w.core.robot_discs.shape[0] == 1 for w in h.workers.values()),
                       what="robot discs reached the workers")
    finally:
        await nav.stop()
