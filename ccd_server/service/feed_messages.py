"""Messages from transport threads (and executor queries) to a map shell's event loop.

Transport callbacks only wrap what arrived in one of these frozen dataclasses and push it into
the shell's ``AsyncInbox``; the loop dispatches on the type.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlacementsArrived:
    """A node's ``sensors/{node}`` announcement (published, or a reply to our query); ``key``
    names the node the payload must speak for."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class NodeLiveliness:
    """A node's liveliness token appeared (``alive``) or went away."""

    node_id: str
    alive: bool


@dataclass(frozen=True)
class WorldChanged:
    """Simulation only: the nodes' world changed; the ground truth is fetched again."""


@dataclass(frozen=True)
class TruthFetched:
    """Simulation only: the rasterised world (uint8, the map grid's shape)."""

    truth: np.ndarray


@dataclass(frozen=True)
class RobotDiscsArrived:
    """A tile worker: the coordinator's ``ccd/robot_discs`` (for the echo filter)."""

    payload: bytes


@dataclass(frozen=True)
class TileSumsArrived:
    """The coordinator: a worker's ``ccd/tiles/{tile}/sums`` (published, or a snapshot reply)."""

    tile_id: str
    payload: bytes


@dataclass(frozen=True)
class TileSumsAsked:
    """The coordinator: a query for a worker's full update is over (replies, if any, came first)."""

    tile_id: str


@dataclass(frozen=True)
class TileStatusArrived:
    """The coordinator: a worker's ``ccd/tiles/{tile}/status``."""

    tile_id: str
    payload: bytes


@dataclass(frozen=True)
class WorkerLiveliness:
    """The coordinator: a tile worker's liveliness token appeared (``alive``) or went away."""

    tile_id: str
    alive: bool


__all__ = ["NodeLiveliness", "PlacementsArrived", "RobotDiscsArrived", "TileStatusArrived",
           "TileSumsArrived", "TileSumsAsked", "TruthFetched", "WorkerLiveliness", "WorldChanged"]
