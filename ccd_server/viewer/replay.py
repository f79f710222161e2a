"""``ccd-server replay FILE.mcap``: a recording's raw protocol messages, played again.

Only the raw channels (those with a ``key_class``, ``recorder.McapRecorder``) are played: the
viewer topics are derived from them, so replaying into a viewer rebuilds them. Two targets:

- onto a bus (``--connect EP``): every sample is put on its own key, liveliness tokens are
  declared and undeclared as recorded, so ``ccd-server view`` (or any client) sees the run;
- into the viewer (``--foxglove HOST:PORT``): the samples feed a ``ViewerState`` directly.

Timing follows the log times, ``speed`` times faster (``speed <= 0``: as fast as possible).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from ccd_server.viewer.recorder import METADATA_NAME
from wsn_common.errors import ConfigError


@dataclass(frozen=True)
class RawSample:
    t_s: float
    key: str
    key_class: str
    payload: bytes

    @property
    def is_liveliness(self) -> bool:
        return self.key_class in ("node", "worker")

    @property
    def alive(self) -> bool:
        return bool(json.loads(self.payload)["alive"])


def recording_prefix(path: str | Path) -> str:
    """The deployment prefix the recording was made under (``ccd-view`` metadata)."""
    with _open(path) as f:
        for rec in make_reader(f).iter_metadata():
            if rec.name == METADATA_NAME:
                return rec.metadata.get("prefix", "wsn")
    return "wsn"


def raw_samples(path: str | Path) -> Iterator[RawSample]:
    """The raw protocol samples of a recording in log-time order."""
    with _open(path) as f:
        try:
            for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
                kc = channel.metadata.get("key_class")
                if kc is not None:
                    yield RawSample(message.log_time / 1e9, channel.topic, kc, bytes(message.data))
        except McapError as err:
            raise ConfigError(f"{path}: not a readable MCAP recording: {err}") from None


def _open(path: str | Path):
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"recording {p} does not exist")
    return open(p, "rb")


def play(samples: Iterator[RawSample], deliver: Callable[[RawSample], None], *, speed: float = 1.0,
         should_stop: Callable[[], bool] = lambda: False,
         clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> int:
    """Deliver each sample at its recorded offset divided by ``speed``; returns how many."""
    n = 0
    t0_rec: float | None = None
    t0_wall = 0.0
    for s in samples:
        if should_stop():
            break
        if t0_rec is None:
            t0_rec, t0_wall = s.t_s, clock()
        if speed > 0:
            wait = t0_wall + (s.t_s - t0_rec) / speed - clock()
            if wait > 0:
                sleep(wait)
        deliver(s)
        n += 1
    return n


class BusTarget:
    """Puts samples on a transport: JSON kinds as JSON, binary as octet-stream; liveliness as
    tokens of this session."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self._tokens: dict[str, object] = {}

    def __call__(self, s: RawSample) -> None:
        if s.is_liveliness:
            if s.alive and s.key not in self._tokens:
                self._tokens[s.key] = self.bus.token(s.key)
            elif not s.alive and s.key in self._tokens:
                self._tokens.pop(s.key).undeclare()  # type: ignore[attr-defined]
            return
        binary = s.key_class in ("readings", "tile_readings", "map", "tile_sums")
        self.bus.put(s.key, s.payload, json_payload=not binary,
                     command=s.key_class in ("pose", "goal", "path", "world_command", "world_event"))


__all__ = ["BusTarget", "RawSample", "play", "raw_samples", "recording_prefix"]
