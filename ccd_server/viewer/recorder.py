"""``ccd-server view --record FILE.mcap``: the viewer's topics plus the raw protocol messages.

The file is MCAP (the ``mcap`` library, zstd chunks, indexed), readable by the ``mcap`` CLI
and Foxglove. Two families of channels:

- the viewer topics (``/map``, ``/robots``, ... : ``bridge.TOPICS``), Foxglove protobuf;
- one channel per protocol key seen (topic = the Zenoh key, e.g. ``wsn/robots/r1/pose``),
  with metadata ``key_class`` (``keyclass.KINDS``) and, for JSON messages, the JSON Schema of
  the pydantic model (schema name ``wsn.<Model>``, encoding ``jsonschema``). Binary payloads
  (readings batches, ``ccd/map`` NPZ replies, tile updates) are ``application/octet-stream``
  with the format named in the metadata; node liveliness tokens are ``wsn.Liveliness`` JSON
  (``{"alive": true}``).

A metadata record ``ccd-view`` holds the deployment prefix, so ``replay`` can sort keys.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from ccd_server.viewer.bridge import Topic
from ccd_server.viewer.keyclass import classify
from wsn_common.errors import ConfigError

BINARY_ENCODING = "application/octet-stream"
BINARY_FORMATS = {"readings": "WSNR readings batch, docs/PROTOCOL.md §4",
                  "tile_readings": "WSNR readings batch, docs/PROTOCOL.md §4",
                  "map": "NPZ map file, docs/PROTOCOL.md §6",
                  "tile_sums": "WSND tile updates, docs/PROTOCOL.md §9"}
LIVELINESS_SCHEMA = {"type": "object", "title": "Liveliness", "additionalProperties": False,
                     "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
METADATA_NAME = "ccd-view"


class McapRecorder:
    """Writes one MCAP file; also a ``bridge.Sink`` for the viewer topics. Not thread-safe:
    the view loop's thread only."""

    def __init__(self, path: str | Path, prefix: str, *, map_interval_s: float) -> None:
        p = Path(path)
        if p.suffix != ".mcap":
            raise ConfigError(f"--record: {p} must end in .mcap")
        if not p.parent.exists():
            raise ConfigError(f"--record: folder {p.parent} does not exist")
        self.path = p
        self.prefix = prefix
        self.map_interval_s = map_interval_s
        self._file = open(p, "wb")
        self._w = Writer(self._file, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="fuzzy-wsn-nav ccd-server view")
        self._w.add_metadata(METADATA_NAME, {"prefix": prefix, "started_s": repr(time.time())})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        self._closed = False

    # ---- bridge.Sink ------------------------------------------------------------------------
    def add_topic(self, topic: Topic) -> None:
        sid = self._schema(topic.schema_name, topic.schema_encoding, topic.schema_data)
        self._channels[topic.name] = self._w.register_channel(topic.name, topic.message_encoding, sid)

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self._add(self._channels[topic], data, log_time_ns)

    # ---- raw protocol messages ----------------------------------------------------------------
    def raw(self, key: str, payload: bytes, now_s: float) -> None:
        """A sample (or query reply) as it came off the bus; keys outside the protocol are
        not recorded."""
        ch = self._raw_channel(key)
        if ch is not None:
            self._add(ch, bytes(payload), int(now_s * 1e9))

    def liveliness(self, key: str, alive: bool, now_s: float) -> None:
        ch = self._raw_channel(key)
        if ch is not None:
            self._add(ch, json.dumps({"alive": bool(alive)}).encode(), int(now_s * 1e9))

    def _raw_channel(self, key: str) -> int | None:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        found = classify(self.prefix, key)
        if found is None:
            return None
        kind = found[0]
        meta = {"key_class": kind.name}
        if kind.model is not None:
            name = f"wsn.{kind.model.__name__}"
            sid = self._schema(name, "jsonschema", json.dumps(kind.model.model_json_schema()).encode())
            enc = "json"
        elif kind.name in ("node", "worker"):
            sid = self._schema("wsn.Liveliness", "jsonschema", json.dumps(LIVELINESS_SCHEMA).encode())
            enc = "json"
        else:
            sid, enc = 0, BINARY_ENCODING
            meta["format"] = BINARY_FORMATS.get(kind.name, "binary")
        ch = self._channels[key] = self._w.register_channel(key, enc, sid, meta)
        return ch

    # ---------------------------------------------------------------------------------------
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._w.register_schema(name, encoding, data)
        return self._schemas[name]

    def _add(self, channel: int, data: bytes, t_ns: int) -> None:
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        self._w.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        self.messages += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        self._file.close()


__all__ = ["BINARY_ENCODING", "METADATA_NAME", "McapRecorder"]
