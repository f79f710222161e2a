"""ViewerState (sans-IO): protocol bytes in, the deployment's picture and change names out."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from ccd_server.viewer.keyclass import classify
from ccd_server.viewer.state import ViewerState
from wsn_common.errors import MessageError
from wsn_common.protocol import (
    CcdStatus, Goal, Keys, MapUpdate, PathMsg, PlanReason, Pose, SensorAnnouncement, SensorInfo, WorldEvent,
    WorldState, encode_readings,
)

K = Keys("wsn")


def snapshot(version: int, S: np.ndarray, **extra) -> bytes:
    buf = io.BytesIO()
    arrays = {n: np.full(S.shape, 0.1 * (i + 1)) for i, n in enumerate("UEOAI")}
    np.savez_compressed(buf, S=S.astype(np.float64), resolution_m=np.asarray(0.5),
                        map_version=np.asarray(version, dtype=np.int64),
                        truth=np.zeros(S.shape, np.uint8), robot_radius_m=np.asarray(0.1),
                        **arrays, **extra)
    return buf.getvalue()


def update(version: int, base: int | None, rect, value: int, shape=(4, 6)) -> bytes:
    r0, r1, c0, c1 = rect
    lv = np.full((r1 - r0, c1 - c0), value, np.uint8)
    return MapUpdate.of_patches(map_version=version, base_version=base, shape=shape, resolution_m=0.5,
                                patches=[(list(rect), lv)], stamp=1.0).to_bytes()


def test_classify_keys():
    assert classify("wsn", K.readings("n1"))[0].name == "readings"
    assert classify("wsn", K.tile_readings("r0c0", "n1"))[0].name == "tile_readings"
    assert classify("wsn", K.robot_pose("r1")) [0].name == "pose"
    assert classify("wsn", K.robot_pose("r1"))[1] == "r1"
    assert classify("wsn", K.ccd_map_updates)[0].name == "map_update"
    assert classify("wsn", K.ccd_map)[0].name == "map"
    assert classify("wsn", K.tile_sums("r0c1")) == (classify("wsn", K.tile_sums("x"))[0], "r0c1")
    assert classify("wsn", "other/ccd/map") is None
    assert classify("a/b", "a/b/ccd/status")[0].name == "status"
    assert classify("wsn", "wsn/robots/r1/unknown") is None


def test_snapshot_then_updates_by_version():
    st = ViewerState()
    assert st.needs_snapshot and st.map_version is None
    S = np.zeros((4, 6))
    S[0, 0] = 1.0
    assert st.apply_snapshot(snapshot(10, S)) == {"map"}
    assert st.grid.shape == (4, 6) and st.grid.width_m == 3.0 and st.grid.height_m == 2.0
    assert st.map_version == 10 and not st.needs_snapshot
    assert set(st.layers) == {"S", "U", "E", "O", "A", "I", "truth"}
    assert st.layers["S"].dtype == np.float32 and st.layers["S"][0, 0] == 1.0
    assert st.default_radius_m == pytest.approx(0.1)
    assert st.on_message(K.ccd_map_updates, update(12, 10, (1, 3, 2, 4), 255), 0.0) == {"map"}
    assert st.map_version == 12 and np.all(st.layers["S"][1:3, 2:4] == 1.0)
    assert st.layers["S"][0, 1] == 0.0
    # older or equal: ignored
    assert st.on_message(K.ccd_map_updates, update(11, 10, (0, 4, 0, 6), 0), 0.0) == set()
    assert st.layers["S"][1, 2] == 1.0 and st.counters.updates_ignored == 1
    # a gap (base 14 > 12): applied, but a snapshot is needed
    assert st.on_message(K.ccd_map_updates, update(15, 14, (3, 4, 0, 1), 51), 0.0) == {"map"}
    assert st.needs_snapshot and st.counters.updates_missed == 1
    assert st.layers["S"][3, 0] == pytest.approx(0.2)
    # a snapshot at 14 joins the buffered update 15 (base 14): the gap is closed
    st.apply_snapshot(snapshot(14, np.zeros((4, 6))))
    assert st.map_version == 15 and not st.needs_snapshot
    assert st.layers["S"][3, 0] == pytest.approx(0.2) and st.layers["S"][1, 2] == 0.0


def test_updates_before_snapshot_are_buffered():
    st = ViewerState()
    assert st.on_message(K.ccd_map_updates, update(5, 4, (0, 1, 0, 1), 255), 0.0) == set()
    assert st.needs_snapshot
    st.apply_snapshot(snapshot(4, np.zeros((4, 6))))
    assert st.map_version == 5 and st.layers["S"][0, 0] == 1.0 and not st.needs_snapshot
    # a snapshot that does not join the buffer (base 7 > 4) keeps needs_snapshot on
    st2 = ViewerState()
    st2.on_message(K.ccd_map_updates, update(8, 7, (0, 1, 0, 1), 255), 0.0)
    st2.apply_snapshot(snapshot(4, np.zeros((4, 6))))
    assert st2.needs_snapshot and st2.map_version == 8


def test_malformed_is_counted_not_raised():
    st = ViewerState()
    assert st.on_message(K.ccd_status, b"{not json", 0.0) == set()
    assert st.apply_snapshot(b"not a zip") == set()
    bad = json.loads(update(3, 2, (0, 1, 0, 1), 1))
    bad["rects"] = [[0, 9, 0, 1]]
    assert st.on_message(K.ccd_map_updates, json.dumps(bad).encode(), 0.0) == set()
    assert st.counters.malformed == 3
    with pytest.raises(MessageError):
        MapUpdate.model_validate(bad).patches()


def test_old_form_update_without_rects():
    st = ViewerState()
    st.apply_snapshot(snapshot(1, np.zeros((4, 6))))
    import base64
    old = MapUpdate(map_version=2, region=[0, 2, 0, 2], shape=[4, 6], resolution_m=0.5,
                    safe_u8_b64=base64.b64encode(bytes([255, 0, 0, 255])).decode(), stamp=1.0)
    st.on_message(K.ccd_map_updates, old.to_bytes(), 0.0)
    assert st.layers["S"][0, 0] == 1.0 and st.layers["S"][0, 1] == 0.0 and st.map_version == 2


def test_robots_plans_status():
    st = ViewerState(default_radius_m=0.08)
    assert st.on_message(K.robot_pose("r1"), Pose(x=1, y=2, theta=0.5, stamp=3.0).to_bytes(), 9.0) == {"robots"}
    r = st.robots["r1"]
    assert (r.x, r.y, r.theta, r.radius_m, r.stamp, r.last_seen_s) == (1, 2, 0.5, 0.08, 3.0, 9.0)
    assert st.on_message(K.robot_goal("r1"), Goal(cell=4, radius_m=0.2).to_bytes(), 9.0) == {"robots"}
    assert st.robots["r1"].radius_m == 0.2
    p = PathMsg(plan_id=7, map_version=3, waypoints=[(1, 2), (3, 4)], cost=1.0, reason="new_goal", stamp=1.0)
    assert st.on_message(K.robot_path("r1"), p.to_bytes(), 9.0) == {"plans"}
    assert st.on_message(K.robot_path("r1"), p.model_copy(update={"reason": PlanReason.REFRESH}).to_bytes(), 9.0) == set()
    late = p.model_copy(update={"plan_id": 6, "waypoints": []})
    assert st.on_message(K.robot_path("r1"), late.to_bytes(), 9.0) == set()
    assert st.plans["r1"].plan_id == 7 and st.plans["r1"].waypoints == [(1, 2), (3, 4)]
    status = CcdStatus(map_version=44, nodes_alive=1, sensors_alive=2, sensors_known=2,
                       readings_received=0, readings_applied=0, readings_filtered=0, readings_rejected=0,
                       readings_dropped=0, readings_lost=0, readings_pending=0, batches_malformed=0,
                       uptime_s=1.0)
    assert st.on_message(K.ccd_status, status.to_bytes(), 9.5) == {"status"}
    assert st.status["map_version"] == 44 and st.status_map_version() == 44 and st.status_s == 9.5
    st.on_message(K.readings("n1"), encode_readings([1], [0], [1.0], [0.1]), 9.0)
    assert st.counters.readings_batches == 1


def test_sensors_and_liveliness():
    st = ViewerState()
    ann = SensorAnnouncement(node_id="n1", stamp=1.0, sensors=[
        SensorInfo(id=3, x_m=0.5, y_m=1.0, heading_rad=0, aperture_deg=90, max_range_m=0.3),
        SensorInfo(id=4, x_m=1.5, y_m=1.0, heading_rad=0, aperture_deg=90, max_range_m=0.3)])
    assert st.on_message(K.sensors("n1"), ann.to_bytes(), 1.0) == {"sensors"}
    v = st.sensors["n1"]
    assert list(v.ids) == [3, 4] and list(v.x) == [0.5, 1.5] and v.alive
    assert st.on_liveliness(K.node_token("n1"), False, 2.0) == {"sensors"}
    assert not st.sensors["n1"].alive
    assert st.on_liveliness(K.node_token("n1"), False, 2.0) == set()
    assert st.on_liveliness(K.node_token("n1"), True, 3.0) == {"sensors"}
    assert st.on_liveliness(K.node_token("n2"), True, 3.0) == {"sensors"}
    assert st.sensors["n2"].ids.size == 0


def test_obstacles_from_state_and_events():
    st = ViewerState()
    rect = {"type": "rect", "min": [1.0, 1.0], "max": [2.0, 2.0]}
    ws = WorldState(node_id="n1", scenario_t=1.0, obstacles=[{"id": "box", "shape": rect}])
    assert st.on_message(K.world_state("n1"), ws.to_bytes(), 1.0) == {"obstacles"}
    assert st.obstacles == {"box": rect} and not st.needs_world_state
    assert st.on_message(K.world_state("n2"), ws.model_copy(update={"node_id": "n2"}).to_bytes(), 1.0) == set()
    ev = WorldEvent(node_id="n1", obstacle_id="pillar", op="added", scenario_t=2.0, stamp=2.0)
    assert st.on_message(K.world_events("n1"), ev.to_bytes(), 2.0) == set()
    assert st.needs_world_state
    gone = ev.model_copy(update={"obstacle_id": "box", "op": "removed"})
    assert st.on_message(K.world_events("n1"), gone.to_bytes(), 2.0) == {"obstacles"}
    assert st.obstacles == {}
