"""Helpers for the CCD shell tests over ``MemoryNetwork``: a sensor node played by hand."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from ccd_server.service.map_service import MapService
from wsn_common.config import ScenarioConfig
from wsn_common.geometry import scenario_sensors
from wsn_common.io.memory_bus import MemoryBus, MemoryNetwork
from wsn_common.protocol import Keys, SensorAnnouncement, SensorInfo, encode_readings


class PlayedNode:
    """A node's wire behaviour without ``SensorNode``: liveliness token, placements (published
    and queryable) and reading batches of its sensors with consecutive sequence numbers."""

    def __init__(self, cfg: ScenarioConfig, network: MemoryNetwork, node_id: str = "node0",
                 positions=None, seed: int = 0) -> None:
        self.cfg = cfg
        self.bus: MemoryBus = network.bus()
        self.keys = Keys(cfg.network.prefix)
        self.node_id = node_id
        self.sensors = scenario_sensors(cfg)
        self.positions = np.arange(len(self.sensors)) if positions is None else np.asarray(positions)
        self.rng = np.random.default_rng(seed)
        self.seq = 0

    def announcement(self) -> bytes:
        s = self.sensors
        return SensorAnnouncement(node_id=self.node_id, stamp=0.0, sensors=[
            SensorInfo(id=int(s.ids[i]), x_m=float(s.x_m[i]), y_m=float(s.y_m[i]),
                       heading_rad=float(s.heading_rad[i]), aperture_deg=float(np.rad2deg(s.aperture_rad[i])),
                       max_range_m=float(s.max_range_m[i]))
            for i in self.positions]).to_bytes()

    def start(self) -> None:
        ann = self.announcement()
        self.bus.queryable(self.keys.sensors(self.node_id), lambda key, params: (ann, True))
        self.bus.token(self.keys.node_token(self.node_id))
        self.bus.put(self.keys.sensors(self.node_id), ann)

    def round(self, stamp: float, positions=None, range_m: float | None = None) -> bytes:
        """One batch: every hosted sensor (or ``positions``) once; echoes at random ranges (a
        quarter without echo), or all at ``range_m`` (NaN: no echo, the cones are free)."""
        pos = self.positions if positions is None else np.asarray(positions)
        n = pos.size
        if range_m is None:
            rng = self.rng.uniform(0.05, 1.0, n) * self.sensors.max_range_m[pos]
            rng[self.rng.random(n) < 0.25] = np.nan
        else:
            rng = np.full(n, range_m)
        payload = encode_readings(self.sensors.ids[pos], np.full(n, self.seq), np.full(n, stamp), rng)
        self.seq += 1
        return payload

    def tiled_round(self, stamp: float, groups: list[np.ndarray], range_m: float | None = None) -> list[bytes]:
        """One round split over tiles: a batch per group of positions (``TileRouting.sensors_of``),
        the same sequence number and echo for a sensor in every group it is in."""
        n = len(self.sensors)
        if range_m is None:
            rng = self.rng.uniform(0.05, 1.0, n) * self.sensors.max_range_m
            rng[self.rng.random(n) < 0.25] = np.nan
        else:
            rng = np.full(n, range_m)
        out = [encode_readings(self.sensors.ids[g], np.full(g.size, self.seq), np.full(g.size, stamp), rng[g])
               for g in map(np.asarray, groups)]
        self.seq += 1
        return out

    def put(self, payload: bytes, key: str | None = None) -> None:
        self.bus.put(key or self.keys.readings(self.node_id), payload, json_payload=False)


async def query(bus: MemoryBus, key: str, timeout_s: float = 3.0) -> bytes:
    """A query from the loop's executor (the CCD's queryables wait for its loop)."""
    replies = await asyncio.get_running_loop().run_in_executor(None, bus.get, key, timeout_s)
    assert replies, f"no reply from {key}"
    return replies[0][1]


async def free_map_ccd(cfg: ScenarioConfig, network: MemoryNetwork):
    """A whole-map CCD with navigation over ``network``, its map warm and free everywhere (one
    played node whose ten rounds see no echo): ``(maps, nav)``; stop both when done."""
    import time

    from ccd_server.service.map_service import MapService
    from ccd_server.service.nav_service import NavService
    from conftest import wait_for

    maps = MapService(cfg, network.bus())
    await maps.start()
    nav = NavService(cfg, maps.bus, maps)
    await nav.start()
    node = PlayedNode(cfg, network)
    node.start()
    n = len(node.positions)
    await wait_for(lambda: maps.status().sensors_alive == n, what="placements accepted")
    now = time.time()
    for k in range(10):  # no echo anywhere: the whole area is seen free
        node.put(node.round(now + 0.05 * k, range_m=np.nan))
    network.settle()
    await wait_for(lambda: maps.status().readings_applied == 10 * n, what="map warm-up")
    return maps, nav


@contextlib.asynccontextmanager
async def played_map_service(cfg: ScenarioConfig):
    """``(network, service, node)``: a whole-map service started on a fresh memory network with
    one played node announcing its sensors; the service stopped and the network closed after."""
    net = MemoryNetwork()
    service = MapService(cfg, net.bus())
    await service.start()
    node = PlayedNode(cfg, net)
    node.start()
    try:
        yield net, service, node
    finally:
        await service.stop()
        net.close()
