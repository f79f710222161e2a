"""SensorNode with the wireless switches (cfg.wireless) over the in-memory transport."""

from __future__ import annotations

import time

import numpy as np
import pytest

from ccd_server.mapping.map_core import MapCore
from sensor_nodes.node import SensorNode
from sensor_nodes.routing import node_share
from wsn_common.config import config_from_dict
from wsn_common.geometry import scenario_sensors
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import Keys, SensorAnnouncement, decode_readings

SMALL = {  # 1 m x 1 m, 16 cells, 64 sensors, one box in the top-left cell
    "name": "small",
    "area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
    "world": {"obstacles": [{"id": "box", "shape": {"type": "rect", "min": [0.05, 0.8], "max": [0.12, 0.9]}}]},
}


def config(**wireless):
    return config_from_dict({**SMALL, "wireless": wireless})


class Heard:
    def __init__(self, network: MemoryNetwork, key: str) -> None:
        self.bus = network.bus()
        self.payloads: list[bytes] = []
        self.bus.subscribe(key, lambda k, p: self.payloads.append(p))


def start_node(cfg, network):
    node = SensorNode(cfg, "node0", node_share(len(scenario_sensors(cfg)), 1, 0), network.bus(), epoch=1000.0)
    heard = Heard(network, Keys(cfg.network.prefix).readings("node0"))
    node.start()
    network.settle()
    return node, heard


def ticks(node, network, n, period_s=0.05):
    for k in range(n):
        node.tick(now=1000.0 + k * period_s)
    network.settle()


def test_defaults_leave_the_node_as_it_was(network):
    node, heard = start_node(config_from_dict(SMALL), network)
    assert node.link is None and node.schedule is None and node.crosstalk is None
    ticks(node, network, 5)
    assert len(heard.payloads) == 5 and all(decode_readings(p).shape[0] == 64 for p in heard.payloads)


def test_a_lossy_link_publishes_fewer_batches_and_the_ccd_counts_the_gaps_as_lost(network):
    cfg = config(link_loss=0.3, seed=4)
    node, heard = start_node(cfg, network)
    ticks(node, network, 80)
    c = node.counters
    assert c.batches_sent == 80 and 0 < c.batches_lost_link < 80
    assert len(heard.payloads) == c.batches_sent - c.batches_lost_link
    assert c.readings_lost_link == 64 * c.batches_lost_link
    core = MapCore(cfg, with_baselines=False)
    core.on_node_alive("node0")
    core.on_announcement(SensorAnnouncement.from_bytes(node.announcement().to_bytes()), "node0")
    core.on_batches([("node0", p) for p in heard.payloads])
    rounds = sorted({int(decode_readings(p)["seq"][0]) for p in heard.payloads})
    inner_gaps = (rounds[-1] - rounds[0] + 1) - len(rounds)  # lost rounds between two received
    assert inner_gaps > 0
    assert core.counters.lost == 64 * inner_gaps
    assert core.counters.applied == 64 * len(rounds)


def test_a_late_link_publishes_from_its_sender_thread_without_blocking_the_loop(network):
    cfg = config(link_delay_s=0.4, link_jitter_s=0.05)
    node, heard = start_node(cfg, network)
    t0 = time.monotonic()
    for _ in range(4):
        node.tick()
    assert time.monotonic() - t0 < 0.4  # the loop did not wait for the radio
    network.settle()
    assert heard.payloads == []  # still in flight
    node.close_radio()  # lets them go out at their due times
    network.settle()
    assert len(heard.payloads) == 4
    assert sorted(int(decode_readings(p)["seq"][0]) for p in heard.payloads) == [0, 1, 2, 3]


def test_the_colouring_schedule_reads_one_slot_per_tick(network):
    cfg = config(schedule="colouring")
    node, heard = start_node(cfg, network)
    sched = node.schedule
    assert sched is not None and sched.n_slots > 1
    ticks(node, network, 2 * sched.n_slots)
    ids = [decode_readings(p)["sensor_id"] for p in heard.payloads]
    assert len(ids) == 2 * sched.n_slots
    for k, got in enumerate(ids):
        want = node.sensors.ids[sched.firing(sched.slot_at(k * 0.05))]
        assert np.array_equal(np.sort(got), np.sort(want))
    counts = np.bincount(np.concatenate(ids), minlength=64)
    assert (counts == 2).all()  # every sensor twice in two cycles: rate_hz / n_slots each


@pytest.mark.parametrize("schedule", ["none", "colouring"])
def test_crosstalk_only_without_a_schedule(network, schedule):
    cfg = config_from_dict({**SMALL, "world": {"obstacles": []},
                            "wireless": {"crosstalk": True, "crosstalk_prob": 1.0, "schedule": schedule}})
    node, heard = start_node(cfg, network)
    ticks(node, network, 10)
    ranges = np.concatenate([decode_readings(p)["range_m"] for p in heard.payloads])
    if schedule == "none":
        # an empty world: every echo is a neighbour's pulse (facing diagonal partners at 0.177 m)
        assert node.counters.readings_crosstalk > 0
        assert np.isfinite(ranges).mean() > 0.5
    else:
        assert node.counters.readings_crosstalk == 0
        assert np.isnan(ranges).all()
