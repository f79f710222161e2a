"""The viewer against a live in-process CCD on real loopback Zenoh: the Foxglove server seen by
a plain WebSocket client (subprotocol ``foxglove.sdk.v1``), the MCAP recording read back with
the ``mcap`` library, and its replay (into a state, and onto a bus)."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import struct
import threading
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")
websockets = pytest.importorskip("websockets")
pb = pytest.importorskip("google.protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from ccd_server.service.map_service import MapService  # noqa: E402
from ccd_server.viewer.bridge import FoxgloveSink, SceneBridge  # noqa: E402
from ccd_server.viewer.client import ViewerClient  # noqa: E402
from ccd_server.viewer.recorder import McapRecorder  # noqa: E402
from ccd_server.viewer.replay import BusTarget, play, raw_samples, recording_prefix  # noqa: E402
from ccd_server.viewer.state import ViewerState  # noqa: E402
from sensor_nodes.node import SensorNode, node_share  # noqa: E402
from wsn_common.config import config_from_dict  # noqa: E402
from wsn_common.geometry import scenario_sensors  # noqa: E402
from wsn_common.io.endpoints import free_endpoint, free_port  # noqa: E402
from wsn_common.io.zenoh_bus import Bus  # noqa: E402
from wsn_common.protocol import Goal, Keys, MapUpdate, PathMsg, PlanReason, Pose  # noqa: E402

from conftest import wait_for  # noqa: E402

SMALL = {
    "name": "small",
    "area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
    "world": {"obstacles": [{"id": "box", "shape": {"type": "rect", "min": [0.05, 0.8], "max": [0.12, 0.9]}}]},
    "aggregation": {"window_s": 30.0},
    "viewer": {"snapshot_interval_s": 0.5, "status_interval_s": 0.25, "map_publish_interval_s": 0.1,
               "record_map_interval_s": 0.3},
}
SCHEMAS = {"/map": "foxglove.Grid", "/map/occupancy": "foxglove.Grid", "/robots": "foxglove.SceneUpdate",
           "/plans": "foxglove.SceneUpdate", "/sensors": "foxglove.SceneUpdate",
           "/obstacles": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms", "/status": "wsn.CcdStatus"}


def proto_class(schema_b64: str, name: str):
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def grid_field(grid, name: str) -> np.ndarray:
    """One float32 field of a decoded foxglove.Grid as a raster with row 0 = top (ours)."""
    field = next(f for f in grid.fields if f.name == name)
    rows = len(grid.data) // grid.row_stride
    raw = np.frombuffer(grid.data, np.uint8).reshape(rows, grid.row_stride)
    cells = raw[:, :grid.column_count * grid.cell_stride].reshape(rows, grid.column_count, grid.cell_stride)
    vals = np.ascontiguousarray(cells[:, :, field.offset:field.offset + 4]).view("<f4")[:, :, 0]
    return vals[::-1]  # Grid rows go along +y from the origin


class Live:
    """A CCD map service, a sensor node ticking in a thread, and a viewer with a Foxglove server
    and a recorder, all on one loopback hub."""

    def __init__(self, tmp_path):
        self.cfg = config_from_dict(json.loads(json.dumps(SMALL)))
        self.keys = Keys(self.cfg.network.prefix)
        self.endpoint = free_endpoint()
        self.path = tmp_path / "run.mcap"
        self.stop_node = threading.Event()
        self.stop_view = threading.Event()

    async def start(self):
        cfg = self.cfg
        self.ccd_bus = Bus.open(cfg.network, listen=[self.endpoint], connect=[])
        self.service = MapService(cfg, self.ccd_bus)
        await self.service.start()
        self.node_bus = Bus.open(cfg.network, connect=[self.endpoint])
        self.node = SensorNode(cfg, "node0", node_share(len(scenario_sensors(cfg)), 1, 0), self.node_bus,
                               epoch=time.time())
        self.node.start()
        self.view_bus = Bus.open(cfg.network, connect=[self.endpoint])
        self.recorder = McapRecorder(self.path, cfg.network.prefix, map_interval_s=cfg.viewer.record_map_interval_s)
        self.fox = FoxgloveSink("127.0.0.1", free_port(), map_interval_s=cfg.viewer.map_publish_interval_s)
        self.client = ViewerClient(cfg, self.view_bus, recorder=self.recorder, readings=True)
        self.versions: list[int] = []
        self.client.outputs.append(SceneBridge(self.client.state, [self.fox, self.recorder],
                                               grid_max_points=cfg.viewer.grid_max_points,
                                 repeat_s=cfg.viewer.scene_repeat_s, map_max_duty=cfg.viewer.map_max_duty).publish)
        self.client.outputs.append(lambda changed, now: self.versions.append(self.client.state.map_version or 0))
        self.client.start()
        self.view_thread = threading.Thread(target=self.client.run, args=(self.stop_view,), daemon=True)
        self.view_thread.start()
        self.t0 = time.time()
        self.node_thread = threading.Thread(target=self._tick, daemon=True)
        self.node_thread.start()

    def _tick(self):
        while not self.stop_node.wait(0.05):
            self.node.tick()

    def stop_viewer(self):
        self.stop_view.set()
        self.view_thread.join(timeout=10)
        self.client.close()
        self.recorder.close()
        self.duration_s = time.time() - self.t0

    async def close(self):
        self.stop_node.set()
        self.node_thread.join(timeout=5)
        if not self.stop_view.is_set():
            self.stop_viewer()
        self.fox.close()
        await self.service.stop()
        for b in (self.view_bus, self.node_bus, self.ccd_bus):
            b.close()


@pytest.fixture
async def live(tmp_path):
    lv = Live(tmp_path)
    await lv.start()
    yield lv
    await lv.close()


async def robot_traffic(live: Live):
    """A robot's pose and goal and the CCD's plan for it (no navigation service here)."""
    k = live.keys
    for i in range(5):
        live.node_bus.put(k.robot_pose("r1"), Pose(x=0.3 + 0.01 * i, y=0.4, theta=0.3, stamp=time.time()).to_bytes(),
                          command=True)
        await asyncio.sleep(0.05)
    live.node_bus.put(k.robot_goal("r1"), Goal(x=0.8, y=0.2, radius_m=0.05).to_bytes(), command=True)
    live.node_bus.put(k.robot_path("r1"), PathMsg(plan_id=3, map_version=1, waypoints=[(0.3, 0.4), (0.8, 0.2)],
                                                  cost=1.0, reason=PlanReason.NEW_GOAL, stamp=time.time()).to_bytes(),
                      command=True)


async def test_foxglove_server_advertises_and_map_equals_npz(live):
    await robot_traffic(live)
    st = live.client.state
    await wait_for(lambda: st.robots and st.plans and st.obstacles and st.sensors and st.status,
                   timeout_s=10, what="the viewer sees robots, plans, obstacles, sensors, status")
    uri = f"ws://127.0.0.1:{live.fox.port}"
    async with websockets.connect(uri, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[int, dict] = {}
        deadline = time.monotonic() + 10
        while set(SCHEMAS) - {c["topic"] for c in channels.values()} and time.monotonic() < deadline:
            msg = await asyncio.wait_for(ws.recv(), timeout=5)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["id"]: c for c in json.loads(msg)["channels"]})
        by_topic = {c["topic"]: c for c in channels.values()}
        assert {t: by_topic[t]["schemaName"] for t in SCHEMAS} == SCHEMAS
        subs = [{"id": i + 1, "channelId": by_topic[t]["id"]} for i, t in enumerate(SCHEMAS)]
        sub_topic = {s["id"]: t for s, t in zip(subs, SCHEMAS)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        # quiet map: the node stops; wait for a snapshot of the final version
        live.stop_node.set()
        live.node_thread.join(timeout=5)
        await wait_for(lambda: live.service.version > 0, what="a map")
        v_final = live.service.version
        await asyncio.sleep(0.3)
        v_final = live.service.version
        n_snap = st.counters.snapshots
        await wait_for(lambda: st.counters.snapshots >= n_snap + 2 and st.layers_version == v_final,
                       timeout_s=10, what="a snapshot of the final map")
        t_snap = time.time()
        got: dict[str, object] = {}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            msg = await asyncio.wait_for(ws.recv(), timeout=5)
            if isinstance(msg, bytes) and msg[0] == 1:
                sub_id, log_ns = struct.unpack_from("<IQ", msg, 1)
                topic = sub_topic[sub_id]
                if topic != "/map" or log_ns / 1e9 > t_snap:
                    got[topic] = msg[13:]
            if set(SCHEMAS) <= set(got):
                break
        assert set(got) == set(SCHEMAS)
        decoded = {t: proto_class(by_topic[t]["schema"], SCHEMAS[t]).FromString(got[t])
                   for t in SCHEMAS if by_topic[t]["encoding"] == "protobuf"}
    replies = await asyncio.get_running_loop().run_in_executor(None, live.view_bus.get, live.keys.ccd_map, 3.0)
    npz = dict(np.load(io.BytesIO(replies[0][1])))
    assert int(npz["map_version"]) == v_final
    grid = decoded["/map"]
    assert grid.frame_id == "map" and grid.column_count == npz["S"].shape[1]
    assert grid.cell_size.x == pytest.approx(0.025) and grid.pose.position.x == 0 and grid.pose.position.y == 0
    assert [f.name for f in grid.fields] == ["S", "U", "E", "O", "A", "I", "truth"]
    for name in ("S", "U", "I", "truth"):
        np.testing.assert_array_equal(grid_field(grid, name), npz[name].astype(np.float32))
    assert npz["truth"][3:8, 2:5].any() and npz["S"].max() > 0.5  # the box, and some safe space
    occ = decoded["/map/occupancy"]
    occ_data = np.frombuffer(occ.data, np.int8).reshape(-1, occ.column_count)
    np.testing.assert_array_equal(occ_data, npz["occupancy_grid"])
    robots = decoded["/robots"]
    assert [e.id for e in robots.entities] == ["robot/r1"]
    assert robots.entities[0].cylinders[0].size.x == pytest.approx(0.1)  # the goal's radius_m
    assert decoded["/plans"].entities[0].lines[0].points[-1].x == pytest.approx(0.8)
    assert len(decoded["/sensors"].entities[0].spheres) == 64
    assert [e.id for e in decoded["/obstacles"].entities] == ["obstacle/box"]
    assert decoded["/tf"].transforms[0].child_frame_id == "r1/base_link"
    assert json.loads(got["/status"])["sensors_alive"] == 64


async def test_recording_read_back_and_replayed(live, tmp_path):
    await robot_traffic(live)
    await asyncio.sleep(2.0)
    live.stop_node.set()
    live.node_thread.join(timeout=5)
    await asyncio.sleep(0.5)
    live.stop_viewer()
    duration = live.duration_s
    k = live.keys
    with open(live.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = summary.schemas
        topics = {ch.topic: ch for ch in summary.channels.values()}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    for topic, name in SCHEMAS.items():
        assert schemas[topics[topic].schema_id].name == name, topic
    raw = {k.ccd_map_updates: "wsn.MapUpdate", k.ccd_status: "wsn.CcdStatus", k.sensors("node0"): "wsn.SensorAnnouncement",
           k.robot_pose("r1"): "wsn.Pose", k.robot_goal("r1"): "wsn.Goal", k.robot_path("r1"): "wsn.PathMsg",
           k.world_state("node0"): "wsn.WorldState", k.node_token("node0"): "wsn.Liveliness"}
    for topic, name in raw.items():
        assert schemas[topics[topic].schema_id].name == name, topic
        assert schemas[topics[topic].schema_id].encoding == "jsonschema"
    for topic in (k.readings("node0"), k.ccd_map):
        assert topics[topic].message_encoding == "application/octet-stream" and topics[topic].metadata["format"]
    # plausible counts for the duration (status every 0.25 s, updates at most every 0.1 s, 20 Hz rounds)
    assert duration / 0.25 * 0.5 <= counts[k.ccd_status] <= duration / 0.25 + 2
    assert 1 <= counts[k.ccd_map_updates] <= duration / 0.1 + 1
    assert counts[k.readings("node0")] >= 10 and counts[k.robot_pose("r1")] == 5
    assert 1 <= counts["/map"] <= duration / 0.3 + 2
    assert counts["/map/occupancy"] == counts[k.ccd_map] >= 1

    # replay into a state: the same map versions, the same final raster
    assert recording_prefix(live.path) == "wsn"
    live_versions = [MapUpdate.from_bytes(s.payload).map_version for s in raw_samples(live.path)
                     if s.key_class == "map_update"]
    state = ViewerState()
    seen = []
    for s in raw_samples(live.path):
        if s.is_liveliness:
            state.on_liveliness(s.key, s.alive, s.t_s)
        elif "map" in state.on_message(s.key, s.payload, s.t_s):
            seen.append(state.map_version)
    assert state.map_version == live.client.state.map_version
    np.testing.assert_array_equal(state.layers["S"], live.client.state.layers["S"])
    assert set(live_versions) - {v for v in seen} <= {v for v in live_versions if v <= min(seen)}
    assert "r1" in state.robots and "box" in state.obstacles

    # replay onto a fresh bus (no CCD there): a viewer on it ends at the same version
    ep = free_endpoint()
    with Bus.open(live.cfg.network, listen=[ep], connect=[]) as hub, \
            Bus.open(live.cfg.network, connect=[ep]) as vbus:
        viewer = ViewerClient(live.cfg, vbus)
        viewer.start()
        stop = threading.Event()
        th = threading.Thread(target=viewer.run, args=(stop,), daemon=True)
        th.start()
        await asyncio.sleep(0.5)
        n = await asyncio.get_running_loop().run_in_executor(
            None, lambda: play(raw_samples(live.path), BusTarget(hub), speed=4.0))
        assert n > 0
        try:
            await wait_for(lambda: viewer.state.map_version == live.client.state.map_version,
                           timeout_s=10, what="the replayed map version")
        finally:
            stop.set()
            th.join(timeout=5)
            viewer.close()
        assert "r1" in viewer.state.robots and viewer.state.sensors["node0"].ids.size == 64
