"""Which kind of protocol message a key carries, from ``wsn_common.protocol.Keys``.

The viewer state, the recorder (one MCAP channel per kind) and the replayer all sort samples
by key; this module holds that one rule so the three agree. Pure.
"""

from __future__ import annotations

from dataclasses import dataclass

from wsn_common.protocol import (
    CcdStatus, Goal, MapUpdate, Message, PathMsg, Pose, RobotDiscs, SensorAnnouncement, Tiling,
    WorldCommand, WorldEvent, WorldState,
)


@dataclass(frozen=True)
class KeyKind:
    """One kind of sample: ``name`` (a channel-friendly word), its JSON model (None when the
    payload is binary or a liveliness token) and whether the payload is binary."""

    name: str
    model: type[Message] | None
    binary: bool = False


KINDS: dict[str, KeyKind] = {k.name: k for k in (
    KeyKind("readings", None, binary=True),
    KeyKind("tile_readings", None, binary=True),
    KeyKind("node", None),
    KeyKind("sensors", SensorAnnouncement),
    KeyKind("world_command", WorldCommand),
    KeyKind("world_event", WorldEvent),
    KeyKind("world_state", WorldState),
    KeyKind("map", None, binary=True),
    KeyKind("map_update", MapUpdate),
    KeyKind("status", CcdStatus),
    KeyKind("tiling", Tiling),
    KeyKind("robot_discs", RobotDiscs),
    KeyKind("tile_sums", None, binary=True),
    KeyKind("tile_status", CcdStatus),
    KeyKind("worker", None),
    KeyKind("pose", Pose),
    KeyKind("goal", Goal),
    KeyKind("path", PathMsg),
)}


def classify(prefix: str, key: str) -> tuple[KeyKind, str] | None:
    """``(kind, id)`` of a key under ``prefix`` (id ``""`` when the key names none), or None
    when the key is not one of the protocol's."""
    pre = prefix.strip("/").split("/")
    parts = str(key).split("/")
    if parts[:len(pre)] != pre:
        return None
    rest = parts[len(pre):]
    name, ident = _match(rest)
    return (KINDS[name], ident) if name else None


def _match(rest: list[str]) -> tuple[str | None, str]:
    n = len(rest)
    if n == 2 and rest[0] in ("readings", "nodes", "sensors"):
        return {"readings": "readings", "nodes": "node", "sensors": "sensors"}[rest[0]], rest[1]
    if n == 4 and rest[0] == "tiles" and rest[2] == "readings":
        return "tile_readings", rest[3]
    if n >= 2 and rest[0] == "world":
        if n == 2 and rest[1] == "obstacles":
            return "world_command", ""
        if n == 3 and rest[1] == "events":
            return "world_event", rest[2]
        if n == 3 and rest[1] == "state":
            return "world_state", rest[2]
        return None, ""
    if n == 3 and rest[0] == "robots" and rest[2] in ("pose", "goal", "path"):
        return rest[2], rest[1]
    if n >= 2 and rest[0] == "ccd":
        tail = rest[1:]
        simple = {("map",): "map", ("status",): "status", ("map", "updates"): "map_update",
                  ("tiling",): "tiling", ("robot_discs",): "robot_discs"}
        if tuple(tail) in simple:
            return simple[tuple(tail)], ""
        if len(tail) == 3 and tail[0] == "tiles" and tail[2] in ("sums", "status"):
            return "tile_" + tail[2], tail[1]
        if len(tail) == 2 and tail[0] == "workers":
            return "worker", tail[1]
    return None, ""


__all__ = ["KINDS", "KeyKind", "classify"]
