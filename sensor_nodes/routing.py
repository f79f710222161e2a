"""Which sensors a node hosts, and where each round of their readings goes.

Theory of operation
-------------------
A node hosts a contiguous block of the scenario's sensors (``node_share``). The CCD announces
how it wants readings routed (``protocol.Tiling``): a single-process CCD (no tiles) reads every
node on ``{prefix}/readings/{node_id}``; a tiled CCD has one worker per tile, and each sensor's
readings must reach every tile its cone's bounding box meets (``wsn_common.tiling``), on
``{prefix}/tiles/{tile_id}/readings/{node_id}``. ``routing_for`` turns one announcement into a
``Routing`` (one ``Route`` per key: which hosted sensors go there), ``TilingFollower`` remembers
the last announcement so the CCD's periodic repeats change nothing, and ``batches`` cuts one
round of readings into the encoded payloads of each route, at most ``batch_size`` readings each.

An announcement for another raster (the CCD runs another scenario) cannot be routed: the node
keeps the untiled key, where the CCD counts the readings as unrouted, and the ``Routing`` says
why (``RouteStatus.RASTER_MISMATCH`` and ``reason``).

Pure: no Zenoh, no asyncio, no threads; the shell (``sensor_nodes.node``) publishes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from wsn_common.errors import ConfigError
from wsn_common.protocol import Keys, Tiling, encode_readings
from wsn_common.tiling import TileLayout, TileRouting

#: ``Route.name`` of the single-process CCD's key (``{prefix}/readings/{node_id}``).
UNTILED = "untiled"


def node_share(n_sensors: int, n_nodes: int, node_index: int) -> np.ndarray:
    """Positions (int64, ascending) of the sensors node ``node_index`` of ``n_nodes`` hosts.

    Contiguous blocks as even as ``n_sensors`` allows, so the shares of all nodes partition
    ``0..n_sensors-1``.
    """
    if not 0 <= node_index < n_nodes:
        raise ConfigError(f"node index {node_index} is not in 0..{n_nodes - 1}")
    bounds = np.linspace(0, n_sensors, n_nodes + 1).round().astype(int)
    return np.arange(bounds[node_index], bounds[node_index + 1], dtype=np.int64)


def node_id_for(index: int) -> str:
    """The default node id of node ``index`` (``node0``, ``node1``, ...)."""
    return f"node{index}"


def nodes_seeing_box(cfg, lo_m, hi_m, n_nodes: int) -> list[str]:
    """Ids of the nodes (of ``n_nodes``, default ids) hosting a sensor of scenario ``cfg`` whose
    cone sees the box ``lo_m``..``hi_m`` (its first hit is finite, on an otherwise empty floor):
    the nodes whose readings will show the box. A harness timing a box from its first report
    asks this (``bench_e2e``, ``warehouse_run``)."""
    from wsn_common.cone_geometry import first_hit_distance  # numba: only who asks pays for it
    from wsn_common.config import WorldConfig
    from wsn_common.geometry import Grid, scenario_sensors
    from wsn_common.world import World

    sensors = scenario_sensors(cfg)
    world = World(WorldConfig(), Grid.from_config(cfg.area))
    world.add("box", {"type": "rect", "min": [float(v) for v in lo_m], "max": [float(v) for v in hi_m]})
    sees = np.isfinite(first_hit_distance(sensors, world.geometry()))
    return [node_id_for(i) for i in range(n_nodes) if sees[node_share(len(sensors), n_nodes, i)].any()]


class RouteStatus(StrEnum):
    """How the node routes its readings, and why."""

    UNTILED = "untiled"  # the CCD is one process (or none announced yet): one key
    TILED = "tiled"  # one key per tile of the CCD's layout
    RASTER_MISMATCH = "raster_mismatch"  # the CCD's raster is not this scenario's: one key


@dataclass(frozen=True)
class Route:
    """One key the node publishes on, and which hosted sensors go there.

    ``member`` is a read-only ``(n_hosted,)`` bool array over the node's sensors (positions in
    its ``SensorArray``), or None for every hosted sensor (the untiled key).
    """

    name: str  # a tile id, or ``UNTILED``
    key: str
    member: np.ndarray | None = None

    def sensors(self, n_hosted: int) -> np.ndarray:
        """Positions (int64, ascending) of the hosted sensors routed here."""
        if self.member is None:
            return np.arange(n_hosted, dtype=np.int64)
        return np.flatnonzero(self.member).astype(np.int64)


@dataclass(frozen=True)
class Routing:
    """The node's routes under one CCD announcement."""

    status: RouteStatus
    routes: tuple[Route, ...]
    spec: str = "1x1"  # the CCD's tile layout, ``COLSxROWS``
    duplication: float = 1.0  # tile deliveries per sensor that sees anything
    reason: str = ""  # why the node routes this way (for the log)

    @property
    def tiled(self) -> bool:
        return self.status == RouteStatus.TILED

    @property
    def keys(self) -> list[str]:
        return [r.key for r in self.routes]


def untiled_routing(keys: Keys, node_id: str, *, status: RouteStatus = RouteStatus.UNTILED,
                    reason: str = "") -> Routing:
    """Every hosted sensor on ``{prefix}/readings/{node_id}``."""
    return Routing(status, (Route(UNTILED, keys.readings(node_id)),), reason=reason)


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=bool)  # a copy: the caller's array stays its own
    a.flags.writeable = False
    return a


def routing_for(msg: Tiling, *, keys: Keys, node_id: str, raster_shape: Sequence[int],
                cone_bbox: np.ndarray | Callable[[], np.ndarray]) -> Routing:
    """The routes the CCD's announcement ``msg`` asks for.

    Parameters
    ----------
    msg : Tiling
        The CCD's announcement.
    keys, node_id
        The key space and this node's id.
    raster_shape : (rows, cols)
        This node's scenario raster; an announcement for another one is not routed.
    cone_bbox : (n_hosted, 4) int64 array ``[row0, row1, col0, col1)``, or a callable giving it
        The hosted sensors' cone bounding boxes (``ConeFootprints.bbox``), asked only when the
        CCD is tiled (computing them scans every cone).

    Raises
    ------
    ConfigError
        The announcement's ``spec`` is not ``COLSxROWS``.
    """
    if list(msg.raster_shape) != list(raster_shape):
        return untiled_routing(
            keys, node_id, status=RouteStatus.RASTER_MISMATCH,
            reason=(f"the CCD's raster is {list(msg.raster_shape)} but this node's scenario has "
                    f"{list(raster_shape)}: readings keep their untiled key (is the CCD running "
                    "another scenario?)"))
    if not msg.tiles:
        return untiled_routing(keys, node_id, reason="the CCD is one process")
    layout = TileLayout.from_message(msg.spec, [(t.id, t.region) for t in msg.tiles])
    bbox = cone_bbox() if callable(cone_bbox) else cone_bbox
    tile_routing = TileRouting(layout, bbox)
    routes = tuple(Route(t.id, keys.tile_readings(t.id, node_id), _read_only(tile_routing.member[:, k]))
                   for k, t in enumerate(layout.tiles))
    return Routing(RouteStatus.TILED, routes, spec=layout.spec, duplication=tile_routing.duplication,
                   reason=f"the CCD runs {layout.spec} tiles")


class TilingFollower:
    """The node's current routing, following the CCD's announcements.

    Remembers the last announcement (its stamp aside), so the CCD's periodic repeat is a no-op,
    and computes the cone bounding boxes once, on the first tiled announcement.

    Only a live CCD is followed (``offer``): a tiling whose ``ccd_epoch`` names no live CCD
    token (``ccd_token``) is kept aside, at most ``MAX_PENDING_TILINGS`` epochs of them, and
    followed when that token appears (Zenoh does not order a token against data, so the real
    CCD's tiling may come first); one with no epoch, or whose token never comes, is never
    followed. So a peer that only publishes on ``ccd/tiling`` cannot divert the readings.
    """

    MAX_PENDING_TILINGS = 4

    def __init__(self, keys: Keys, node_id: str, raster_shape: Sequence[int],
                 cone_bbox: Callable[[], np.ndarray]) -> None:
        self._keys = keys
        self._node_id = node_id
        self._raster_shape = tuple(int(v) for v in raster_shape)
        self._cone_bbox_fn = cone_bbox
        self._bbox: np.ndarray | None = None
        self._last: dict | None = None
        self._live: set[str] = set()
        self._pending: dict[str, Tiling] = {}
        self.ignored = 0  # tilings of no live CCD, so far
        self.routing = untiled_routing(keys, node_id, reason="no CCD announcement yet")

    def offer(self, msg: Tiling) -> Tiling | None:
        """``msg`` if a live CCD sent it (then ``follow`` it), else None (kept aside)."""
        if msg.ccd_epoch is not None and msg.ccd_epoch in self._live:
            return msg
        self.ignored += 1
        if msg.ccd_epoch is not None:
            self._pending.pop(msg.ccd_epoch, None)
            self._pending[msg.ccd_epoch] = msg
            while len(self._pending) > self.MAX_PENDING_TILINGS:
                self._pending.pop(next(iter(self._pending)))
        return None

    def ccd_token(self, epoch: str, alive: bool) -> Tiling | None:
        """A CCD token appeared or went; the tiling to ``follow`` now (one kept aside), or None."""
        if not alive:
            self._live.discard(epoch)
            self._pending.pop(epoch, None)
            return None
        self._live.add(epoch)
        return self._pending.pop(epoch, None)

    def _cone_bbox(self) -> np.ndarray:
        if self._bbox is None:
            self._bbox = np.asarray(self._cone_bbox_fn(), dtype=np.int64)
        return self._bbox

    def follow(self, msg: Tiling) -> Routing | None:
        """Apply an announcement: the new ``Routing``, or None if it repeats the last one."""
        wanted = msg.model_dump(exclude={"stamp"})
        if wanted == self._last:
            return None
        self._last = wanted
        self.routing = routing_for(msg, keys=self._keys, node_id=self._node_id,
                                   raster_shape=self._raster_shape, cone_bbox=self._cone_bbox)
        return self.routing


@dataclass(frozen=True)
class Batch:
    """One encoded payload of a round, for one route's key."""

    route: str  # ``Route.name``: a tile id or ``UNTILED``
    key: str
    payload: bytes  # ``protocol.encode_readings``
    n_readings: int


def batches(routing: Routing, ids: np.ndarray, seqs: np.ndarray, stamps: np.ndarray,
            ranges: np.ndarray, sent: np.ndarray, batch_size: int) -> Iterator[Batch]:
    """The encoded batches of one round, route by route, at most ``batch_size`` readings each.

    Parameters
    ----------
    routing : Routing
        Where the readings go.
    ids, seqs, stamps, ranges : (m,) arrays
        The round's readings: sensor id (int), sequence number (int), stamp (s, float), range
        (m, float), one per sensor that sent.
    sent : (m,) int array
        Their positions among the hosted sensors (what ``Route.member`` is indexed by).
    batch_size : int
        Most readings in one payload (>= 1).
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    for route in routing.routes:
        sel = slice(None) if route.member is None else route.member[sent]
        r_ids, r_seqs, r_stamps, r_ranges = ids[sel], seqs[sel], stamps[sel], ranges[sel]
        for start in range(0, r_ids.size, batch_size):
            sl = slice(start, start + batch_size)
            yield Batch(route.name, route.key,
                        encode_readings(r_ids[sl], r_seqs[sl], r_stamps[sl], r_ranges[sl]),
                        int(r_ids[sl].size))


__all__ = ["UNTILED", "Batch", "Route", "RouteStatus", "Routing", "TilingFollower", "batches",
           "node_id_for", "node_share", "routing_for", "untiled_routing"]
