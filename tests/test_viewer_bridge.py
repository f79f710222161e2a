"""SceneBridge with a fake sink: what is sent when, the /map row order, decimation, replay timing."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("foxglove")
pb = pytest.importorskip("google.protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from ccd_server.viewer.bridge import TOPICS, SceneBridge  # noqa: E402
from ccd_server.viewer.replay import RawSample, play  # noqa: E402
from ccd_server.viewer.scene import grid_layout  # noqa: E402
from ccd_server.viewer.state import ViewerState  # noqa: E402
from test_viewer_state import K, snapshot  # noqa: E402
from wsn_common.protocol import Pose  # noqa: E402


class FakeSink:
    def __init__(self, map_interval_s: float, subscribed: set[str] | None = None) -> None:
        self.map_interval_s = map_interval_s
        self.topics: dict[str, object] = {}
        self.sent: list[tuple[str, bytes, int]] = []
        self.subscribed = subscribed

    def add_topic(self, topic) -> None:
        self.topics[topic.name] = topic

    def log(self, topic: str, data: bytes, t_ns: int) -> None:
        self.sent.append((topic, data, t_ns))

    def of(self, topic: str) -> list[bytes]:
        return [d for t, d, _ in self.sent if t == topic]


class WantingSink(FakeSink):
    def wants(self, topic: str) -> bool:
        return topic in (self.subscribed or set())


def decode(topic: str, data: bytes):
    t = TOPICS[topic]
    fds = descriptor_pb2.FileDescriptorSet.FromString(t.schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(t.schema_name)).FromString(data)


def test_map_rows_flipped_rate_bound_and_scene_on_change():
    S = np.arange(24, dtype=np.float64).reshape(4, 6) / 24
    st = ViewerState()
    st.apply_snapshot(snapshot(3, S))
    sink = FakeSink(map_interval_s=1.0)
    bridge = SceneBridge(st, [sink], grid_max_points=10_000, repeat_s=100.0)
    assert set(sink.topics) == set(TOPICS)
    bridge.publish({"map"}, 10.0)
    grids = sink.of("/map")
    assert len(grids) == 1 and len(sink.of("/map/occupancy")) == 0  # no occupancy_grid in this snapshot
    g = decode("/map", grids[0])
    assert g.column_count == 6 and g.cell_stride == 4 * 7 and g.row_stride == 4 * 7 * 6
    data = np.frombuffer(g.data, "<f4").reshape(4, 6, 7)
    np.testing.assert_array_equal(data[0, :, 0], S[-1].astype(np.float32))  # first Grid row = bottom
    np.testing.assert_array_equal(data[::-1, :, 0], S.astype(np.float32))
    bridge.publish({"map"}, 10.5)  # within map_interval_s: held back
    assert len(sink.of("/map")) == 1
    bridge.publish(set(), 11.1)  # due now
    assert len(sink.of("/map")) == 2
    n_robots = len(sink.of("/robots"))
    st.on_message(K.robot_pose("r1"), Pose(x=1, y=1, stamp=1.0).to_bytes(), 11.2)
    bridge.publish({"robots"}, 11.2)
    assert len(sink.of("/robots")) == n_robots + 1 and len(sink.of("/tf")) >= 1
    r = decode("/robots", sink.of("/robots")[-1])
    assert r.deletions[0].type == 1 and r.entities[0].id == "robot/r1"  # replace-all, then the robot


def test_unsubscribed_topics_are_not_built_and_scenes_repeat():
    st = ViewerState()
    st.apply_snapshot(snapshot(3, np.zeros((4, 6))))
    sink = WantingSink(map_interval_s=0.0, subscribed={"/robots"})
    bridge = SceneBridge(st, [sink], grid_max_points=10_000, repeat_s=1.0)
    bridge.publish({"map", "robots"}, 1.0)
    assert {t for t, _, _ in sink.sent} == {"/robots"}
    bridge.publish(set(), 1.5)
    assert len(sink.of("/robots")) == 1
    bridge.publish(set(), 2.1)  # repeated for late subscribers
    assert len(sink.of("/robots")) == 2
    sink.subscribed.add("/map")
    bridge.publish(set(), 2.2)  # the map held back for nobody goes out once someone listens
    assert len(sink.of("/map")) == 1


def test_grid_layout_decimates_big_rasters():
    assert grid_layout((200, 200), 0.025, 250_000) == grid_layout((200, 200), 0.025, 40_000)
    lay = grid_layout((2000, 2000), 0.025, 250_000)
    assert lay.stride == 4 and (lay.rows, lay.cols) == (500, 500) and lay.cell_m == pytest.approx(0.1)
    lay = grid_layout((2001, 1999), 0.025, 250_000)
    assert lay.stride == 5 and lay.rows * lay.stride >= 2001 and lay.cols * lay.stride >= 1999


def test_play_follows_the_recorded_times_at_speed():
    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    samples = [RawSample(t, "wsn/ccd/status", "status", b"{}") for t in (50.0, 51.0, 53.0)]
    got = []
    n = play(iter(samples), lambda s: got.append((s.t_s, now[0])), speed=2.0, clock=lambda: now[0], sleep=sleep)
    assert n == 3 and [w for _, w in got] == [100.0, 100.5, 101.5]
    got.clear()
    assert play(iter(samples), lambda s: got.append(s), speed=0, clock=lambda: now[0], sleep=sleep) == 3
