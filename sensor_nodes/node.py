"""One sensor-node process: simulate a share of the sensors and publish their readings.

The node is a thin I/O shell around the pure simulation (``world.World`` and
``sonar.SonarSimulator``): a fixed-rate loop advances the world to the scenario time, reads all
hosted sensors in one vectorised call and publishes them as one binary batch (or several, with
``batch_size``). Zenoh callbacks (world commands, robot poses) only queue work; the loop applies
it, so the world is touched by one thread.

Order at start-up matters for late joiners: queryables first (the node's sensor announcement
and world state), then the liveliness token, so a CCD that sees the token can always query.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from wsn_common.io.zenoh_bus import Bus
from ccd_server.mapping.cones import ConeFootprints
from wsn_common.config import ScenarioConfig
from wsn_common.errors import WsnError
from wsn_common.geometry import Grid, SensorArray, scenario_sensors
from wsn_common.protocol import (
    Keys,
    Pose,
    SensorAnnouncement,
    SensorInfo,
    Tiling,
    WorldCommand,
    WorldEvent,
    WorldState,
    encode_readings,
)
from wsn_common.tiling import TileLayout, TileRouting

from sensor_nodes.sonar import SonarSimulator
from wsn_common.world import World

log = logging.getLogger("sensor_nodes.node")


def node_share(n_sensors: int, n_nodes: int, node_index: int) -> np.ndarray:
    """Positions of the sensors node ``node_index`` of ``n_nodes`` hosts (contiguous blocks)."""
    if not 0 <= node_index < n_nodes:
        raise ValueError(f"node index {node_index} is not in 0..{n_nodes - 1}")
    bounds = np.linspace(0, n_sensors, n_nodes + 1).round().astype(int)
    return np.arange(bounds[node_index], bounds[node_index + 1])


def node_id_for(index: int) -> str:
    return f"node{index}"


@dataclass
class NodeCounters:
    rounds: int = 0
    readings_sent: int = 0
    readings_dropped_sim: int = 0  # simulated dropouts (never sent, by design)
    batches_sent: int = 0
    commands_applied: int = 0
    commands_malformed: int = 0


class SensorNode:
    """Hosts ``share`` (positions into the scenario's SensorArray) and publishes their readings."""

    def __init__(
        self,
        cfg: ScenarioConfig,
        node_id: str,
        share: np.ndarray,
        bus: Bus,
        *,
        epoch: float,
        seed: int | None = None,
        batch_size: int | None = None,
    ) -> None:
        self.cfg = cfg
        self.node_id = node_id
        self.keys = Keys(cfg.network.prefix)
        self.bus = bus
        self.epoch = epoch
        self.grid = Grid.from_config(cfg.area)
        all_sensors = scenario_sensors(cfg)
        self.share = np.asarray(share, dtype=np.int64)
        self.sensors: SensorArray = all_sensors.subset(self.share)
        self.world = World(cfg.world, self.grid)
        self.sonar = SonarSimulator(self.sensors, cfg.sensor_model,
                                    cfg.world.seed if seed is None else seed)
        self.seq = np.zeros(len(self.sensors), dtype=np.int64)
        self.batch_size = batch_size or max(len(self.sensors), 1)
        self.counters = NodeCounters()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._world_lock = threading.Lock()
        self._publisher = None
        self._events_pub = None
        # the CCD's routing (protocol.Tiling): None = one process, else per tile
        # (tile id, which hosted sensors reach it (bool per sensor), publisher)
        self._routes: list[tuple[str, np.ndarray, object]] | None = None
        self._footprints = None
        self._tiling: dict | None = None  # the last routing applied (its stamp aside)

    # ---- wiring -----------------------------------------------------------------------------
    def announcement(self) -> SensorAnnouncement:
        s = self.sensors
        infos = [
            SensorInfo(id=int(s.ids[i]), x_m=float(s.x_m[i]), y_m=float(s.y_m[i]),
                       heading_rad=float(s.heading_rad[i]),
                       aperture_deg=float(np.rad2deg(s.aperture_rad[i])),
                       max_range_m=float(s.max_range_m[i]))
            for i in range(len(s))
        ]
        return SensorAnnouncement(node_id=self.node_id, sensors=infos, stamp=time.time())

    def start(self) -> None:
        k = self.keys
        self.bus.queryable(k.sensors(self.node_id), lambda key, params: (self.announcement().to_bytes(), True))
        self.bus.queryable(k.world_state(self.node_id), self._world_state_reply)
        self.bus.subscribe(k.world_commands, lambda key, payload: self._inbox.put(("cmd", payload)))
        self.bus.subscribe(k.robot_pose_all, lambda key, payload: self._inbox.put(("pose", key, payload)))
        self.bus.subscribe(k.ccd_tiling, lambda key, payload: self._inbox.put(("tiling", payload)))
        self._publisher = self.bus.publisher(k.readings(self.node_id))
        self._events_pub = self.bus.publisher(k.world_events(self.node_id), json_payload=True, command=True)
        self.bus.put(k.sensors(self.node_id), self.announcement().to_bytes())
        self.bus.token(k.node_token(self.node_id))
        log.info("%s: hosting %d sensors, publishing on %s", self.node_id, len(self.sensors),
                 k.readings(self.node_id))
        # a CCD already up says how it wants the readings routed (a later one announces it);
        # asked before the first round so that no batch goes out on a key nobody reads
        self._ask_tiling()

    def _ask_tiling(self) -> None:
        for _key, payload in self.bus.get(self.keys.ccd_tiling, 2.0)[:1]:
            self._inbox.put(("tiling", payload))

    def _set_tiling(self, msg: Tiling) -> None:
        """Route readings as the CCD asks: every sensor to each tile its cone reaches."""
        wanted = msg.model_dump(exclude={"stamp"})
        if wanted == self._tiling:
            return  # the CCD repeats its announcement
        self._tiling = wanted
        if list(msg.raster_shape) != list(self.grid.shape):
            log.error("%s: the CCD's raster is %s but this node's scenario has %s: readings keep "
                      "their untiled key (is the CCD running another scenario?)", self.node_id,
                      msg.raster_shape, list(self.grid.shape))
            self._routes = None
            return
        if not msg.tiles:
            if self._routes is not None:
                log.info("%s: the CCD is one process: publishing on %s", self.node_id,
                         self.keys.readings(self.node_id))
            self._routes = None
            return
        layout = TileLayout.from_message(msg.spec, [(t.id, t.region) for t in msg.tiles])
        if self._footprints is None:
            self._footprints = ConeFootprints.of(self.grid, self.sensors, self.cfg.sensor_model,
                                                 count_cover=False)
        routing = TileRouting(layout, self._footprints.bbox)
        self._routes = [(t.id, routing.member[:, k].copy(), self.bus.publisher(self.keys.tile_readings(t.id, self.node_id)))
                        for k, t in enumerate(layout.tiles)]
        log.info("%s: the CCD runs %s tiles: publishing per tile (%.2f deliveries per sensor)",
                 self.node_id, layout.spec, routing.duplication)

    def _world_state_reply(self, key: str, params: str):
        with self._world_lock:
            obstacles = self.world.snapshot()
        state = WorldState(node_id=self.node_id, scenario_t=self.scenario_time(), obstacles=obstacles)
        return state.to_bytes(), True

    def scenario_time(self, now: float | None = None) -> float:
        return (time.time() if now is None else now) - self.epoch

    # ---- the loop ------------------------------------------------------------------------------
    def _apply_inbox(self) -> None:
        """Apply queued world commands and robot poses (events surface in ``world.advance``)."""
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return
            try:
                if item[0] == "tiling":
                    self._set_tiling(Tiling.from_bytes(item[1]))
                elif item[0] == "cmd":
                    cmd = WorldCommand.from_bytes(item[1])
                    with self._world_lock:
                        if cmd.op == "add":
                            self.world.add(cmd.id, cmd.shape)
                        elif not self.world.remove(cmd.id):
                            log.warning("%s: remove of unknown obstacle %r ignored", self.node_id, cmd.id)
                    self.counters.commands_applied += 1
                else:
                    _, key, payload = item
                    pose = Pose.from_bytes(payload)
                    rid = self.keys.robot_of(key)
                    with self._world_lock:
                        self.world.set_robot(rid, pose.x, pose.y, self.cfg.robot.radius_m)
            except (WsnError, ValueError) as err:  # a bad command, pose or tiling from a peer
                self.counters.commands_malformed += 1
                log.warning("%s: ignored malformed message: %s", self.node_id, err)

    def tick(self, now: float | None = None) -> int:
        """One round: apply queued commands, advance the world, publish all hosted readings."""
        now = time.time() if now is None else now
        t = self.scenario_time(now)
        self._apply_inbox()
        with self._world_lock:
            events = self.world.advance(t)
            geometry = self.world.geometry()
        for ev in events:
            msg = WorldEvent(node_id=self.node_id, obstacle_id=ev.obstacle_id, op=ev.op,
                             scenario_t=float(ev.t), stamp=now)
            self._events_pub.put(msg.to_bytes())
            log.info("%s: t=%.2fs obstacle %s %s", self.node_id, t, ev.obstacle_id, ev.op)
        readings = self.sonar.read(geometry)
        sent = np.flatnonzero(readings.sent)
        self.counters.readings_dropped_sim += len(self.sensors) - sent.size
        ids = self.sensors.ids[sent]
        seqs = self.seq[sent]
        self.seq[sent] += 1
        ranges = readings.ranges[sent]
        stamps = np.full(sent.size, now)
        for _route, pub, payload, _n in self.batches(ids, seqs, stamps, ranges, sent):
            pub.put(payload)
            self.counters.batches_sent += 1
        self.counters.readings_sent += int(sent.size)
        self.counters.rounds += 1
        return int(sent.size)

    def batches(self, ids, seqs, stamps, ranges, sent):
        """The encoded batches of one round as the CCD wants them routed: ``(route, publisher,
        payload, readings)`` with route ``"untiled"`` or a tile id, at most ``batch_size``
        readings each. ``ids``.. ``ranges`` are the round's readings, ``sent`` their positions
        among the hosted sensors."""
        routes = [("untiled", None, self._publisher)] if self._routes is None else self._routes
        for route, member, pub in routes:
            sel = slice(None) if member is None else member[sent]
            r_ids, r_seqs, r_stamps, r_ranges = ids[sel], seqs[sel], stamps[sel], ranges[sel]
            for start in range(0, r_ids.size, self.batch_size):
                sl = slice(start, start + self.batch_size)
                yield (route, pub, encode_readings(r_ids[sl], r_seqs[sl], r_stamps[sl], r_ranges[sl]),
                       int(r_ids[sl].size))

    def run(self, stop: threading.Event, *, rate_hz: float | None = None,
            duration_s: float | None = None, max_rounds: int | None = None) -> NodeCounters:
        """Tick at ``rate_hz`` (0 = as fast as possible) until ``stop`` is set or a bound is hit."""
        rate = self.cfg.nodes.rate_hz if rate_hz is None else rate_hz
        period = 1.0 / rate if rate > 0 else 0.0
        t_start = time.monotonic()
        next_t = t_start
        last_report = t_start
        while not stop.is_set():
            self.tick()
            if max_rounds is not None and self.counters.rounds >= max_rounds:
                break
            now = time.monotonic()
            if duration_s is not None and now - t_start >= duration_s:
                break
            if now - last_report >= 10.0:
                log.info("%s: %d rounds, %d readings sent", self.node_id, self.counters.rounds,
                         self.counters.readings_sent)
                last_report = now
            if period:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    next_t = time.monotonic()  # overrun: do not try to catch up in a burst
        return self.counters
