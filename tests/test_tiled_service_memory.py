"""A tiled CCD (coordinator + tile workers) over ``MemoryNetwork``: the stitched map equals one
map, a dead worker's tile goes indeterminate and stays so whatever of it arrives late."""

from __future__ import annotations

import asyncio
import io
import threading
import time

import numpy as np
import pytest

from wsn_common.cone_footprints import ConeFootprints
from ccd_server.mapping.fuzzy_map import FuzzyMap
from ccd_server.service.coordinator import TiledMapService
from ccd_server.service.tile_worker import TileWorkerService
from wsn_common.geometry import Grid
from wsn_common.io.memory_bus import MemoryBus, MemoryNetwork
from wsn_common.tile_updates import decode_tile_update
from wsn_common.protocol import CcdStatus, Keys, Tiling, decode_readings
from wsn_common.tiling import TileLayout, TileRouting

from conftest import wait_for
from memory_ccd import PlayedNode, query
from test_map_service import small_cfg

KEYS = Keys()


class TiledCcd:
    """A coordinator, a worker per tile and a played node whose readings follow the tiling."""

    def __init__(self, network: MemoryNetwork, spec: str = "2x1", ccd: dict | None = None) -> None:
        self.cfg = small_cfg(ccd=ccd or {})
        self.network = network
        self.grid = Grid.from_config(self.cfg.area)
        self.layout = TileLayout.of(self.grid, spec)
        self.workers: dict[str, TileWorkerService] = {}
        self.node = PlayedNode(self.cfg, network)
        bbox = ConeFootprints.of(self.grid, self.node.sensors, self.cfg.sensor_model).bbox
        routing = TileRouting(self.layout, bbox)
        self.groups = [routing.sensors_of(k) for k in range(len(self.layout.tiles))]
        self.sent: list[bytes] = []

    async def start(self) -> None:
        self.ccd = TiledMapService(self.cfg, self.network.bus(), self.layout)
        await self.ccd.start()
        for tid in self.layout.ids:
            await self.start_worker(tid)
        self.node.start()
        n = len(self.node.sensors)
        await wait_for(lambda: self.ccd.workers_alive == set(self.layout.ids)
                       and all(w.status().sensors_alive == n for w in self.workers.values())
                       and self.ccd.registry.sensors_alive() == n, what="workers up, placements accepted")

    async def start_worker(self, tile_id: str) -> None:
        w = TileWorkerService(self.cfg, self.network.bus(), self.layout.tile(tile_id))
        await w.start()
        self.workers[tile_id] = w

    async def kill_worker(self, tile_id: str) -> None:
        w = self.workers.pop(tile_id)
        await w.stop()
        w.bus.close()  # a crash, as far as the coordinator can tell: its token vanishes

    def rounds(self, k: int, range_m: float | None = None) -> None:
        now = time.time()
        for r in range(k):
            for tid, payload in zip(self.layout.ids, self.node.tiled_round(now + 0.02 * r, self.groups, range_m)):
                self.sent.append(payload)
                self.node.put(payload, key=KEYS.tile_readings(tid, self.node.node_id))
        self.network.settle()

    async def stop(self) -> None:
        for w in self.workers.values():
            await w.stop()
        await self.ccd.stop()


@pytest.fixture
async def tiled():
    network = MemoryNetwork()
    h = TiledCcd(network)
    await h.start()
    yield h
    await h.stop()
    network.close()


def tile_indeterminate(h: TiledCcd, tile_id: str) -> bool:
    return tile_id not in h.ccd.workers_alive and bool((h.ccd.sets(h.layout.tile(tile_id).region).I == 1.0).all())


async def stays(pred, duration_s: float = 0.5, what: str = "condition") -> None:
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        assert pred(), f"{what} stopped holding"
        await asyncio.sleep(0.02)


async def test_the_tiling_is_announced_and_two_tiles_stitch_into_exactly_one_map(tiled):
    h, cfg = tiled, tiled.cfg
    tiling = Tiling.from_bytes(await query(h.node.bus, KEYS.ccd_tiling))
    assert tiling.spec == "2x1" and [t.id for t in tiling.tiles] == h.layout.ids
    h.rounds(12)
    deliveries = sum(decode_readings(p).shape[0] for p in h.sent)
    assert deliveries > 12 * len(h.node.sensors)  # border sensors reach both tiles
    one = FuzzyMap(h.grid, h.node.sensors, cfg.sensor_model, cfg.aggregation)
    seen = set()
    for payload in h.sent:
        for rec in decode_readings(payload):
            key = (int(rec["sensor_id"]), int(rec["seq"]))
            if key not in seen:
                seen.add(key)
                one.apply(h.node.sensors.index_of(np.array([rec["sensor_id"]], dtype=np.int64)),
                          [float(rec["range_m"])], [float(rec["stamp"])])
    want = one.sums()
    await wait_for(lambda: np.array_equal(h.ccd.map.sums(), want), timeout_s=5.0,
                   what="stitched sums equal the single map's")
    with np.load(io.BytesIO(await query(h.node.bus, KEYS.ccd_map))) as z:
        live = {k: z[k] for k in z.files}
    ref = one.sets()
    for name in "EOAISU":
        np.testing.assert_array_equal(live[name], getattr(ref, name))
    await wait_for(lambda: h.ccd.status().readings_received == deliveries, what="workers' status reached the coordinator")
    st = CcdStatus.from_bytes(await query(h.node.bus, KEYS.ccd_status))
    assert [t.id for t in st.tiles] == h.layout.ids and all(t.alive for t in st.tiles)
    assert st.readings_received == st.readings_applied + st.readings_filtered + st.readings_rejected + st.readings_dropped
    assert st.readings_rejected == st.readings_lost == 0 and st.nodes_alive == 1


async def test_a_dead_workers_tile_goes_indeterminate_and_its_restart_refills_it(tiled):
    h = tiled
    right, left = h.layout.tile("r0c1").region, h.layout.tile("r0c0").region
    h.rounds(5, range_m=np.nan)
    await wait_for(lambda: h.ccd.sets(right).I.mean() < 0.9, what="the right tile has evidence")
    await h.kill_worker("r0c1")
    h.network.settle()
    await wait_for(lambda: tile_indeterminate(h, "r0c1"), timeout_s=3.0, what="the right tile is indeterminate")
    assert h.ccd.sets(left).I.mean() < 0.9  # the other tile keeps its map
    assert not next(t for t in h.ccd.status().tiles if t.id == "r0c1").alive
    await h.start_worker("r0c1")
    await wait_for(lambda: h.workers["r0c1"].status().sensors_alive == len(h.node.sensors),
                   what="the restart learns the placements")
    h.rounds(5, range_m=np.nan)
    await wait_for(lambda: h.ccd.sets(right).I.mean() < 0.9, what="the restarted tile is back")


async def captured_sums(h: TiledCcd, tile_id: str) -> list[bytes]:
    """Sums the worker of ``tile_id`` publishes from now on (updates that change something)."""
    out: list[bytes] = []

    def keep(key, payload):
        if decode_tile_update(payload).n_changed:
            out.append(payload)
    h.node.bus.subscribe(KEYS.tile_sums(tile_id), keep)
    return out


async def test_a_late_sums_sample_of_a_dead_worker_does_not_refill_its_tile(tiled):
    """The flaky full-suite failure: Zenoh does not order a worker's last data samples against
    the removal of its liveliness token, so a sums sample may arrive after the coordinator wiped
    the tile. Here that ordering is made deterministic: the sample is delivered after the death."""
    h = tiled
    right = h.layout.tile("r0c1").region
    late = await captured_sums(h, "r0c1")
    h.rounds(5, range_m=np.nan)
    await wait_for(lambda: late and h.ccd.sets(right).I.mean() < 0.9, what="the right tile has evidence")
    await h.kill_worker("r0c1")
    h.network.settle()
    await wait_for(lambda: tile_indeterminate(h, "r0c1"), timeout_s=3.0, what="the right tile is indeterminate")
    straggler: MemoryBus = h.network.bus()  # the dead worker's sample, on another route
    straggler.put(KEYS.tile_sums("r0c1"), late[-1], json_payload=False)
    # a status after it on the same route: once the coordinator shows it, the sample was handled
    marker = CcdStatus.from_bytes(await query(h.node.bus, KEYS.ccd_status)).model_copy(
        update={"map_version": 987_654, "tiles": []})
    straggler.put(KEYS.tile_status("r0c1"), marker.to_bytes())
    h.network.settle()
    await wait_for(lambda: next(t for t in h.ccd.status().tiles if t.id == "r0c1").map_version == 987_654,
                   what="the coordinator handled the late sample")
    assert tile_indeterminate(h, "r0c1")


async def test_a_snapshot_reply_after_the_workers_death_does_not_refill_its_tile(tiled):
    """The other late path: the coordinator asks a worker that just appeared for its whole tile;
    the worker dies while the reply is on its way."""
    h = tiled
    right = h.layout.tile("r0c1").region
    late = await captured_sums(h, "r0c1")
    h.rounds(5, range_m=np.nan)
    await wait_for(lambda: late and h.ccd.sets(right).I.mean() < 0.9, what="the right tile has evidence")
    await h.kill_worker("r0c1")
    h.network.settle()
    await wait_for(lambda: tile_indeterminate(h, "r0c1"), timeout_s=3.0, what="the right tile is indeterminate")
    asked, release, replied = threading.Event(), threading.Event(), threading.Event()

    def snapshot(key, params):
        asked.set()
        release.wait(5.0)
        replied.set()
        return late[-1], False

    worker = h.network.bus()  # a restarted worker whose snapshot reply is slow
    worker.queryable(KEYS.tile_sums("r0c1"), snapshot)
    worker.token(KEYS.tile_worker("r0c1"))
    loop = asyncio.get_running_loop()
    assert await loop.run_in_executor(None, asked.wait, 5.0), "the coordinator asked for the tile"
    worker.close()  # it dies with the reply in flight
    h.network.settle()
    await wait_for(lambda: tile_indeterminate(h, "r0c1"), timeout_s=3.0, what="the tile is indeterminate again")
    release.set()
    assert await loop.run_in_executor(None, replied.wait, 5.0)
    await stays(lambda: tile_indeterminate(h, "r0c1"), what="the tile is indeterminate")


@pytest.mark.parametrize("join_s, passes", [(0.0, 2), (0.1, 1)])
async def test_the_tiles_updates_of_one_round_reach_the_navigation_in_one_pass_with_a_join(join_s, passes):
    """ccd.map_join_s: the coordinator waits that long after a change that follows a quiet
    interval, so the two workers' updates of one node round are one notification (one
    navigation pass), not two; without it each tile's update is told apart."""
    network = MemoryNetwork()
    h = TiledCcd(network, ccd={"map_join_s": join_s, "map_notify_interval_s": 0.0})
    await h.start()
    try:
        h.rounds(3)  # fill the windows
        await asyncio.sleep(0.3)
        told: list = []
        h.ccd.map_listeners.append(told.append)
        h.rounds(1, range_m=0.05)  # one round, readings for both tiles, sent at once
        await asyncio.sleep(0.4)
        left, right = (h.layout.tile(t).region for t in ("r0c0", "r0c1"))
        assert len(told) == passes, told
        both = told[0].union(told[-1]) if passes == 2 else told[0]
        assert both.col0 < left.col1 and both.col1 > right.col0  # the change in both tiles was told
    finally:
        await h.stop()
        network.close()


@pytest.mark.parametrize("burst, at_once", [(1, 1), (2, 2)])
async def test_a_worker_sends_a_burst_of_updates_at_once_then_keeps_the_interval(burst, at_once):
    """ccd.tile_publish_burst: two rounds that come within one publish interval both go out at
    once with a burst of 2 (a token bucket); with 1 the second waits for the interval."""
    network = MemoryNetwork()
    h = TiledCcd(network, ccd={"tile_publish_interval_s": 0.5, "tile_publish_burst": burst})
    await h.start()
    try:
        h.rounds(3)
        await asyncio.sleep(1.2)  # the windows filled, their updates sent, the bucket full again
        sums = await captured_sums(h, "r0c0")
        h.rounds(1, range_m=0.05)
        await asyncio.sleep(0.05)
        h.rounds(1, range_m=0.08)
        await asyncio.sleep(0.2)  # well within the interval
        assert len(sums) == at_once
        await asyncio.sleep(0.6)  # the interval passed: whatever waited has gone out
        assert len(sums) == 2
    finally:
        await h.stop()
        network.close()
