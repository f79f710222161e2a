"""Which robots a sensor node simulates, and how big each one is (pure bookkeeping).

Why this exists (issue 10): the CCD's echo filter explains a robot's echoes with the radius it
accepted for that robot, so a node that simulates another radius makes echoes nobody explains
(the robot walls itself in), and a robot nobody removes stays in the simulation as a ghost.

Radius, the first rule that applies:

1. **the CCD's**: the robot's ``radius_m`` in the newest ``FleetState`` of a live CCD (one whose
   token ``ccd/alive/{epoch}`` is up; the newest state of any live CCD wins, as for tilings).
   Authoritative: it is what the echo filter uses. A state of no live CCD is not followed (one
   that overtakes its token is dropped: the CCD repeats it every ``fleet.publish_interval_s``);
   when the followed CCD's token goes, its radii go with it.
2. **the robot's declaration**: the newest of its join's ``RobotDescription.radius_m`` and its
   ``Goal.radius_m``. One above ``max_radius_m`` (``ccd.max_robot_radius_m``) is **ignored**, not
   capped: the CCD refuses it and keeps planning and filtering with the radius it had, so
   ignoring keeps the simulated disc the one the filter expects; a capped disc would be one
   nobody plans for, and a forged 10 m join would still blind every sensor around it.
3. ``default_radius_m`` (the config's ``robot.radius_m``).

A robot's absence from a ``FleetState`` never removes it (a restarted CCD knows no robots at
first): it only falls back to rule 2 or 3.

Presence: a robot enters the world with its first pose and leaves it on its ``RobotLeave``, when
its liveliness token ``robots/{id}/alive`` goes (only a token that was seen: a plain client with
no token is not missing one), or when a robot without a live token sends no pose for
``timeout_s`` (``ccd.robot_timeout_s``). A departure forgets the declaration, as the CCD forgets
the robot. A new pose after a departure is a new arrival, except a pose stamped no later than
the newest one heard before the departure (a duplicate, or one overtaken by the leave): it would
bring the ghost back. A join or a token appearing starts a new session and lifts that guard, so
a returning robot whose clock is behind the old one's is taken at once.

Time is only ever an argument (``now``, the node's clock in seconds). Each input returns the
``BodyChange`` list the node applies to its ``World`` (``Placed``: ``set_robot``; ``Removed``:
``remove_robot``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from wsn_common.config import ScenarioConfig
from wsn_common.protocol import FleetState
from wsn_common.robot_motion import JUMP_SPEED_FACTOR, Motion, next_motion


class RadiusSource(StrEnum):
    """Which rule gave a robot's simulated radius."""

    CCD = "ccd"  # the live CCD's FleetState
    DECLARED = "declared"  # the robot's join or goal
    CONFIG = "config"  # robot.radius_m


class Departure(StrEnum):
    """Why a robot left the simulated world."""

    LEFT = "left"  # its RobotLeave
    TOKEN_LOST = "token_lost"  # its liveliness token went
    SILENT = "silent"  # no pose for the timeout, and no live token


@dataclass(frozen=True)
class Placed:
    """Put or move the robot's disc (``World.set_robot``). ``arrived``: it was not in the world;
    ``resized``: it was, with another radius."""

    robot_id: str
    x_m: float
    y_m: float
    radius_m: float
    source: RadiusSource
    arrived: bool = False
    resized: bool = False


@dataclass(frozen=True)
class Removed:
    """Take the robot's disc out of the world (``World.remove_robot``)."""

    robot_id: str
    why: Departure


BodyChange = Placed | Removed


@dataclass
class _Robot:
    declared_radius_m: float | None = None
    present: bool = False
    x_m: float = 0.0
    y_m: float = 0.0
    radius_m: float = 0.0  # as last placed
    source: RadiusSource = RadiusSource.CONFIG
    last_pose_t: float = -math.inf  # node clock of the last pose taken
    newest_stamp: float = -math.inf  # newest pose stamp heard
    token_alive: bool = False
    revival_guard: float | None = None  # after a departure: poses stamped <= this are stale
    motion: Motion | None = None  # its newest pose and velocity (robot clock)


class RobotBodies:
    """Every robot the node knows of: where its disc is, how big, whether it is still there.

    Robots not in the world (declared but never posed, or departed) are kept for their
    declaration and revival guard, at most ``MAX_ABSENT`` of them (the oldest go first), so
    peers inventing robot ids cannot grow the node without bound.
    """

    MAX_ABSENT = 1024

    def __init__(self, *, default_radius_m: float, max_radius_m: float, timeout_s: float,
                 motion_horizon_s: float = 0.0, max_speed_mps: float = math.inf) -> None:
        self.default_radius_m = float(default_radius_m)
        self.max_radius_m = float(max_radius_m)
        self.timeout_s = float(timeout_s)
        self.motion_horizon_s = float(motion_horizon_s)
        self.max_speed_mps = float(max_speed_mps)
        self._robots: dict[str, _Robot] = {}
        self._live_ccds: set[str] = set()
        self._fleet_epoch: str | None = None
        self._fleet_stamp = -math.inf
        self._fleet_radii: dict[str, float] = {}

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> RobotBodies:
        return cls(default_radius_m=cfg.robot.radius_m, max_radius_m=cfg.ccd.max_robot_radius_m,
                   timeout_s=cfg.ccd.robot_timeout_s, motion_horizon_s=cfg.nodes.robot_motion_horizon_s,
                   max_speed_mps=JUMP_SPEED_FACTOR * cfg.robot.max_speed_mps)

    # ---- views --------------------------------------------------------------------------------
    def placed(self) -> dict[str, tuple[float, float, float]]:
        """The robots in the world, ``{id: (x_m, y_m, radius_m)}``."""
        return {rid: (r.x_m, r.y_m, r.radius_m) for rid, r in self._robots.items() if r.present}

    def driven_on(self, t: float) -> dict[str, tuple[float, float, float]]:
        """The robots in the world where they are at ``t`` (the robots' clock), ``{id: (x_m, y_m,
        radius_m)}``: each carried on from its newest pose at the velocity of its last two, for at
        most ``motion_horizon_s`` (``wsn_common.robot_motion``). A sonar pinging between two
        poses sees the robot there, not where it last reported itself."""
        out = {}
        for rid, r in self._robots.items():
            if r.present:
                x, y = (r.x_m, r.y_m) if r.motion is None else r.motion.at(t, self.motion_horizon_s)
                out[rid] = (x, y, r.radius_m)
        return out

    def radius_of(self, robot_id: str) -> tuple[float, RadiusSource]:
        """The radius robot ``robot_id`` is (or would be) simulated with, and its rule."""
        fleet = self._fleet_radii.get(robot_id)
        if fleet is not None:
            return fleet, RadiusSource.CCD
        rob = self._robots.get(robot_id)
        if rob is not None and rob.declared_radius_m is not None:
            return rob.declared_radius_m, RadiusSource.DECLARED
        return self.default_radius_m, RadiusSource.CONFIG

    def declared(self, robot_id: str) -> float | None:
        """The radius robot ``robot_id`` declared (None: none taken)."""
        rob = self._robots.get(robot_id)
        return None if rob is None else rob.declared_radius_m

    @property
    def fleet_epoch(self) -> str | None:
        """The epoch of the CCD whose radii are followed (None: none)."""
        return self._fleet_epoch

    # ---- robot inputs -------------------------------------------------------------------------
    def pose(self, robot_id: str, x_m: float, y_m: float, stamp: float, now: float) -> list[BodyChange]:
        """A pose (``stamp`` is the robot's, ``now`` the node's clock)."""
        rob = self._robots.get(robot_id)
        if rob is None:
            rob = self._robots[robot_id] = _Robot()
        arrived = not rob.present
        if arrived:
            if rob.revival_guard is not None and stamp <= rob.revival_guard:
                return []  # a pose of the session that left
            rob.present, rob.revival_guard = True, None
        rob.x_m, rob.y_m = float(x_m), float(y_m)
        rob.motion = next_motion(None if arrived else rob.motion, rob.x_m, rob.y_m, stamp,
                                 max_gap_s=self.motion_horizon_s, max_speed_mps=self.max_speed_mps)
        rob.last_pose_t = now
        rob.newest_stamp = max(rob.newest_stamp, stamp)
        radius, source = self.radius_of(robot_id)
        resized = not arrived and radius != rob.radius_m
        rob.radius_m, rob.source = radius, source
        return [Placed(robot_id, rob.x_m, rob.y_m, radius, source, arrived=arrived, resized=resized)]

    def declare(self, robot_id: str, radius_m: float, *, new_session: bool = False) -> list[BodyChange] | None:
        """The robot declares its footprint (``new_session``: in a join, which also lifts the
        revival guard). None when the radius is refused (above ``max_radius_m``, or not a
        positive number): the previous declaration stands."""
        if not (math.isfinite(radius_m) and 0 < radius_m <= self.max_radius_m):
            if new_session:
                self._new_session(robot_id)
            return None
        rob = self._robots.get(robot_id)
        if rob is None:
            rob = self._robots[robot_id] = _Robot()
            self._prune()
        rob.declared_radius_m = float(radius_m)
        if new_session:
            rob.revival_guard = None
        return self._resize([robot_id])

    def left(self, robot_id: str) -> list[BodyChange]:
        """The robot's ``RobotLeave``."""
        return self._depart(robot_id, Departure.LEFT)

    def token(self, robot_id: str, alive: bool) -> list[BodyChange]:
        """The robot's liveliness token appeared (a new session) or went."""
        if alive:
            self._new_session(robot_id).token_alive = True
            return []
        rob = self._robots.get(robot_id)
        if rob is None or not rob.token_alive:
            return []  # a token never seen: nothing to lose
        rob.token_alive = False
        return self._depart(robot_id, Departure.TOKEN_LOST)

    def expire(self, now: float) -> list[BodyChange]:
        """Remove the robots without a live token whose poses stopped ``timeout_s`` ago."""
        silent = [rid for rid, r in self._robots.items()
                  if r.present and not r.token_alive and now - r.last_pose_t > self.timeout_s]
        return [change for rid in silent for change in self._depart(rid, Departure.SILENT)]

    # ---- CCD inputs ---------------------------------------------------------------------------
    def ccd_token(self, epoch: str, alive: bool) -> list[BodyChange]:
        """A CCD token appeared or went; the followed CCD's going drops its radii."""
        if alive:
            self._live_ccds.add(epoch)
            return []
        self._live_ccds.discard(epoch)
        if epoch != self._fleet_epoch:
            return []
        before = set(self._fleet_radii)
        self._fleet_epoch, self._fleet_stamp, self._fleet_radii = None, -math.inf, {}
        return self._resize(before)

    def fleet(self, msg: FleetState) -> list[BodyChange] | None:
        """A ``FleetState``: its radii become authoritative. None when it is not followed (of no
        live CCD, or older than the followed CCD's last one)."""
        if msg.ccd_epoch is None or msg.ccd_epoch not in self._live_ccds:
            return None
        if msg.ccd_epoch == self._fleet_epoch and msg.stamp < self._fleet_stamp:
            return None
        radii = {r.id: float(r.radius_m) for r in msg.robots
                 if math.isfinite(r.radius_m) and r.radius_m > 0}
        touched = set(self._fleet_radii) | set(radii)
        self._fleet_epoch, self._fleet_stamp, self._fleet_radii = msg.ccd_epoch, msg.stamp, radii
        return self._resize(touched)

    # ---- internals ----------------------------------------------------------------------------
    def _new_session(self, robot_id: str) -> _Robot:
        rob = self._robots.get(robot_id)
        if rob is None:
            rob = self._robots[robot_id] = _Robot()
            self._prune()
        rob.revival_guard = None
        return rob

    def _resize(self, robot_ids) -> list[BodyChange]:
        changes: list[BodyChange] = []
        for rid in sorted(robot_ids):
            rob = self._robots.get(rid)
            if rob is None or not rob.present:
                continue
            radius, source = self.radius_of(rid)
            if radius != rob.radius_m or source != rob.source:
                resized = radius != rob.radius_m
                rob.radius_m, rob.source = radius, source
                if resized:
                    changes.append(Placed(rid, rob.x_m, rob.y_m, radius, source, resized=True))
        return changes

    def _depart(self, robot_id: str, why: Departure) -> list[BodyChange]:
        rob = self._robots.get(robot_id)
        if rob is None or not rob.present:
            return []
        rob.present = False
        rob.declared_radius_m = None  # the CCD forgets it too: a new session declares again
        rob.revival_guard = rob.newest_stamp
        self._robots[robot_id] = self._robots.pop(robot_id)  # the newest absent: pruned last
        self._prune()
        return [Removed(robot_id, why)]

    def _prune(self) -> None:
        absent = [rid for rid, r in self._robots.items() if not r.present]
        for rid in absent[:max(0, len(absent) - self.MAX_ABSENT)]:
            del self._robots[rid]


__all__ = ["BodyChange", "Departure", "Placed", "RadiusSource", "Removed", "RobotBodies"]
