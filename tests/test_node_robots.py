"""SensorNode's robots over the memory transport: each robot simulated with its declared (or the
CCD's) footprint, and gone from the simulated world when it leaves (issue 10)."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
from conftest import wait_for_sync

from sensor_nodes.node import SensorNode
from sensor_nodes.routing import node_share
from wsn_common.cone_geometry import first_hit_distance
from wsn_common.config import config_from_dict
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (
    FleetRobot,
    FleetState,
    Goal,
    Keys,
    Pose,
    RobotDescription,
    RobotLeave,
    RobotPhase,
    decode_readings,
)
from wsn_common.world import World

CONFIG_R = 0.0125  # what the config says
DECLARED_R = 0.08  # what the robot declares
ROBOT_XY = (0.5, 0.5)
TIMEOUT_S = 3.0
CCD_EPOCH = "ccd0"

# 1 m x 1 m, 16 cells, 64 sensors; exact ranges (no noise, no dropouts) so a disc's size shows
SCENARIO = {
    "name": "robots",
    "area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
    "sensor_model": {"noise_std_m": 0.0, "dropout_prob": 0.0, "multipath_prob": 0.0},
    "robot": {"radius_m": CONFIG_R},
    "ccd": {"robot_timeout_s": TIMEOUT_S, "max_robot_radius_m": 0.5},
}


@pytest.fixture
def cfg():
    return config_from_dict(SCENARIO)


@pytest.fixture
def keys(cfg):
    return Keys(cfg.network.prefix)


class Peer:
    """A test's session: hears the node's readings, plays a robot or the CCD."""

    def __init__(self, network: MemoryNetwork, keys: Keys) -> None:
        self.bus = network.bus()
        self.keys = keys
        self.readings: list[bytes] = []
        self.bus.subscribe(keys.readings_all, lambda k, p: self.readings.append(p))

    def pose(self, rid: str, x: float, y: float, stamp: float | None = None) -> None:
        self.bus.put(self.keys.robot_pose(rid), Pose(x=x, y=y, stamp=time.time() if stamp is None else stamp).to_bytes())

    def last_round(self, node: SensorNode) -> dict[int, float]:
        """Sensor id -> range of the node's last round (one batch per round here)."""
        rec = decode_readings(self.readings[-1])
        assert len(rec) == len(node.sensors)
        return {int(s): float(r) for s, r in zip(rec["sensor_id"], rec["range_m"])}


@pytest.fixture
def peer(network, keys):
    return Peer(network, keys)


def make_node(cfg, network) -> SensorNode:
    node = SensorNode(cfg, "node0", node_share(len(scenario_sensors(cfg)), 1, 0), network.bus(), epoch=time.time())
    node.start()
    network.settle()
    return node


def step(node: SensorNode, network: MemoryNetwork, now: float | None = None) -> None:
    """Deliver what was published, run one round, deliver its readings."""
    network.settle()
    node.tick(now)
    network.settle()


def expected_ranges(cfg, node: SensorNode, robots: dict[str, tuple[float, float, float]]) -> dict[int, float]:
    """The exact ranges of the node's sensors in the scenario world with ``robots`` in it."""
    world = World(cfg.world, Grid.from_config(cfg.area))
    for rid, (x, y, r) in robots.items():
        world.set_robot(rid, x, y, r)
    true_m = first_hit_distance(node.sensors, world.geometry())
    ranges = np.where(true_m <= node.sensors.max_range_m, true_m, np.nan)
    return {int(s): float(r) for s, r in zip(node.sensors.ids, ranges)}


def same_ranges(a: dict[int, float], b: dict[int, float]) -> bool:
    return a.keys() == b.keys() and all(
        (np.isnan(a[k]) and np.isnan(b[k])) or abs(a[k] - b[k]) < 1e-5 for k in a)


def test_the_scene_tells_the_radii_apart(cfg, network):
    """The other tests' premise: at ROBOT_XY the sensors see the disc, and its size."""
    node = make_node(cfg, network)
    big = expected_ranges(cfg, node, {"r1": (*ROBOT_XY, DECLARED_R)})
    small = expected_ranges(cfg, node, {"r1": (*ROBOT_XY, CONFIG_R)})
    empty = expected_ranges(cfg, node, {})
    assert not same_ranges(big, small) and not same_ranges(small, empty)


# ---- the radius ----------------------------------------------------------------------------------

def test_a_robot_that_joins_with_its_radius_is_simulated_with_it(cfg, network, keys, peer, caplog):
    node = make_node(cfg, network)
    with caplog.at_level(logging.INFO, logger="sensor_nodes.node"):
        peer.bus.put(keys.robot_join("r1"), RobotDescription(radius_m=DECLARED_R).to_bytes())
        peer.pose("r1", *ROBOT_XY)
        peer.bus.put(keys.robot_join("r1"), RobotDescription(radius_m=DECLARED_R).to_bytes())  # a repeat
        step(node, network)
    assert node.world.robots == {"r1": (*ROBOT_XY, DECLARED_R)}
    assert same_ranges(peer.last_round(node), expected_ranges(cfg, node, {"r1": (*ROBOT_XY, DECLARED_R)}))
    assert caplog.text.count("robot r1 joins") == 1 and "robot r1 arrives" in caplog.text
    assert node.counters.robots_arrived == 1


def test_a_join_after_the_first_pose_resizes_the_disc(cfg, network, keys, peer):
    node = make_node(cfg, network)
    peer.pose("r1", *ROBOT_XY)
    step(node, network)
    assert node.world.robots == {"r1": (*ROBOT_XY, CONFIG_R)}
    peer.bus.put(keys.robot_join("r1"), RobotDescription(radius_m=DECLARED_R).to_bytes())
    step(node, network)
    assert node.world.robots == {"r1": (*ROBOT_XY, DECLARED_R)}


def test_a_goals_radius_is_the_robots_declaration(cfg, network, keys, peer):
    node = make_node(cfg, network)
    peer.pose("r1", *ROBOT_XY)
    peer.bus.put(keys.robot_goal("r1"), Goal(cell=3, radius_m=DECLARED_R).to_bytes())
    peer.bus.put(keys.robot_goal("r1"), Goal(cell=4).to_bytes())  # no radius: changes nothing
    step(node, network)
    assert node.world.robots["r1"][2] == DECLARED_R


def test_a_radius_above_the_ccds_limit_is_ignored_and_counted(cfg, network, keys, peer, caplog):
    node = make_node(cfg, network)
    peer.bus.put(keys.robot_join("r1"), RobotDescription(radius_m=DECLARED_R).to_bytes())
    peer.pose("r1", *ROBOT_XY)
    with caplog.at_level(logging.WARNING, logger="sensor_nodes.node"):
        for _ in range(3):  # a goal re-sent: counted each time, warned once
            peer.bus.put(keys.robot_goal("r1"), Goal(cell=3, radius_m=2.0).to_bytes())
        step(node, network)
    assert node.world.robots["r1"][2] == DECLARED_R
    assert node.counters.robot_radii_refused == 3 and caplog.text.count("above ccd.max_robot_radius_m") == 1
    assert node.counters.commands_malformed == 0


def test_the_live_ccds_fleet_radius_is_authoritative(cfg, network, keys, peer):
    peer.bus.token(keys.ccd_alive(CCD_EPOCH))
    node = make_node(cfg, network)
    peer.bus.put(keys.robot_join("r1"), RobotDescription(radius_m=0.05).to_bytes())
    peer.pose("r1", *ROBOT_XY)
    fleet = FleetState(robots=[FleetRobot(id="r1", radius_m=DECLARED_R, phase=RobotPhase.MOVING)],
                       stamp=time.time(), ccd_epoch=CCD_EPOCH)
    peer.bus.put(keys.ccd_fleet, fleet.to_bytes())
    peer.bus.put(keys.ccd_fleet, fleet.model_copy(update={"ccd_epoch": "forged",
                                                          "robots": []}).to_bytes())
    step(node, network)
    assert node.world.robots == {"r1": (*ROBOT_XY, DECLARED_R)}
    assert node.counters.fleet_states_ignored == 1
    # a restarted CCD knows no robots at first: the robot stays, with its own declaration
    peer.bus.token(keys.ccd_alive("ccd1"))
    peer.bus.put(keys.ccd_fleet, FleetState(robots=[], stamp=time.time(), ccd_epoch="ccd1").to_bytes())
    step(node, network)
    assert node.world.robots == {"r1": (*ROBOT_XY, 0.05)}


# ---- departures ----------------------------------------------------------------------------------

def test_a_leave_removes_the_robot_and_its_ghost_echoes(cfg, network, keys, peer, caplog):
    node = make_node(cfg, network)
    peer.bus.put(keys.robot_join("r1"), RobotDescription(radius_m=DECLARED_R).to_bytes())
    peer.pose("r1", *ROBOT_XY)
    step(node, network)
    with_robot = peer.last_round(node)
    with caplog.at_level(logging.INFO, logger="sensor_nodes.node"):
        peer.bus.put(keys.robot_leave("r1"), RobotLeave(reason="done").to_bytes())
        step(node, network)  # the very next round
    assert node.world.robots == {}
    empty = expected_ranges(cfg, node, {})
    assert same_ranges(peer.last_round(node), empty) and not same_ranges(with_robot, empty)
    assert "robot r1 departs (left)" in caplog.text and node.counters.robots_departed == 1


def test_the_robots_token_going_removes_it(cfg, network, keys, peer):
    robot = network.bus()
    robot.token(keys.robot_alive("r1"))  # up before the node starts: the subscriber's history
    node = make_node(cfg, network)
    robot.put(keys.robot_join("r1"), RobotDescription(radius_m=DECLARED_R).to_bytes())
    robot.put(keys.robot_pose("r1"), Pose(x=ROBOT_XY[0], y=ROBOT_XY[1], stamp=time.time()).to_bytes())
    step(node, network)
    assert set(node.world.robots) == {"r1"}
    robot.close()  # a crash: its token goes, no leave
    step(node, network)
    assert node.world.robots == {}
    assert same_ranges(peer.last_round(node), expected_ranges(cfg, node, {}))


def test_silence_removes_a_plain_client_but_not_one_with_a_live_token(cfg, network, keys, peer):
    node = make_node(cfg, network)
    holder = network.bus()
    holder.token(keys.robot_alive("r2"))
    t0 = time.time()
    peer.pose("r1", *ROBOT_XY)  # a plain client: no token
    peer.pose("r2", 0.2, 0.8)
    step(node, network, now=t0)
    step(node, network, now=t0 + TIMEOUT_S - 0.5)
    assert set(node.world.robots) == {"r1", "r2"}
    step(node, network, now=t0 + TIMEOUT_S + 0.5)
    assert set(node.world.robots) == {"r2"}
    assert same_ranges(peer.last_round(node), expected_ranges(cfg, node, {"r2": (0.2, 0.8, CONFIG_R)}))
    # it speaks again: a new arrival
    peer.pose("r1", *ROBOT_XY)
    step(node, network, now=t0 + TIMEOUT_S + 0.6)
    assert set(node.world.robots) == {"r1", "r2"} and node.counters.robots_arrived == 3


def test_removal_reaches_the_running_nodes_world_within_2_s(cfg, network, keys, peer):
    node = make_node(cfg, network)
    stop = threading.Event()
    loop = threading.Thread(target=node.run, args=(stop,), kwargs={"duration_s": 10.0}, daemon=True)
    loop.start()
    try:
        peer.pose("r1", *ROBOT_XY)
        wait_for_sync(lambda: "r1" in node.world.robots, timeout_s=2.0, interval_s=0.01, what="arrival")
        t_leave = time.monotonic()
        peer.bus.put(keys.robot_leave("r1"), RobotLeave().to_bytes())
        wait_for_sync(lambda: not node.world.robots, timeout_s=2.0, interval_s=0.01, what="removal")
        assert time.monotonic() - t_leave < 2.0
    finally:
        stop.set()
        loop.join(5.0)
    assert not loop.is_alive()


def test_malformed_robot_and_fleet_messages_are_counted_and_dropped(cfg, network, keys, peer, caplog):
    node = make_node(cfg, network)
    peer.pose("r1", *ROBOT_XY)
    step(node, network)
    with caplog.at_level(logging.WARNING, logger="sensor_nodes.node"):
        peer.bus.put(keys.robot_join("r2"), b'{"radius_m": -1}')
        peer.bus.put(keys.robot_leave("r1"), b"not json")  # not obeyed
        peer.bus.put(keys.robot_goal("r1"), b'{"radius_m": 0.08}')  # neither a point nor a cell
        peer.bus.put(keys.ccd_fleet, b'{"robots": 3}')
        peer.bus.token(f"{keys.prefix}/robots/r.odd/alive")  # no robot id
        network.settle()
        assert node.tick() > 0  # the round still goes out
    assert node.counters.commands_malformed == 5
    assert caplog.text.count("ignored malformed message") == 5
    assert node.world.robots == {"r1": (*ROBOT_XY, CONFIG_R)}
