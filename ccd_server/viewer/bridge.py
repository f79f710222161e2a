"""From state changes to topics: what ``/map``, ``/robots``, ... carry, and when they are sent.

A ``Sink`` takes encoded messages on named topics: the Foxglove WebSocket server
(``FoxgloveSink``) and the MCAP recorder (``recorder.McapRecorder``) are the two. The
``SceneBridge`` turns the names a ``ViewerState`` returns into messages for every sink: the
scene topics as soon as they change and again every ``repeat_s`` (for a late subscriber), ``/map`` at most every ``map_interval_s`` of that sink (a
2000 x 2000 map is big; a recording wants it less often than a live view), ``/map/occupancy``
once per snapshot. Building ``/map`` of a big raster takes long, so it is also spaced to stay
within ``map_max_duty`` of the viewer's time.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Protocol

from foxglove.messages import FrameTransforms, Grid, SceneUpdate

from ccd_server.viewer import scene
from ccd_server.viewer.state import ViewerState
from wsn_common.errors import TransportError
from wsn_common.protocol import CcdStatus


@dataclass(frozen=True)
class Topic:
    """One output topic: its schema (name, encoding, bytes) and message encoding."""

    name: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def _proto(name: str, cls) -> Topic:
    s = cls.get_schema()
    return Topic(name, s.name, s.encoding, bytes(s.data), "protobuf")


TOPICS: dict[str, Topic] = {t.name: t for t in (
    _proto("/map", Grid),
    _proto("/map/occupancy", Grid),
    _proto("/robots", SceneUpdate),
    _proto("/plans", SceneUpdate),
    _proto("/sensors", SceneUpdate),
    _proto("/obstacles", SceneUpdate),
    _proto("/tf", FrameTransforms),
    Topic("/status", "wsn.CcdStatus", "jsonschema",
          json.dumps(CcdStatus.model_json_schema()).encode(), "json"),
)}
SCENES = {"/robots": ("robots", scene.robots_scene), "/plans": ("plans", scene.plans_scene),
          "/sensors": ("sensors", scene.sensors_scene), "/obstacles": ("obstacles", scene.obstacles_scene),
          "/tf": ("robots", scene.transforms)}


class Sink(Protocol):
    """Where topic messages go. ``map_interval_s`` bounds how often it gets ``/map``."""

    map_interval_s: float

    def add_topic(self, topic: Topic) -> None: ...

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None: ...


class FoxgloveSink:
    """A Foxglove WebSocket server (foxglove-sdk, subprotocol ``foxglove.sdk.v1``) with its own
    context, so its channels are only this viewer's. Port 0 takes a free port (``port``)."""

    def __init__(self, host: str, port: int, *, map_interval_s: float, name: str = "ccd-server view") -> None:
        import foxglove

        self.map_interval_s = map_interval_s
        self._foxglove = foxglove
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx)
        except Exception as err:  # the SDK raises its own error type for a busy or bad address
            raise TransportError(f"--foxglove: cannot listen on {host}:{port}: {err}") from None
        self.host = host
        self.channels: dict[str, object] = {}

    @property
    def port(self) -> int:
        return int(self.server.port)

    def add_topic(self, topic: Topic) -> None:
        schema = self._foxglove.Schema(name=topic.schema_name, encoding=topic.schema_encoding,
                                       data=topic.schema_data)
        self.channels[topic.name] = self._foxglove.Channel(
            topic.name, schema=schema, message_encoding=topic.message_encoding, context=self.ctx)

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self.channels[topic].log(data, log_time=log_time_ns)  # type: ignore[attr-defined]

    def wants(self, topic: str) -> bool:
        """Whether a client subscribes ``topic`` (nothing is encoded for nobody)."""
        return bool(self.channels[topic].has_sinks())  # type: ignore[attr-defined]

    def close(self) -> None:
        self.server.stop()


class SceneBridge:
    """Sends the state's scene to the sinks. Call ``publish(changed, now_s)`` after feeding the
    state (its thread only), and now and then with an empty set so a held-back ``/map`` goes."""

    def __init__(self, state: ViewerState, sinks: list[Sink], *, grid_max_points: int,
                 repeat_s: float = 1.0, map_max_duty: float = 1.0) -> None:
        self.state = state
        self.map_max_duty = map_max_duty
        self._map_cost_s = 0.0  # how long the last /map took to build and encode
        self.sinks = list(sinks)
        self.grid_max_points = grid_max_points
        self.repeat_s = repeat_s
        self._repeated_s = [float("-inf")] * len(self.sinks)
        self._map_due = [True] * len(self.sinks)
        self._map_sent_s = [float("-inf")] * len(self.sinks)
        self._snapshots_sent = [-1] * len(self.sinks)
        self.sent: dict[str, int] = {t: 0 for t in TOPICS}
        for s in self.sinks:
            for t in TOPICS.values():
                s.add_topic(t)

    def publish(self, changed: set[str], now_s: float) -> None:
        st = self.state
        t_ns = int(now_s * 1e9)
        encoded: dict[str, bytes | None] = {}

        def get(topic: str, make, sink=None) -> bytes | None:
            wants = getattr(sink, "wants", None)
            if wants is not None and not wants(topic):
                return None
            if topic not in encoded:
                t0 = time.perf_counter()
                msg = make()
                encoded[topic] = None if msg is None else msg.encode()
                if topic == "/map":  # spaced by its cost (map_max_duty)
                    self._map_cost_s = time.perf_counter() - t0
            return encoded[topic]

        for i, sink in enumerate(self.sinks):
            names = changed
            if now_s - self._repeated_s[i] >= self.repeat_s:  # Foxglove has no latched topics
                self._repeated_s[i] = now_s
                names = changed | {"robots", "plans", "sensors", "obstacles", "status"}
                self._map_due[i] = True
            for topic, (name, fn) in SCENES.items():
                if name in names:
                    self._send(sink, topic, get(topic, lambda fn=fn: fn(st, now_s), sink), t_ns)
            if "status" in names and st.status is not None:
                self._send(sink, "/status", json.dumps(st.status).encode(), t_ns)
            if "map" in changed:
                self._map_due[i] = True
            every = max(sink.map_interval_s, self._map_cost_s / self.map_max_duty)
            if self._map_due[i] and now_s - self._map_sent_s[i] >= every:
                data = get("/map", lambda: scene.map_grid(st, self.grid_max_points, now_s), sink)
                if data is not None:
                    self._send(sink, "/map", data, t_ns)
                    self._map_due[i], self._map_sent_s[i] = False, now_s
            if self._snapshots_sent[i] != st.counters.snapshots:
                data = get("/map/occupancy", lambda: scene.occupancy_grid(st, now_s), sink)
                if data is not None:
                    self._send(sink, "/map/occupancy", data, t_ns)
                    self._snapshots_sent[i] = st.counters.snapshots

    def _send(self, sink: Sink, topic: str, data: bytes | None, t_ns: int) -> None:
        if data is not None:  # (a Foxglove sink nobody subscribes was skipped before encoding)
            sink.log(topic, data, t_ns)
            self.sent[topic] += 1


__all__ = ["FoxgloveSink", "SCENES", "SceneBridge", "Sink", "TOPICS", "Topic"]
