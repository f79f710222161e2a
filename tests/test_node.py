"""SensorNode, the sensor-node shell, over the in-memory transport (no Zenoh, no sockets)."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from wsn_common.cone_footprints import ConeFootprints
from sensor_nodes.node import SensorNode
from sensor_nodes.routing import RouteStatus, node_share
from wsn_common.config import config_from_dict
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (
    Keys,
    Pose,
    SensorAnnouncement,
    TileInfo,
    Tiling,
    WorldCommand,
    WorldEvent,
    WorldState,
    decode_readings,
)
from wsn_common.tiling import TileLayout, bbox_meets

# 1 m x 1 m, 16 cells, 64 sensors, one box in the top-left cell
SMALL = {
    "name": "small",
    "area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
    "world": {"obstacles": [{"id": "box", "shape": {"type": "rect", "min": [0.05, 0.8], "max": [0.12, 0.9]}}]},
}


class Peer:
    """A test's own session: records what it hears, key by key."""

    def __init__(self, network: MemoryNetwork) -> None:
        self.bus = network.bus()
        self.heard: dict[str, list[bytes]] = {}
        self.network = network

    def listen(self, key: str) -> None:
        self.bus.subscribe(key, lambda k, p: self.heard.setdefault(k, []).append(p))

    def on(self, key: str) -> list[bytes]:
        return self.heard.get(key, [])


@pytest.fixture
def cfg():
    return config_from_dict(SMALL)


@pytest.fixture
def keys(cfg):
    return Keys(cfg.network.prefix)


CCD_EPOCH = "ccd0"


@pytest.fixture
def peer(network, keys):
    """Everything on the network; also plays the CCD's liveliness token."""
    p = Peer(network)
    p.listen(f"{keys.prefix}/**")  # everything on the network
    p.bus.token(keys.ccd_alive(CCD_EPOCH))
    return p


def make_node(cfg, network, node_id="node0", share=None) -> SensorNode:
    share = node_share(len(scenario_sensors(cfg)), 1, 0) if share is None else share
    node = SensorNode(cfg, node_id, share, network.bus(), epoch=time.time())
    node.start()
    network.settle()  # what is already on the network (a CCD's token) reaches the node first
    return node


def tiling_of(cfg, spec: str) -> Tiling:
    grid = Grid.from_config(cfg.area)
    layout = TileLayout.of(grid, spec)
    return Tiling(spec=spec, raster_shape=list(grid.shape),
                  tiles=[TileInfo(id=t.id, region=t.region.as_list()) for t in layout.tiles], stamp=time.time(),
                  ccd_epoch=CCD_EPOCH)


def readings_on(peer: Peer, key: str) -> np.ndarray:
    batches = [decode_readings(p) for p in peer.on(key)]
    return np.concatenate(batches) if batches else np.zeros(0, dtype=[("sensor_id", "u4")])


# ---- start-up ------------------------------------------------------------------------------------

def test_start_announces_the_sensors_and_declares_the_token(cfg, network, keys, peer):
    alive = []
    peer.bus.liveliness_subscribe(f"{keys.prefix}/nodes/*", lambda k, up: alive.append((k, up)))
    share = node_share(64, 2, 1)
    node = make_node(cfg, network, "node1", share)
    network.settle()
    assert alive == [(keys.node_token("node1"), True)]
    (payload,) = peer.on(keys.sensors("node1"))
    ann = SensorAnnouncement.from_bytes(payload)
    assert ann.node_id == "node1"
    assert [s.id for s in ann.sensors] == [int(i) for i in scenario_sensors(cfg).ids[share]]
    (reply,) = peer.bus.get(keys.sensors("node1"), 2.0)  # the queryable answers late joiners
    assert [s.id for s in SensorAnnouncement.from_bytes(reply[1]).sensors] == [s.id for s in ann.sensors]
    assert node.routing.status == RouteStatus.UNTILED


def test_a_ccd_already_up_is_asked_for_its_tiling_before_the_first_round(cfg, network, keys, peer):
    peer.bus.queryable(keys.ccd_tiling, lambda k, params: (tiling_of(cfg, "2x1").to_bytes(), True))
    node = make_node(cfg, network)
    node.tick()
    network.settle()
    assert node.routing.tiled
    assert peer.on(keys.readings("node0")) == []  # no round went out on a key nobody reads
    assert sum(len(peer.on(k)) for k in node.routing.keys) == node.counters.batches_sent > 0


# ---- readings ------------------------------------------------------------------------------------

def test_untiled_readings_go_on_the_node_key_in_batches(cfg, network, keys, peer):
    node = SensorNode(cfg, "node0", node_share(64, 1, 0), network.bus(), epoch=time.time(), batch_size=10)
    node.start()
    sent = node.tick() + node.tick()
    network.settle()
    payloads = peer.on(keys.readings("node0"))
    recs = readings_on(peer, keys.readings("node0"))
    assert len(recs) == sent == node.counters.readings_sent
    assert all(decode_readings(p).shape[0] <= 10 for p in payloads) and len(payloads) == node.counters.batches_sent
    assert set(recs["sensor_id"].tolist()) <= set(node.sensors.ids.tolist())
    # every sensor's sequence numbers count up from 0
    for sid in np.unique(recs["sensor_id"]):
        seqs = recs["seq"][recs["sensor_id"] == sid]
        np.testing.assert_array_equal(seqs, np.arange(seqs.size))


def test_tiled_readings_reach_every_tile_their_cone_meets(cfg, network, keys, peer):
    node = make_node(cfg, network)
    peer.bus.put(keys.ccd_tiling, tiling_of(cfg, "2x2").to_bytes())
    network.settle()
    sent = node.tick()
    network.settle()
    grid = Grid.from_config(cfg.area)
    layout = TileLayout.of(grid, "2x2")
    bbox = ConeFootprints.of(grid, node.sensors, cfg.sensor_model).bbox
    assert [r.name for r in node.routing.routes] == layout.ids
    all_ids = set()
    for route, tile in zip(node.routing.routes, layout.tiles):
        assert route.key == keys.tile_readings(tile.id, "node0")
        got = set(readings_on(peer, route.key)["sensor_id"].tolist())
        want = set(node.sensors.ids[bbox_meets(bbox, tile.region)].tolist())
        assert got <= want  # only the sensors whose cones meet the tile...
        all_ids |= got
    # ...and every reading that went out reached each tile its cone meets
    deliveries = sum(len(readings_on(peer, r.key)) for r in node.routing.routes)
    per_sensor = np.sum([bbox_meets(bbox, t.region) for t in layout.tiles], axis=0)
    recs = np.concatenate([readings_on(peer, r.key) for r in node.routing.routes])
    expected = sum(int(per_sensor[node.sensors.index_of(np.array([sid]))[0]])
                   for sid in np.unique(recs["sensor_id"]))
    assert deliveries == expected and len(all_ids) == sent
    assert peer.on(keys.readings("node0")) == []


def test_the_node_follows_the_tiling_as_it_changes(cfg, network, keys, peer, caplog):
    node = make_node(cfg, network)
    peer.bus.put(keys.ccd_tiling, tiling_of(cfg, "2x1").to_bytes())
    network.settle()
    node.apply_inbox()
    first = node.routing
    assert first.tiled and len(first.routes) == 2
    peer.bus.put(keys.ccd_tiling, tiling_of(cfg, "2x1").to_bytes())  # a repeat (new stamp)
    network.settle()
    node.apply_inbox()
    assert node.routing is first
    untiled = Tiling(spec="1x1", raster_shape=list(Grid.from_config(cfg.area).shape), tiles=[], stamp=time.time(),
                     ccd_epoch=CCD_EPOCH)
    peer.bus.put(keys.ccd_tiling, untiled.to_bytes())
    network.settle()
    node.tick()
    network.settle()
    assert node.routing.status == RouteStatus.UNTILED
    assert len(peer.on(keys.readings("node0"))) == node.counters.batches_sent
    wrong = Tiling(spec="1x1", raster_shape=[3, 3], tiles=[TileInfo(id="r0c0", region=[0, 3, 0, 3])],
                   stamp=time.time())
    with caplog.at_level(logging.ERROR, logger="sensor_nodes.node"):
        node.follow_tiling(wrong)
    assert node.routing.status == RouteStatus.RASTER_MISMATCH
    assert node.routing.keys == [keys.readings("node0")]
    assert "another scenario" in caplog.text


# ---- world -----------------------------------------------------------------------------------------

def world_state(peer: Peer, keys: Keys, node_id="node0") -> WorldState:
    (reply,) = peer.bus.get(keys.world_state(node_id), 2.0)
    return WorldState.from_bytes(reply[1])


def test_world_commands_are_applied_and_shown_in_the_world_state(cfg, network, keys, peer):
    node = make_node(cfg, network)
    assert [o["id"] for o in world_state(peer, keys).obstacles] == ["box"]
    add = WorldCommand(op="add", id="wall", shape={"type": "rect", "min": [0.4, 0.4], "max": [0.6, 0.45]})
    peer.bus.put(keys.world_commands, add.to_bytes())
    network.settle()
    assert [o["id"] for o in world_state(peer, keys).obstacles] == ["box"]  # applied by the loop
    node.tick()
    network.settle()
    state = world_state(peer, keys)
    assert [o["id"] for o in state.obstacles] == ["box", "wall"]
    assert state.obstacles[1]["shape"]["min"] == [0.4, 0.4]
    events = [WorldEvent.from_bytes(p) for p in peer.on(keys.world_events("node0"))]
    assert [(e.obstacle_id, e.op) for e in events] == [("wall", "added")]
    peer.bus.put(keys.world_commands, WorldCommand(op="remove", id="box").to_bytes())
    peer.bus.put(keys.world_commands, WorldCommand(op="remove", id="nothing").to_bytes())
    network.settle()
    node.tick()
    assert [o["id"] for o in world_state(peer, keys).obstacles] == ["wall"]
    assert node.counters.commands_applied == 3 and node.counters.commands_malformed == 0


def test_malformed_peer_messages_are_counted_and_dropped(cfg, network, keys, peer, caplog):
    node = make_node(cfg, network)
    with caplog.at_level(logging.WARNING, logger="sensor_nodes.node"):
        peer.bus.put(keys.world_commands, b'{"op": "add", "id": "x"}')  # add without a shape
        peer.bus.put(keys.robot_pose("r1"), b"not json")
        peer.bus.put(keys.ccd_tiling, b'{"spec": "2x1"}')
        network.settle()
        assert node.tick() > 0  # the round still goes out
    assert node.counters.commands_malformed == 3 and node.counters.commands_applied == 0
    assert caplog.text.count("ignored malformed message") == 3
    assert node.routing.status == RouteStatus.UNTILED and node.world.robots == {}


def test_robot_poses_put_robot_discs_in_the_world(cfg, network, keys, peer):
    node = make_node(cfg, network)
    peer.bus.put(keys.robot_pose("r1"), Pose(x=0.5, y=0.5, stamp=time.time()).to_bytes())
    peer.bus.put(keys.robot_pose("r2"), Pose(x=0.2, y=0.7, stamp=time.time()).to_bytes())
    peer.bus.put(keys.robot_pose("r1"), Pose(x=0.6, y=0.5, stamp=time.time()).to_bytes())
    network.settle()
    node.tick()
    r = cfg.robot.radius_m
    assert node.world.robots == {"r1": (0.6, 0.5, r), "r2": (0.2, 0.7, r)}
    # the sonars see them: the disc is in what they can hit
    assert node.world.geometry().circles.shape[0] == 2


# ---- only the live CCD is followed (issue 11, attack 6) ------------------------------------------------

def test_a_tiling_of_no_live_ccd_is_never_followed(cfg, network, keys, peer):
    node = make_node(cfg, network)
    forged = tiling_of(cfg, "2x2")
    for fake in (forged.model_copy(update={"ccd_epoch": "evil"}), forged.model_copy(update={"ccd_epoch": None})):
        peer.bus.put(keys.ccd_tiling, fake.to_bytes())
    network.settle()
    node.tick()
    network.settle()
    assert node.routing.status == RouteStatus.UNTILED and node.counters.tilings_ignored == 2
    assert len(peer.on(keys.readings("node0"))) == node.counters.batches_sent > 0


def test_a_tiling_that_overtakes_its_ccd_token_is_followed_when_the_token_comes(cfg, network, keys, peer):
    node = make_node(cfg, network)
    ccd = network.bus()
    late = tiling_of(cfg, "2x1").model_copy(update={"ccd_epoch": "ccd1"})
    ccd.put(keys.ccd_tiling, late.to_bytes())
    network.settle()
    node.apply_inbox()
    assert not node.routing.tiled
    ccd.token(keys.ccd_alive("ccd1"))
    network.settle()
    node.apply_inbox()
    assert node.routing.tiled and node.routing.spec == "2x1"
