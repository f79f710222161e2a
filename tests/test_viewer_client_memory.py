"""ViewerClient (the viewer's shell) over ``MemoryNetwork``: it subscribes, queries, records
and feeds its outputs with no Zenoh at all."""

from __future__ import annotations

import io

import numpy as np

from ccd_server.viewer.client import ViewerClient
from wsn_common.config import config_from_dict
from wsn_common.protocol import (
    CcdStatus, Keys, MapUpdate, Pose, SensorAnnouncement, SensorInfo, WorldState,
)

K = Keys()


def npz(version: int) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, S=np.zeros((8, 8)), resolution_m=np.asarray(0.5), map_version=np.asarray(version))
    return buf.getvalue()


STATUS = CcdStatus(map_version=4, nodes_alive=1, sensors_alive=1, sensors_known=1, readings_received=0,
                   readings_applied=0, readings_filtered=0, readings_rejected=0, readings_dropped=0,
                   readings_lost=0, readings_pending=0, batches_malformed=0, uptime_s=1.0)


class Recorder:
    """What ``ViewerClient`` calls of an ``McapRecorder``."""

    def __init__(self):
        self.keys: list[str] = []
        self.live: list[tuple[str, bool]] = []

    def raw(self, key, payload, t):
        self.keys.append(key)

    def liveliness(self, key, alive, t):
        self.live.append((key, alive))


def test_client_queries_feeds_and_records(network):
    ccd = network.bus()
    ccd.queryable(K.ccd_map, lambda key, params: (npz(4), False))
    ccd.queryable(K.ccd_status, lambda key, params: (STATUS.to_bytes(), True))
    node = network.bus()
    ann = SensorAnnouncement(node_id="n1", stamp=1.0, sensors=[
        SensorInfo(id=0, x_m=0.5, y_m=0.5, heading_rad=0, aperture_deg=90, max_range_m=0.3)])
    node.queryable(K.sensors("n1"), lambda key, params: (ann.to_bytes(), True))
    rect = {"type": "rect", "min": [1.0, 1.0], "max": [2.0, 2.0]}
    node.queryable(K.world_state("n1"), lambda key, params: (
        WorldState(node_id="n1", scenario_t=0.0, obstacles=[{"id": "b", "shape": rect}]).to_bytes(), True))
    node.token(K.node_token("n1"))
    cfg = config_from_dict({"viewer": {"status_interval_s": 0.01}})
    rec = Recorder()
    seen: list[set[str]] = []
    client = ViewerClient(cfg, network.bus(), outputs=[lambda changed, now: seen.append(changed)], recorder=rec)
    client.start()
    for _ in range(40):
        network.settle()
        client.step(0.01)
        st = client.state
        if st.map_version is not None and st.sensors.get("n1") is not None and st.sensors["n1"].ids.size \
                and st.obstacles and st.status:
            break
    st = client.state
    assert st.map_version == 4 and st.grid.shape == (8, 8)
    assert list(st.sensors["n1"].ids) == [0] and st.sensors["n1"].alive
    assert st.obstacles == {"b": rect} and st.status["map_version"] == 4
    # a live update and a pose reach the state, the recorder and the outputs
    upd = MapUpdate.of_patches(map_version=5, base_version=4, shape=[8, 8], resolution_m=0.5,
                               patches=[([0, 1, 0, 2], np.array([[255, 255]], np.uint8))], stamp=1.0)
    ccd.put(K.ccd_map_updates, upd.to_bytes())
    node.put(K.robot_pose("r1"), Pose(x=1.0, y=2.0, stamp=1.0).to_bytes())
    network.settle()
    changed = client.step(0.05)
    network.settle()
    changed |= client.step(0.01)
    assert {"map", "robots"} <= changed and {"map", "robots"} <= set().union(*seen)
    assert st.map_version == 5 and st.layers["S"][0, 1] == 1.0 and "r1" in st.robots
    assert K.ccd_map_updates in rec.keys and K.ccd_map in rec.keys and K.ccd_status in rec.keys
    assert (K.node_token("n1"), True) in rec.live
    client.close()


def test_a_failing_output_does_not_stop_the_others(network):
    cfg = config_from_dict({})
    calls = []

    def broken(changed, now):
        raise RuntimeError("boom")

    client = ViewerClient(cfg, network.bus(), outputs=[broken, lambda c, n: calls.append(c)])
    client.start()
    network.settle()
    client.step(0.01)
    assert calls
    client.close()
