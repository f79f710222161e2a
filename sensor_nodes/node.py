"""One sensor-node process: simulate a share of the sensors and publish their readings.

The node is a thin I/O shell around the pure simulation (``world.World`` and
``sonar.SonarSimulator``) and the pure routing (``sensor_nodes.routing``): a fixed-rate loop
advances the world to the scenario time, reads all hosted sensors in one vectorised call and
publishes them as binary batches on the keys the CCD's tiling asks for. Transport callbacks
(world commands, robot poses and lifecycle, the CCD's fleet, tiling announcements) only queue a
typed inbox item; the loop applies them, so the world and the routing are touched by one thread.

Robots are discs in the world, with the radius the CCD accepted for them (``ccd/fleet``), else
the one they declared (join, goal), else the config's; they leave it on their ``leave``, when
their liveliness token goes, or after ``ccd.robot_timeout_s`` without a pose
(``sensor_nodes.robots.RobotBodies`` decides, the loop applies at its next tick).

The wireless side (``cfg.wireless``, docs/WIRELESS.md, all off by default): with a firing
schedule a tick reads only the sensors of the current slot; with crosstalk a read sensor may hear
a co-firing overlapping neighbour's pulse first (``sensor_nodes.crosstalk``); with a lossy or
late link each batch is dropped or handed to a sender thread that publishes it when due
(``sensor_nodes.radio_link``), so the loop never waits for the radio.

Order at start-up matters for late joiners: queryables first (the node's sensor announcement
and world state), then the liveliness token, so a CCD that sees the token can always query.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from wsn_common.cone_footprints import ConeFootprints
from wsn_common.config import ScenarioConfig
from wsn_common.errors import WsnError
from wsn_common.geometry import Grid, SensorArray, scenario_sensors
from wsn_common.io.transport import Publisher, Transport
from wsn_common.protocol import (
    FleetState,
    Goal,
    Keys,
    Pose,
    RobotDescription,
    RobotLeave,
    SensorAnnouncement,
    SensorInfo,
    Tiling,
    WorldCommand,
    WorldEvent,
    WorldState,
)
from wsn_common.world import World

from sensor_nodes.routing import (
    UNTILED,
    Batch,
    RouteStatus,
    Routing,
    TilingFollower,
    batches,
    node_id_for,
    node_share,
)
from sensor_nodes.crosstalk import ConeOverlaps, Crosstalk
from sensor_nodes.firing_schedule import FiringSchedule
from sensor_nodes.radio_link import DelayLine, RadioLink
from sensor_nodes.robots import BodyChange, Placed, Removed, RobotBodies
from sensor_nodes.sonar import SonarSimulator

log = logging.getLogger("sensor_nodes.node")

__all__ = ["CcdTokenChanged", "FleetStateReceived", "NodeCounters", "RobotGoalReceived",
           "RobotJoinReceived", "RobotLeaveReceived", "RobotPoseReceived", "RobotTokenChanged",
           "SensorNode", "TilingReceived", "WorldCommandReceived", "node_id_for", "node_share"]


# ---- inbox items (transport thread -> the node's loop), still undecoded -----------------------
@dataclass(frozen=True)
class TilingReceived:
    """A ``protocol.Tiling`` from the CCD (published or answered to our query)."""

    payload: bytes


@dataclass(frozen=True)
class CcdTokenChanged:
    """A CCD liveliness token (``{prefix}/ccd/alive/{epoch}``) appeared or went away."""

    key: str
    alive: bool


@dataclass(frozen=True)
class WorldCommandReceived:
    """A ``protocol.WorldCommand`` (add or remove an obstacle)."""

    payload: bytes


@dataclass(frozen=True)
class RobotPoseReceived:
    """A robot's ``protocol.Pose``; ``key`` names the robot."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class RobotJoinReceived:
    """A robot's ``protocol.RobotDescription`` (its join); ``key`` names the robot."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class RobotLeaveReceived:
    """A robot's ``protocol.RobotLeave``; ``key`` names the robot."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class RobotGoalReceived:
    """A robot's ``protocol.Goal``, read for its ``radius_m`` only; ``key`` names the robot."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class RobotTokenChanged:
    """A robot's liveliness token (``{prefix}/robots/{id}/alive``) appeared or went away."""

    key: str
    alive: bool


@dataclass(frozen=True)
class FleetStateReceived:
    """A ``protocol.FleetState`` (the CCD's accepted robots and their radii)."""

    payload: bytes


InboxItem = (TilingReceived | CcdTokenChanged | WorldCommandReceived | RobotPoseReceived
             | RobotJoinReceived | RobotLeaveReceived | RobotGoalReceived | RobotTokenChanged
             | FleetStateReceived)


@dataclass
class NodeCounters:
    rounds: int = 0
    readings_sent: int = 0
    readings_dropped_sim: int = 0  # simulated dropouts (never sent, by design)
    batches_sent: int = 0
    commands_applied: int = 0
    commands_malformed: int = 0  # malformed commands, poses, robot or CCD messages from peers
    tilings_ignored: int = 0  # tilings of no live CCD (not followed, see TilingFollower)
    fleet_states_ignored: int = 0  # fleet states of no live CCD, or older (see RobotBodies.fleet)
    robot_radii_refused: int = 0  # declared radii above ccd.max_robot_radius_m (ignored)
    robots_arrived: int = 0
    robots_departed: int = 0
    batches_lost_link: int = 0  # simulated radio losses (cfg.wireless.link_loss): never published
    readings_lost_link: int = 0
    readings_crosstalk: int = 0  # readings whose first echo was a neighbour's pulse (simulated)


class DelayedSender:
    """Publishes batches when the simulated link delivers them, on its own thread, so a late
    link never blocks the node's loop (``radio_link.DelayLine`` holds them meanwhile)."""

    def __init__(self, name: str) -> None:
        self._line: DelayLine[tuple[Publisher, bytes]] = DelayLine()
        self._cv = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"{name}-radio", daemon=True)
        self._thread.start()

    def schedule(self, due_s: float, pub: Publisher, payload: bytes) -> None:
        """Publish ``payload`` on ``pub`` at wall-clock time ``due_s``."""
        with self._cv:
            self._line.push(due_s, (pub, payload))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while True:
                    due = self._line.next_due()
                    if due is None and self._stopping:
                        return
                    wait = None if due is None else due - time.time()
                    if wait is not None and wait <= 0:
                        ready = self._line.pop_due(time.time())
                        break
                    self._cv.wait(wait)
            for pub, payload in ready:
                try:
                    pub.put(payload)
                except Exception:  # a closed session at shutdown: the batch is simply lost
                    log.debug("delayed batch not published", exc_info=True)

    def close(self, timeout_s: float) -> None:
        """Publish what is in flight (each at its due time), then stop; at most ``timeout_s``."""
        with self._cv:
            self._stopping = True
            self._cv.notify()
        self._thread.join(timeout_s)


class SensorNode:
    """Hosts ``share`` (positions into the scenario's SensorArray) and publishes their readings."""

    def __init__(
        self,
        cfg: ScenarioConfig,
        node_id: str,
        share: np.ndarray,
        bus: Transport,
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
        self.share = np.asarray(share, dtype=np.int64)
        self.sensors: SensorArray = scenario_sensors(cfg).subset(self.share)
        self.world = World(cfg.world, self.grid)
        self.sonar = SonarSimulator(self.sensors, cfg.sensor_model,
                                    cfg.world.seed if seed is None else seed)
        self.seq = np.zeros(len(self.sensors), dtype=np.int64)
        self.batch_size = batch_size or max(len(self.sensors), 1)
        self.counters = NodeCounters()
        self._inbox: queue.SimpleQueue[InboxItem] = queue.SimpleQueue()
        self._world_lock = threading.Lock()  # the world-state queryable reads from a transport thread
        self._tiling = TilingFollower(self.keys, node_id, self.grid.shape, self._cone_bbox)
        self._bodies = RobotBodies.from_config(cfg)
        self._radius_warned: set[tuple[str, float]] = set()  # refusals already logged
        self._publisher: Publisher | None = None  # the untiled key's
        self._tile_publishers: dict[str, Publisher] = {}  # tile keys', declared as tilings come
        self._events_pub: Publisher | None = None
        self._setup_wireless(seed)

    def _setup_wireless(self, seed: int | None) -> None:
        w = self.cfg.wireless
        tag = zlib.crc32(self.node_id.encode())  # a per-node stream, stable across runs
        base = self.cfg.world.seed if seed is None else seed
        self.schedule: FiringSchedule | None = None
        self.crosstalk: Crosstalk | None = None
        if w.crosstalk or w.schedule != "none":
            overlaps = ConeOverlaps.of(self.grid, scenario_sensors(self.cfg))  # whole layout
            self.schedule = FiringSchedule.of(w.schedule, overlaps, self.cfg.nodes.rate_hz)
            if w.crosstalk:
                self.crosstalk = Crosstalk(overlaps, self.share, w.crosstalk_prob,
                                           direct=w.crosstalk_direct, seed=[w.seed, base, tag, 1])
        self.link: RadioLink | None = None
        if w.link_loss > 0 or w.link_delay_s > 0 or w.link_jitter_s > 0:
            self.link = RadioLink(w.link_loss, w.link_delay_s, w.link_jitter_s, seed=[w.seed, base, tag, 2])
        self._sender: DelayedSender | None = None
        self._reflectors_stale = True

    def _cone_bbox(self) -> np.ndarray:
        return ConeFootprints.of(self.grid, self.sensors, self.cfg.sensor_model, count_cover=False).bbox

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
        self.bus.subscribe(k.world_commands, lambda key, payload: self._inbox.put(WorldCommandReceived(payload)))
        self.bus.subscribe(k.robot_pose_all, lambda key, payload: self._inbox.put(RobotPoseReceived(key, payload)))
        self.bus.subscribe(k.robot_join_all, lambda key, payload: self._inbox.put(RobotJoinReceived(key, payload)))
        self.bus.subscribe(k.robot_leave_all, lambda key, payload: self._inbox.put(RobotLeaveReceived(key, payload)))
        self.bus.subscribe(k.robot_goal_all, lambda key, payload: self._inbox.put(RobotGoalReceived(key, payload)))
        self.bus.liveliness_subscribe(k.robot_alive_all,
                                      lambda key, alive: self._inbox.put(RobotTokenChanged(key, alive)),
                                      history=True)
        self.bus.liveliness_subscribe(k.ccd_alive_all, lambda key, alive: self._inbox.put(CcdTokenChanged(key, alive)))
        self.bus.subscribe(k.ccd_tiling, lambda key, payload: self._inbox.put(TilingReceived(payload)))
        self.bus.subscribe(k.ccd_fleet, lambda key, payload: self._inbox.put(FleetStateReceived(payload)))
        self._publisher = self.bus.publisher(k.readings(self.node_id))
        self._events_pub = self.bus.publisher(k.world_events(self.node_id), json_payload=True, command=True)
        self.bus.put(k.sensors(self.node_id), self.announcement().to_bytes())
        self.bus.token(k.node_token(self.node_id))
        log.info("%s: hosting %d sensors, publishing on %s", self.node_id, len(self.sensors),
                 k.readings(self.node_id))
        # a CCD already up says how it wants the readings routed (a later one announces it);
        # asked before the first round so that no batch goes out on a key nobody reads
        for _key, payload in self.bus.get(k.ccd_tiling, self.cfg.network.query_timeout_s)[:1]:
            self._inbox.put(TilingReceived(payload))

    def _world_state_reply(self, key: str, params: str) -> tuple[bytes, bool]:
        with self._world_lock:
            obstacles = self.world.snapshot()
        state = WorldState(node_id=self.node_id, scenario_t=self.scenario_time(), obstacles=obstacles)
        return state.to_bytes(), True

    def scenario_time(self, now: float | None = None) -> float:
        return (time.time() if now is None else now) - self.epoch

    # ---- routing ------------------------------------------------------------------------------
    @property
    def routing(self) -> Routing:
        """The current routes (read-only): where the next round's readings go."""
        return self._tiling.routing

    def follow_tiling(self, msg: Tiling) -> None:
        """Route readings as the CCD's announcement asks (call on the loop's thread)."""
        was_tiled = self.routing.tiled
        routing = self._tiling.follow(msg)
        if routing is None:
            return  # the CCD repeats its announcement
        if routing.status == RouteStatus.RASTER_MISMATCH:
            log.error("%s: %s", self.node_id, routing.reason)
        elif routing.status == RouteStatus.UNTILED:
            if was_tiled:
                log.info("%s: the CCD is one process: publishing on %s", self.node_id,
                         self.keys.readings(self.node_id))
        else:
            for route in routing.routes:
                self._tile_publisher(route.key)
            log.info("%s: the CCD runs %s tiles: publishing per tile (%.2f deliveries per sensor)",
                     self.node_id, routing.spec, routing.duplication)

    def _tile_publisher(self, key: str) -> Publisher:
        if key not in self._tile_publishers:
            self._tile_publishers[key] = self.bus.publisher(key)
        return self._tile_publishers[key]

    def batches(self, ids: np.ndarray, seqs: np.ndarray, stamps: np.ndarray, ranges: np.ndarray,
                sent: np.ndarray) -> Iterator[Batch]:
        """One round's encoded batches under the current routing (``routing.batches``)."""
        return batches(self.routing, ids, seqs, stamps, ranges, sent, self.batch_size)

    # ---- the inbox ----------------------------------------------------------------------------
    def apply_inbox(self, now: float | None = None) -> None:
        """Apply queued tilings, world commands and robot messages (each tick does this first);
        ``now`` (wall clock, s) is when the robots were heard, for their silence timeout."""
        now = time.time() if now is None else now
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(item, now)
            except (WsnError, ValueError) as err:  # a bad command, pose or tiling from a peer
                self.counters.commands_malformed += 1
                log.warning("%s: ignored malformed message: %s", self.node_id, err)

    def _apply(self, item: InboxItem, now: float) -> None:
        match item:
            case TilingReceived(payload):
                msg = self._tiling.offer(Tiling.from_bytes(payload))
                if msg is None:
                    self.counters.tilings_ignored += 1
                else:
                    self.follow_tiling(msg)
            case CcdTokenChanged(key, alive):
                epoch = self.keys.epoch_of(key)
                kept = self._tiling.ccd_token(epoch, alive)
                if kept is not None:
                    self.follow_tiling(kept)
                self._apply_bodies(self._bodies.ccd_token(epoch, alive))
            case WorldCommandReceived(payload):
                self._apply_world_command(WorldCommand.from_bytes(payload))
            case RobotPoseReceived(key, payload):
                pose = Pose.from_bytes(payload)
                robot_id = self.keys.robot_of(key)
                self._apply_bodies(self._bodies.pose(robot_id, pose.x, pose.y, pose.stamp, now))
            case RobotJoinReceived(key, payload):
                desc = RobotDescription.from_bytes(payload)
                robot_id = self.keys.robot_of(key)
                if self._bodies.declared(robot_id) != desc.radius_m:  # not a repeat
                    log.info("%s: robot %s joins (radius %.3f m)", self.node_id, robot_id, desc.radius_m)
                self._declare(robot_id, desc.radius_m, new_session=True)
            case RobotGoalReceived(key, payload):
                goal = Goal.from_bytes(payload)
                robot_id = self.keys.robot_of(key)
                if goal.radius_m is not None:
                    self._declare(robot_id, goal.radius_m, new_session=False)
            case RobotLeaveReceived(key, payload):
                RobotLeave.from_bytes(payload)  # a malformed one is counted, not obeyed
                self._apply_bodies(self._bodies.left(self.keys.robot_of(key)))
            case RobotTokenChanged(key, alive):
                self._apply_bodies(self._bodies.token(self.keys.robot_of(key), alive))
            case FleetStateReceived(payload):
                changes = self._bodies.fleet(FleetState.from_bytes(payload))
                if changes is None:
                    self.counters.fleet_states_ignored += 1
                else:
                    self._apply_bodies(changes)

    def _declare(self, robot_id: str, radius_m: float, *, new_session: bool) -> None:
        changes = self._bodies.declare(robot_id, radius_m, new_session=new_session)
        if changes is not None:
            self._apply_bodies(changes)
            return
        self.counters.robot_radii_refused += 1
        if (robot_id, radius_m) not in self._radius_warned:  # goals are re-sent: warn once
            if len(self._radius_warned) >= RobotBodies.MAX_ABSENT:
                self._radius_warned.clear()
            self._radius_warned.add((robot_id, radius_m))
            log.warning("%s: robot %s declares radius %.3f m, above ccd.max_robot_radius_m %.3f m: "
                        "ignored (the CCD refuses it too)", self.node_id, robot_id, radius_m,
                        self._bodies.max_radius_m)

    def _apply_bodies(self, changes: list[BodyChange]) -> None:
        """Apply ``RobotBodies``' decisions to the world (on the loop's thread)."""
        if not changes:
            return
        with self._world_lock:
            for change in changes:
                match change:
                    case Placed(robot_id, x_m, y_m, radius_m):
                        self.world.set_robot(robot_id, x_m, y_m, radius_m)
                    case Removed(robot_id):
                        self.world.remove_robot(robot_id)
        for change in changes:
            match change:
                case Placed(robot_id, x_m, y_m, radius_m, source, arrived=True):
                    self.counters.robots_arrived += 1
                    log.info("%s: robot %s arrives at (%.2f, %.2f): simulated with radius %.3f m (%s)",
                             self.node_id, robot_id, x_m, y_m, radius_m, source)
                case Placed(robot_id, _x, _y, radius_m, source, resized=True):
                    log.info("%s: robot %s now simulated with radius %.3f m (%s)", self.node_id,
                             robot_id, radius_m, source)
                case Removed(robot_id, why):
                    self.counters.robots_departed += 1
                    log.info("%s: robot %s departs (%s): removed from the simulated world",
                             self.node_id, robot_id, why)

    def _apply_world_command(self, cmd: WorldCommand) -> None:
        with self._world_lock:
            if cmd.op == "add":
                self.world.add(cmd.id, cmd.shape)
            elif not self.world.remove(cmd.id):
                log.warning("%s: remove of unknown obstacle %r ignored", self.node_id, cmd.id)
        self.counters.commands_applied += 1

    # ---- the loop ------------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> int:
        """One round: apply queued messages, advance the world, publish all hosted readings.

        The readings and the world's events are stamped when the sonars ping, after the
        queued messages: 40 robot poses a round took a warehouse node 7 ms, which a stamp taken
        before them would have counted as the readings' way to the CCD. ``now`` (tests) is
        both."""
        clock = now is None
        now = time.time() if now is None else now
        self.apply_inbox(now)
        self._apply_bodies(self._bodies.expire(now))  # silent robots leave the world
        ping = time.time() if clock else now
        t = self.scenario_time(ping)
        with self._world_lock:
            events = self.world.advance(t)
            geometry = self.world.geometry(robots=self._bodies.driven_on(ping))
        for ev in events:
            msg = WorldEvent(node_id=self.node_id, obstacle_id=ev.obstacle_id, op=ev.op,
                             scenario_t=float(ev.t), stamp=ping)
            self._put(self._events_pub, msg.to_bytes())
            log.info("%s: t=%.2fs obstacle %s %s", self.node_id, t, ev.obstacle_id, ev.op)
        if events:
            self._reflectors_stale = True
        readings, fired = self._read(geometry, t)
        sent = fired[readings.sent]
        self.counters.readings_dropped_sim += fired.size - sent.size
        ids = self.sensors.ids[sent]
        seqs = self.seq[sent]
        self.seq[sent] += 1
        ranges = readings.ranges[readings.sent]
        stamps = np.full(sent.size, ping)
        for batch in self.batches(ids, seqs, stamps, ranges, sent):
            pub = self._publisher if batch.route == UNTILED else self._tile_publisher(batch.key)
            self._transmit(pub, batch, ping)
            self.counters.batches_sent += 1
        self.counters.readings_sent += int(sent.size)
        self.counters.rounds += 1
        return int(sent.size)

    def _read(self, geometry, t: float):
        """This tick's readings and the positions (among the hosted sensors) of those read: all,
        or with a firing schedule the current slot's; crosstalk applied when configured."""
        if self.schedule is None:
            return self.sonar.read(geometry), np.arange(len(self.sensors))
        firing = self.schedule.firing(self.schedule.slot_at(t))
        fired = np.flatnonzero(firing[self.share])
        xt = self.crosstalk
        if xt is None:
            return self.sonar.read(geometry, index=fired), fired
        if self._reflectors_stale:
            with self._world_lock:
                xt.set_reflectors(self.world.rasterize())
            self._reflectors_stale = False
        before = xt.heard
        readings = self.sonar.read(geometry, index=fired,
                                   first_echo=lambda true_m: xt.first_echo_m(true_m, firing, fired))
        self.counters.readings_crosstalk += xt.heard - before
        return readings, fired

    def _transmit(self, pub: Publisher | None, batch: Batch, now: float) -> None:
        """Publish a batch over the simulated link: at once, later, or never (a seq gap)."""
        if self.link is None:
            self._put(pub, batch.payload)
            return
        fate = self.link.send(1, now)
        if not fate.delivered[0]:
            self.counters.batches_lost_link += 1
            self.counters.readings_lost_link += batch.n_readings
            return
        if self.link.immediate:
            self._put(pub, batch.payload)
            return
        if pub is None:
            raise RuntimeError(f"{self.node_id}: tick() before start()")
        if self._sender is None:
            self._sender = DelayedSender(self.node_id)
        self._sender.schedule(float(fate.arrival_s[0]), pub, batch.payload)

    def close_radio(self) -> None:
        """Let the batches still in flight on a late link go out, then stop its thread."""
        if self._sender is not None:
            w = self.cfg.wireless
            self._sender.close(w.link_delay_s + w.link_jitter_s + 1.0)
            self._sender = None

    def _put(self, pub: Publisher | None, payload: bytes) -> None:
        if pub is None:
            raise RuntimeError(f"{self.node_id}: tick() before start()")
        pub.put(payload)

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
        self.close_radio()
        return self.counters
