"""The CCD's navigation service: poses and goals in, waypoint plans out (asyncio shell).

All planning logic lives in ``navigation.Navigator``; this module only moves messages. Map
changes are accumulated as one dirty rectangle and handed to the navigator on the next pass, so
a burst of readings costs one cost-field diff. A map change wakes the loop at once (an obstacle
is replanned around as soon as the map has it, not at the next ``ccd.nav_tick_s``); the tick
only paces the periodic duties (keep-alives, robot expiry, ``ccd/fleet``). How often a robot is
replanned is bounded by the navigator (``planner.replan_min_interval_s``, waived for a change
that touches the robot's current path).

Latency record: each new plan (not a keep-alive) is logged at INFO with when the map change it
answers reached this service, how long the pass waited for the loop, and how long the cost-field
diff and the replanning took (``benchmarks/bench_e2e.py`` reads them for its breakdown).

No message can stop it: the robot id is checked at the key (a goal on ``robots/r.odd/goal``
is refused and counted, never answered on a key that cannot exist), malformed and refused
messages are counted in ``ccd/status`` by key class, and the loop runs under the map
service's ``TaskGuard``: if it dies anyway it is logged, restarted and counted
(``task_restarts``). Plans carry the map service's ``ccd_epoch``.

Recovery (docs/PROTOCOL.md §7): a gap between two ticks longer than
``ccd.nav_stall_credit_after_s`` means the CCD was paused or starved; that time is credited to
every robot (``Navigator.credit_stall``), so a resumed CCD does not forget the robots it could
not hear. Robots the CCD does not know (a new epoch, or forgotten) tell it their goal again
themselves (``robot_client.ccd_navigation``), and a ``no_path`` is re-examined at least every
``robot.stale_plan_s`` (``Navigator``).
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

from ccd_server.planning.navigation import Navigator
from ccd_server.service.map_feed import NavigableMap
from wsn_common.config import ScenarioConfig
from wsn_common.errors import MessageError, PlanningError
from wsn_common.io.inbox import AsyncInbox
from wsn_common.io.wakeup import Wakeup
from wsn_common.io.transport import Transport
from wsn_common.protocol import (FleetState, Goal, GoalCancel, Keys, NoPathDetail, Pose, RobotDescription,
                                 RobotLeave)
from wsn_common.regions import DirtyRegion

log = logging.getLogger("ccd_server.nav")


@dataclass(frozen=True)
class PoseArrived:
    """A robot's ``robots/{id}/pose`` sample (key and payload as received)."""

    key: str
    payload: bytes
    kind: str = "pose"


@dataclass(frozen=True)
class GoalArrived:
    """A robot's ``robots/{id}/goal`` sample (key and payload as received)."""

    key: str
    payload: bytes
    kind: str = "goal"


@dataclass(frozen=True)
class LifecycleArrived:
    """A robot's ``robots/{id}/join``, ``/leave`` or ``/cancel`` sample (``kind`` names which)."""

    kind: str
    key: str
    payload: bytes


@dataclass(frozen=True)
class RobotToken:
    """A robot's liveliness token ``robots/{id}/alive`` appeared or went away."""

    key: str
    alive: bool
    kind: str = "alive"


class NavService:
    def __init__(self, cfg: ScenarioConfig, bus: Transport, maps: NavigableMap) -> None:
        """``maps``: a ``MapService`` or a tiled CCD's ``TiledMapService`` (``grid``, ``version``,
        ``sets(region)``, ``set_robot_discs``, ``map_listeners``, ``robot_ids``)."""
        self.cfg = cfg
        self.bus = bus
        self.maps = maps
        self.keys = Keys(cfg.network.prefix)
        self.nav = Navigator(cfg, maps.grid, maps.ccd_epoch)
        self.guard = maps.guard
        self._dirty = DirtyRegion.full(maps.grid.shape)
        self._pubs: dict[str, object] = {}
        self._task: asyncio.Task | None = None
        self._inbox: AsyncInbox | None = None
        self.malformed = 0
        self.stalls_credited_s = 0.0  # loop gaps not counted as robot silence (_loop)
        self._fleet_pub = None
        self._fleet_due = True  # publish ccd/fleet at the next tick (a robot joined or left)
        self._last_fleet_t = -1e18
        self._tokens: set[str] = set()  # robots whose liveliness token is up
        self._discs_changed = False
        self._wake = Wakeup()  # set by a map change: run a pass now
        self._dirty_t: float | None = None  # time.time() of the first change not yet synced

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._inbox = inbox = AsyncInbox(loop, self._on_messages)
        k = self.keys
        self.bus.subscribe(k.robot_pose_all, lambda key, p: inbox.push(PoseArrived(key, p)))
        self.bus.subscribe(k.robot_goal_all, lambda key, p: inbox.push(GoalArrived(key, p)))
        for kind, key in (("join", k.robot_join_all), ("leave", k.robot_leave_all), ("cancel", k.robot_cancel_all)):
            self.bus.subscribe(key, lambda key, p, kind=kind: inbox.push(LifecycleArrived(kind, key, p)))
        self.bus.liveliness_subscribe(k.robot_alive_all, lambda key, alive: inbox.push(RobotToken(key, alive)))
        self._fleet_pub = self.bus.publisher(k.ccd_fleet, command=True, json_payload=True)
        self.maps.map_listeners.append(self._on_map)
        self.maps.robot_ids = lambda: sorted(self.nav.robots)
        self.maps.fleet_summary = self.nav.fleet
        self._task = self.guard.supervise("nav", self._loop)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        if self._inbox is not None:
            self._inbox.close()

    def _on_map(self, dirty: DirtyRegion) -> None:
        if dirty.is_empty:
            return
        if self._dirty_t is None:
            self._dirty_t = time.time()
        self._dirty = self._dirty.union(dirty)
        self._wake.set()

    def _on_messages(self, items: list) -> None:
        self._discs_changed = False
        now = time.time()
        superseded = self._superseded_poses(items, now)
        for i, msg in enumerate(items):
            if i in superseded:
                continue
            kind = msg.kind  # the key class it is counted under
            try:
                rid = self.keys.robot_of(msg.key)
            except MessageError as err:
                self.guard.count_refused(kind, "bad_robot_id")
                log.warning("ignored a %s on %s: %s", kind, msg.key, err)
                continue
            try:
                if isinstance(msg, PoseArrived):
                    self._on_pose(rid, Pose.from_bytes(msg.payload), now)
                elif isinstance(msg, GoalArrived):
                    self._on_goal(rid, msg.payload, now)
                elif isinstance(msg, RobotToken):
                    self._on_token(rid, msg.alive)
                else:
                    self._on_lifecycle(rid, msg, now)
            except (MessageError, ValueError) as err:
                self.malformed += 1
                self.guard.count_malformed(kind)
                log.warning("ignored a %s on %s: %s", type(msg).__name__, msg.key, err)
        if self._discs_changed:
            self.maps.set_robot_discs(self.nav.robot_discs())

    def _superseded_poses(self, items: list, now: float) -> set[int]:
        """Indices of the poses in this burst that a later pose of the same robot, one that will
        be taken, supersedes: each pose costs the navigation its robot's overlays and a search
        update, a busy loop drains two to four poses of each of 20 robots at once, and only the
        newest says where the robot is. A pose that will be refused is never skipped (it is
        counted as refused), nor is one whose later poses are all refused."""
        keys = [m.key for m in items if isinstance(m, PoseArrived)]
        if len(set(keys)) == len(keys):
            return set()
        newest_taken: set[str] = set()
        out: set[int] = set()
        for i in range(len(items) - 1, -1, -1):
            msg = items[i]
            if isinstance(msg, PoseArrived) and self._pose_taken(msg, now):
                if msg.key in newest_taken:
                    out.add(i)
                else:
                    newest_taken.add(msg.key)
        return out

    def _pose_taken(self, msg: PoseArrived, now: float) -> bool:
        """Whether ``_on_messages`` would take this pose (a valid robot key and pose, not refused)."""
        try:
            self.keys.robot_of(msg.key)
            pose = Pose.from_bytes(msg.payload)
        except (MessageError, ValueError):
            return False
        return self.nav.pose_refusal(pose, now) is None

    def _on_pose(self, rid: str, pose: Pose, now: float) -> None:
        why = self.nav.pose_refusal(pose, now)
        if why is not None:
            self.guard.count_refused("pose", why)
            log.debug("robot %s: pose refused (%s)", rid, why)
            return
        if rid not in self.nav.robots:
            self._fleet_due = True
            log.info("robot %s: first pose (%.3f, %.3f)", rid, pose.x, pose.y)
        self.nav.set_pose(rid, pose, now)
        self._discs_changed = True

    def _on_goal(self, rid: str, payload: bytes, now: float) -> None:
        """A goal, answered: a plan, or a ``no_path`` saying why not, also for a malformed goal
        (so a client does not re-send it for ever)."""
        try:
            goal = Goal.from_bytes(payload)
        except MessageError as err:
            self.malformed += 1
            self.guard.count_malformed("goal")
            log.warning("robot %s: malformed goal: %s", rid, err)
            self._refuse(rid, f"{NoPathDetail.BAD_GOAL}: {err}", now)
            return
        self._sync_map()
        try:
            self.nav.set_goal(rid, goal, now)
        except PlanningError as err:  # a well-formed goal we cannot plan to: say so
            self.guard.count_refused("goal", "radius_too_large" if "radius_m" in str(err) else "refused")
            log.warning("robot %s: goal refused: %s", rid, err)
            self._refuse(rid, str(err), now)
            return
        self._fleet_due = self._discs_changed = True
        log.info("robot %s: new goal %s", rid, self.nav.robots[rid].goal_xy)

    def _refuse(self, rid: str, why: str, now: float) -> None:
        refusal = self.nav.refuse_goal(rid, why, now, self.maps.version)
        self._publisher(rid).put(refusal.to_bytes())

    def _on_token(self, rid: str, alive: bool) -> None:
        if alive:
            self._tokens.add(rid)
            return
        if rid in self._tokens:
            self._tokens.discard(rid)
            self._leave(rid, "its liveliness token went away")

    def _on_lifecycle(self, rid: str, msg: LifecycleArrived, now: float) -> None:
        if msg.kind == "join":
            desc = RobotDescription.from_bytes(msg.payload)
            try:
                self.nav.join(rid, desc, now)
            except PlanningError as err:
                self.guard.count_refused("join", "radius_too_large")
                log.warning("robot %s: join refused: %s", rid, err)
                self._refuse(rid, str(err), now)
                return
            self._fleet_due = self._discs_changed = True
            log.info("robot %s: joined (radius %.3f m)", rid, desc.radius_m)
        elif msg.kind == "leave":
            leave = RobotLeave.from_bytes(msg.payload)
            self._leave(rid, leave.reason or "it left")
        else:
            GoalCancel.from_bytes(msg.payload)
            reply = self.nav.cancel(rid, now, self.maps.version)
            if reply is not None:
                self._publisher(rid).put(reply.to_bytes())
                self._fleet_due = self._discs_changed = True
                log.info("robot %s: goal cancelled", rid)

    def _leave(self, rid: str, why: str) -> None:
        if self.nav.leave(rid):
            self._fleet_due = self._discs_changed = True
            log.info("robot %s left: %s", rid, why)

    def _sync_map(self) -> None:
        """The map's changes into the navigation: point by point where the map knows them (the
        tiled coordinator), else over the dirty region its listeners were told."""
        region, self._dirty = self._dirty, DirtyRegion.none()
        self._dirty_t = None
        changed = self.maps.changed_sets()
        if changed is not None:
            self.nav.map_changed_at(*changed)
        elif not region.is_empty:
            sets = self.maps.sets(region)
            self.nav.map_changed(region, sets.S, sets.U)

    def _publish_fleet(self, now: float) -> None:
        """``ccd/fleet``: at once when a robot joined or left, else every ``fleet.publish_interval_s``."""
        if self._fleet_pub is None:
            return
        if not self._fleet_due and now - self._last_fleet_t < self.cfg.fleet.publish_interval_s:
            return
        self._fleet_due = False
        self._last_fleet_t = now
        msg = FleetState(robots=self.nav.fleet(), stamp=now, ccd_epoch=self.maps.ccd_epoch)
        self._fleet_pub.put(msg.to_bytes())

    def _publisher(self, rid: str):
        if rid not in self._pubs:
            self._pubs[rid] = self.bus.publisher(self.keys.robot_path(rid), command=True, json_payload=True)
        return self._pubs[rid]

    async def _loop(self) -> None:
        tick_s = self.cfg.ccd.nav_tick_s
        last_tick = time.monotonic()
        while True:
            await self._wake.wait(tick_s)  # a map change (_on_map) or, at the latest, one tick
            tick = time.monotonic()
            stall_s = tick - last_tick - tick_s
            last_tick = tick
            if stall_s > self.cfg.ccd.nav_stall_credit_after_s:  # paused or starved: not the robots' silence
                self.nav.credit_stall(stall_s)
                self.stalls_credited_s += stall_s
            t_pass = time.time()
            dirty_t = self._dirty_t
            self._sync_map()
            now = t_synced = time.time()
            gone = self.nav.expire(now)
            if gone:
                log.warning("robots %s went silent for %.1f s: they leave the plans", gone,
                            self.cfg.ccd.robot_timeout_s)
                self.maps.set_robot_discs(self.nav.robot_discs())
                self._fleet_due = True
            self._publish_fleet(now)
            due = self.nav.due(now, self.maps.version)
            if self.nav.last_pass.reroutes_deferred:
                self._wake.set()  # the robots behind the cap: the next pass, at once
            t_planned = time.time()
            if t_planned - t_pass > self.cfg.ccd.slow_pass_log_s:
                w = self.nav.last_pass
                log.info("slow navigation pass: %.0f ms (map sync and cost fields %.0f ms; %d reroutes (%d left for "
                         "the next pass), %d new goals, %d repairs searched in %.0f ms; fleet dispatch %.0f ms)",
                         (t_planned - t_pass) * 1e3, (t_synced - t_pass) * 1e3, w.reroutes, w.reroutes_deferred,
                         w.new_goals, w.repairs, w.replan_ms, w.fleet_ms)
            for rid, msg in due:
                self._publisher(rid).put(msg.to_bytes())
                if msg.reason != "refresh":
                    log.info("robot %s: plan %d (%s) %d waypoints cost %.3f; latency: map change at %.6f, "
                             "pass at %.6f, synced %.6f, planned %.6f, published %.6f (searches %.1f ms, "
                             "fleet %.1f ms)", rid, msg.plan_id, msg.reason, len(msg.waypoints), msg.cost,
                             dirty_t if dirty_t is not None else -1.0, t_pass, t_synced, t_planned, time.time(),
                             self.nav.last_pass.replan_ms, self.nav.last_pass.fleet_ms)
