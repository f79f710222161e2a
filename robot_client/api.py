"""A typed Python API for writing your own robot against the CCD: ``RobotLink``.

::

    with RobotLink.connect(["tcp/127.0.0.1:7447"], robot_id="r7", radius_m=0.1) as link:
        link.set_goal(cell=400)
        for plan in link.plans(timeout_s=60):   # each new plan, as it comes
            ...                                  # drive it, calling link.publish_pose(x, y)

The link does the protocol's duties (docs/PROTOCOL.md §7) so the robot does not have to: it
joins (``RobotDescription`` on ``{p}/robots/{id}/join``, then the liveliness token
``{p}/robots/{id}/alive``), follows one live CCD, drops late and foreign plans, tells a new or
forgetful CCD its description and goal again, and keeps the newest ``ccd/fleet`` and the other
robots' poses for keep-clear (``others``, ``keep_clear``). Those decisions are
``robot_client.ccd_navigation.LinkCore``'s (pure); this class is its I/O.

Threads: the transport's callbacks run on its own threads and only queue what arrives
(plans and tokens in order, the newest fleet and pose of each robot in a slot). Everything is
decoded and decided in ``tick(now)``, under the link's lock, on whichever thread calls it: the
robot's loop, ``plans()`` while it waits, or the link's helper thread (``start_background``,
started by ``connect`` unless ``background=False``, and by ``on_plan`` and ``aplans``). New
plans then go to ``tick``'s caller, to ``plans()``'s queue, to each ``on_plan`` callback (on the
ticking thread) and to each ``aplans()`` iterator (through ``loop.call_soon_threadsafe``).
Time is the link's ``clock`` (default ``time.time``, the clock of pose stamps).
"""

from __future__ import annotations

import asyncio
import logging
import queue
import re
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError, MessageError
from wsn_common.io.transport import Handle, Publisher, Transport
from wsn_common.protocol import (ROBOT_ID_PATTERN, FleetState, Goal, GoalCancel, Keys, Message, PathMsg,
                                 Pose, RobotDescription, RobotLeave)

from robot_client.ccd_navigation import CcdFollowing, LinkCore, PlanEvent
from robot_client.keep_clear import Disc, first_conflict, path_ahead

log = logging.getLogger("robot_client")

#: Plans queued for ``plans()`` beyond this drop the oldest: a newer plan supersedes them.
PLAN_QUEUE_MAX = 64
#: ``leave`` waits this long before it undeclares the token, and ``close`` of a transport the
#: link opened this long after the last message: Zenoh's close has no flush and would discard
#: the ``leave`` (docs/ZENOH.md), and a token's end can overtake it.
CLOSE_LINGER_S = 0.1


@dataclass(frozen=True)
class _Token:
    key: str
    alive: bool


@dataclass(frozen=True)
class _Path:
    payload: bytes


class RobotLink:
    """One robot's link to the CCD over a ``Transport``; see the module docstring.

    Build it with ``connect`` (opens a Zenoh session, or takes ``transport=``, and joins), or
    directly over a transport and call ``join``. A context manager: leaving the block leaves
    the fleet and closes the link.
    """

    def __init__(self, transport: Transport, *, robot_id: str, radius_m: float,
                 max_speed_mps: float | None = None, cfg: ScenarioConfig | None = None,
                 clock: Callable[[], float] = time.time, owns_transport: bool = False) -> None:
        if not re.match(ROBOT_ID_PATTERN, robot_id):
            raise ConfigError(f"robot_id {robot_id!r} must match {ROBOT_ID_PATTERN}")
        try:
            description = RobotDescription(radius_m=radius_m, max_speed_mps=max_speed_mps)
        except ValidationError as err:
            first = err.errors()[0]
            raise ConfigError(f"{first['loc'][0]}: {first['msg']}") from None
        self.cfg = cfg if cfg is not None else ScenarioConfig()
        self.transport = transport
        self.keys = Keys(self.cfg.network.prefix)
        self.robot_id = robot_id
        self.core = LinkCore(robot_id, self.cfg, description)
        self._clock = clock
        self._owns_transport = owns_transport
        self._tick_s = min(self.cfg.robot.goal_resend_s, self.cfg.robot.stale_plan_s) / 4
        self._lock = threading.RLock()  # the core, the publishers, the consumers
        self._inbox: queue.SimpleQueue[_Token | _Path] = queue.SimpleQueue()
        self._slot_lock = threading.Lock()
        self._fleet_slot: bytes | None = None
        self._pose_slots: dict[str, bytes] = {}
        self._changed = threading.Condition()  # something arrived, or a plan was handed out
        self._news = 0
        self._pending: deque[PlanEvent] | None = None  # plans()'s queue, from its first call
        self._callbacks: list[Callable[[PlanEvent], None]] = []
        self._async: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = []
        self._pubs: dict[type[Message], Publisher] = {}
        self._pose_pub: Publisher | None = None
        self._handles: list[Handle] = []
        self._token: Handle | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        self._last_put_s = -1e18  # time.monotonic() of the last message sent
        self.malformed = 0  # messages that did not decode (logged and dropped)

    @classmethod
    def connect(cls, connect: Sequence[str] = ("tcp/127.0.0.1:7447",), *, robot_id: str, radius_m: float,
                max_speed_mps: float | None = None, cfg: ScenarioConfig | None = None,
                transport: Transport | None = None, background: bool = True,
                clock: Callable[[], float] = time.time) -> "RobotLink":
        """A joined link. Without ``transport`` it opens a Zenoh peer session to the ``connect``
        endpoints (``cfg.network``'s other settings) and closes it on ``close``; with one (an
        open ``Bus``, a ``MemoryBus`` in tests) it uses it and leaves it open. ``background``:
        start the helper thread that ticks the link (``start_background``)."""
        cfg = cfg if cfg is not None else ScenarioConfig()
        owns = transport is None
        if transport is None:
            from wsn_common.io.zenoh_bus import Bus  # here: the pure uses of the API need no Zenoh

            transport = Bus.open(cfg.network, connect=list(connect))
        try:
            link = cls(transport, robot_id=robot_id, radius_m=radius_m, max_speed_mps=max_speed_mps,
                       cfg=cfg, clock=clock, owns_transport=owns)
        except ConfigError:
            if owns:
                transport.close()
            raise
        try:
            link.join()
            if background:
                link.start_background()
        except BaseException:
            link.close()
            raise
        return link

    # ---- the robot's side -------------------------------------------------------------------
    def join(self) -> None:
        """Publish the ``RobotDescription``, then declare the token ``robots/{id}/alive``. The
        first call also declares the link's subscriptions and publishers."""
        with self._lock:
            self._check_open()
            self._declare()
            self._send(self.core.join(self._clock()))
            if self._token is None:
                self._token = self.transport.token(self.keys.robot_alive(self.robot_id))

    def set_goal(self, cell: int | None = None, *, x: float | None = None, y: float | None = None,
                 goal: Goal | None = None) -> Goal:
        """Ask the CCD for a plan to a cell (its centre) or to ``x``, ``y`` (metres), or to a
        ready ``goal``; sent at once (with the description), then again when the CCD may not
        know it. Returns the goal sent."""
        if goal is None:
            try:
                goal = Goal(cell=cell, x=x, y=y)
            except ValidationError as err:
                raise ConfigError(f"set_goal: {err.errors()[0]['msg']}") from None
        with self._lock:
            self._check_joined("set_goal")
            self._send(self.core.set_goal(goal, self._clock()))
        return goal

    def cancel_goal(self, reason: str | None = None) -> None:
        """Drop the goal: the CCD answers with a ``cancelled`` plan (stop)."""
        with self._lock:
            self._check_joined("cancel_goal")
            self._send(self.core.cancel_goal(reason))

    def publish_pose(self, x: float, y: float, theta: float = 0.0, stamp: float | None = None) -> None:
        """The robot's pose (metres, radians; ``stamp`` default: the link's clock now). Publish
        it at ``robot.pose_rate_hz`` while joined: a robot silent for ``ccd.robot_timeout_s``
        has left."""
        pose = Pose(x=float(x), y=float(y), theta=float(theta),
                    stamp=self._clock() if stamp is None else float(stamp))
        with self._lock:
            self._check_joined("publish_pose")
            assert self._pose_pub is not None  # declared by join()
            self._pose_pub.put(pose.to_bytes())

    def leave(self, reason: str | None = None) -> None:
        """Publish ``RobotLeave`` and undeclare the token (publish no pose after it: a newer
        pose is a robot that came back). ``join`` may follow."""
        with self._lock:
            if self._closed or not self.core.joined:
                return
            self._send(self.core.leave(reason))
            token, self._token = self._token, None
        if token is not None:
            # the token's end may overtake the message (measured): let the reason arrive first
            time.sleep(CLOSE_LINGER_S)
            token.undeclare()

    def close(self) -> None:
        """Leave (if joined), stop the helper thread, end every iterator, undeclare everything,
        and close the transport if the link opened it (idempotent)."""
        self.leave("closed")
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs, self._async = self._async, []
            handles, self._handles = self._handles, []
        with self._changed:
            self._news += 1
            self._changed.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        for loop, q in subs:
            _hand_to(loop, q, None)
        for h in reversed(handles):
            try:
                h.undeclare()
            except Exception:  # a transport already closed by its owner
                pass
        if self._owns_transport:
            linger = self._last_put_s + CLOSE_LINGER_S - time.monotonic()
            if linger > 0:
                time.sleep(linger)
            self.transport.close()

    def __enter__(self) -> "RobotLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- plans --------------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> list[PlanEvent]:
        """Take what arrived and send what is due at ``now`` (default: the link's clock); the
        new plans, which also go to ``plans()``, the callbacks and the async iterators."""
        now = self._clock() if now is None else float(now)
        with self._lock:
            if self._closed or not self._handles:
                return []
            events = self._drain(now)
            self._send(self.core.due(now))
            if self._pending is not None:
                self._pending.extend(events)
            callbacks, subs = list(self._callbacks), list(self._async)
        for ev in events:
            for fn in callbacks:
                try:
                    fn(ev)
                except Exception:  # the robot's bug must not stop the link
                    log.exception("%s: an on_plan callback failed", self.robot_id)
            for loop, q in subs:
                if not _hand_to(loop, q, ev):
                    with self._lock:
                        if (loop, q) in self._async:
                            self._async.remove((loop, q))
        if events:
            with self._changed:
                self._news += 1
                self._changed.notify_all()
        return events

    def plans(self, timeout_s: float | None = None) -> Iterator[PlanEvent]:
        """The new plans, as they come, for ``timeout_s`` seconds (None: until the link closes);
        it ticks the link while it waits. Plans that come while nobody iterates wait in a queue
        that starts with the current plan at the first call; so ``for plan in
        link.plans(timeout_s=dt)`` in a loop at ``1 / dt`` Hz misses none."""
        deadline = None if timeout_s is None else time.monotonic() + float(timeout_s)
        with self._lock:
            if self._pending is None:
                self._pending = deque(maxlen=PLAN_QUEUE_MAX)
                if self.core.current is not None:
                    self._pending.append(self.core.current)
        while True:
            with self._changed:
                seen = self._news
            self.tick()
            with self._lock:
                event = self._pending.popleft() if self._pending else None
            if event is not None:
                yield event
                continue
            left = None if deadline is None else deadline - time.monotonic()
            if self._closed or (left is not None and left <= 0):
                return
            wait_s = self._tick_s if left is None else min(left, self._tick_s)
            with self._changed:
                self._changed.wait_for(lambda: self._news != seen or self._closed, wait_s)

    def on_plan(self, fn: Callable[[PlanEvent], None]) -> Callable[[], None]:
        """Call ``fn(plan)`` for each new plan (on the ticking thread: the helper thread, which
        this starts); returns a function that unregisters ``fn``."""
        with self._lock:
            self._callbacks.append(fn)
        self.start_background()

        def unregister() -> None:
            with self._lock:
                if fn in self._callbacks:
                    self._callbacks.remove(fn)
        return unregister

    async def aplans(self) -> AsyncIterator[PlanEvent]:
        """``async for plan in link.aplans()``: the current plan, if any, then each new one,
        until the link closes. Starts the helper thread, which hands plans to this loop."""
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[PlanEvent | None] = asyncio.Queue()
        with self._lock:
            if self._closed:
                return
            if self.core.current is not None:
                q.put_nowait(self.core.current)
            self._async.append((loop, q))
        self.start_background()
        try:
            while (event := await q.get()) is not None:
                yield event
        finally:
            with self._lock:
                if (loop, q) in self._async:
                    self._async.remove((loop, q))

    def start_background(self) -> None:
        """Tick the link on a helper thread (when something arrives, else every
        ``min(robot.goal_resend_s, robot.stale_plan_s) / 4``) until ``close``."""
        with self._lock:
            if self._thread is not None or self._closed:
                return
            self._thread = threading.Thread(target=self._background, name=f"robot-link-{self.robot_id}",
                                            daemon=True)
            self._thread.start()

    def _background(self) -> None:
        while not self._closed:
            with self._changed:
                seen = self._news
            try:
                self.tick()
            except Exception:  # e.g. the transport closed under it: keep the thread's word
                log.exception("%s: the link's tick failed", self.robot_id)
            with self._changed:
                self._changed.wait_for(lambda: self._news != seen or self._closed, self._tick_s)

    # ---- views --------------------------------------------------------------------------------
    @property
    def current_plan(self) -> PlanEvent | None:
        """The newest plan taken (None before the first)."""
        return self.core.current

    def plan_stale(self, now: float | None = None) -> bool:
        """Nothing of the current plan heard for ``robot.stale_plan_s``: stop until it comes."""
        with self._lock:
            return self.core.stale(self._clock() if now is None else now)

    @property
    def following(self) -> CcdFollowing:
        """Which CCD the link follows (``following.followed``: its epoch, or None)."""
        return self.core.following

    @property
    def fleet(self) -> FleetState | None:
        """The newest ``ccd/fleet`` of the followed (or a live) CCD."""
        return self.core.fleet

    def others(self, now: float | None = None) -> list[Disc]:
        """The other robots' discs now (``LinkCore.others``)."""
        now = self._clock() if now is None else float(now)
        with self._lock:
            self._drain_slots(now)
            return self.core.others(now)

    def keep_clear(self, x: float, y: float, waypoints, next_index: int = 0,
                   now: float | None = None) -> Disc | None:
        """The robot's own guard (``robot_client.keep_clear``): the disc that driving the next
        ``fleet.guard_lookahead_m`` from ``(x, y)`` along ``waypoints[next_index:]`` would come
        too close to (stop this step), or None (drive on)."""
        ahead = path_ahead((x, y), np.asarray(waypoints, dtype=np.float64).reshape(-1, 2), next_index,
                           self.cfg.fleet.guard_lookahead_m)
        return first_conflict(ahead, self.core.description.radius_m, self.others(now),
                              self.cfg.fleet.guard_margin_m)

    # ---- transport side -------------------------------------------------------------------------
    def _declare(self) -> None:
        if self._handles:
            return
        k, rid, t = self.keys, self.robot_id, self.transport
        self._pubs = {RobotDescription: t.publisher(k.robot_join(rid), command=True, json_payload=True),
                      Goal: t.publisher(k.robot_goal(rid), command=True, json_payload=True),
                      GoalCancel: t.publisher(k.robot_cancel(rid), command=True, json_payload=True),
                      RobotLeave: t.publisher(k.robot_leave(rid), command=True, json_payload=True)}
        self._pose_pub = t.publisher(k.robot_pose(rid), command=True, json_payload=True)
        self._handles = [t.liveliness_subscribe(k.ccd_alive_all, self._on_token),
                         t.subscribe(k.robot_path(rid), self._on_path),
                         t.subscribe(k.ccd_fleet, self._on_fleet),
                         t.subscribe(k.robot_pose_all, self._on_pose),
                         *self._pubs.values(), self._pose_pub]

    def _send(self, messages: list[Message]) -> None:
        for m in messages:
            self._pubs[type(m)].put(m.to_bytes())
        if messages:
            self._last_put_s = time.monotonic()

    def _bump(self) -> None:
        with self._changed:
            self._news += 1
            self._changed.notify_all()

    def _on_token(self, key: str, alive: bool) -> None:  # transport thread
        self._inbox.put(_Token(key, alive))
        self._bump()

    def _on_path(self, key: str, payload: bytes) -> None:  # transport thread
        self._inbox.put(_Path(bytes(payload)))
        self._bump()

    def _on_fleet(self, key: str, payload: bytes) -> None:  # transport thread
        with self._slot_lock:
            self._fleet_slot = bytes(payload)

    def _on_pose(self, key: str, payload: bytes) -> None:  # transport thread
        try:
            rid = self.keys.robot_of(key)
        except MessageError:
            return  # a key that names no robot
        if rid != self.robot_id:
            with self._slot_lock:
                self._pose_slots[rid] = bytes(payload)

    def _drain(self, now: float) -> list[PlanEvent]:
        events: list[PlanEvent] = []
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                break
            try:
                if isinstance(item, _Token):
                    self.core.on_token(self.keys.epoch_of(item.key), item.alive, now)
                    continue
                event = self.core.on_path(PathMsg.from_bytes(item.payload), now)
            except MessageError as err:
                self._malformed(err)
                continue
            if event is not None:
                events.append(event)
        self._drain_slots(now)
        return events

    def _drain_slots(self, now: float) -> None:
        with self._slot_lock:
            fleet, self._fleet_slot = self._fleet_slot, None
            poses, self._pose_slots = self._pose_slots, {}
        try:
            if fleet is not None:
                self.core.on_fleet(FleetState.from_bytes(fleet), now)
        except MessageError as err:
            self._malformed(err)
        for rid, payload in poses.items():
            try:
                self.core.on_pose(rid, Pose.from_bytes(payload), now)
            except MessageError:
                self.malformed += 1  # another robot's problem: counted, not logged at 20 Hz

    def _malformed(self, err: MessageError) -> None:
        self.malformed += 1
        log.warning("%s: ignored malformed message: %s", self.robot_id, err)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.robot_id}: the link is closed")

    def _check_joined(self, what: str) -> None:
        self._check_open()
        if not self.core.joined:
            raise RuntimeError(f"{self.robot_id}: {what}() needs a joined link (join() first)")


def _hand_to(loop: asyncio.AbstractEventLoop, q: asyncio.Queue, item: PlanEvent | None) -> bool:
    """Queue ``item`` for an ``aplans`` iterator on its own loop; False when that loop is gone."""
    try:
        loop.call_soon_threadsafe(q.put_nowait, item)
    except RuntimeError:  # the loop was closed
        return False
    return True


__all__ = ["CLOSE_LINGER_S", "Disc", "PLAN_QUEUE_MAX", "PlanEvent", "RobotLink"]
