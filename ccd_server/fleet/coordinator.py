"""``FleetCoordinator``: one coordination round turns every robot's own path into a clearance.

Theory of operation (prioritised planning with space-time reservations, Silver 2005; path-
velocity decomposition, Kant & Zucker 1986; Open-RMF's traffic schedule):

1. Parked members reserve where they stand for the whole horizon; so do the robots *held* this
   round (below).
2. Robots with *yield precedence* (a robot that had to get out of the way and could not do so in
   time against the others' full-speed schedules) reserve their retreat next: the robots they
   yield to then wait for them instead of running them down.
3. Every other moving robot, in the coordinator's own priority order (goal time, then id; a
   re-prioritisation sticks across rounds), is velocity-tuned along its own path against what
   is reserved (:mod:`~ccd_server.fleet.schedule`) and reserves the result. When no timing
   along its path stays clear (a higher robot sweeps over it: head-on, swap) it *yields*: it
   drives to the nearest point of its free raster clear of the reserved schedules and of the
   full paths of the robots it yields to (:mod:`~ccd_server.fleet.retreat`), velocity-tuned as
   well. A yielding robot keeps its target while it stays clear, drives there, and only there
   looks at its own path again; it WAITs there until its own path is feasible. A robot held for
   the whole horizon by parked robots alone (left too close to one) steps clear of them the
   same way: waiting cannot help it.
4. A robot that can do neither is *infeasible*: the round restarts with a priority change, first
   yield precedence for it (when it has somewhere to go), else it moves to the front of the
   order, at most ``max_reorders`` times a round. Robots still infeasible then are held where
   they stand (WAIT, a stationary reservation reserved before everyone else; holding still is
   always mutually safe given the current positions) and counted in ``stats.infeasible``.
5. A robot reserved with precedence that has reached its retreat is released at the end of the
   round when its own path, tuned against *all* the other schedules of the round, is clear
   (pairwise clearance is symmetric, so nobody else has to change).
Between rounds, ``vet`` times the robots' new paths (reroutes around an obstacle) against the
last round's schedules of all the others, moved on to now, and against each other, in the
round's order: each drives its path, or up to the point where it must wait, clear of every
other schedule (pairwise clearance against all of them, lower priorities included, keeps the
joint schedule conflict-free: it is what the round would give them at the lowest priorities).
They go at once, and the next round re-plans them in their places. A reroute thus does not wait
for a whole round (10-40 ms for 20 robots on a busy machine).

6. Deadlocks: a robot that WAITs (or is held) without progress (moving < 1 cm) for
   ``deadlock_after_s`` while none of the robots it waits for progresses, directly or through
   the robots they wait for, is deadlocked: it is put ahead of its blockers in the order, or, if
   that was already tried for the same robots, the involved robots' places are shuffled (seeded
   generator). It counts as resolved once every involved robot has progressed again.

Pure: no I/O; time enters as ``now_s`` (the wall clock only measures ``last_round_ms``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ccd_server.fleet.members import Clearance, FleetMember, FleetStats, Instruction
from ccd_server.fleet.retreat import find_retreat
from ccd_server.fleet.schedule import (ReservationTable, SpeedProfile, arc_lengths, blockers, points_at,
                                       stationary, tune, working_path)
from wsn_common.config import FleetConfig
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid

FreeMask = Callable[[str], tuple[np.ndarray, Grid]]

PROGRESS_M = 0.01
"""A robot that moved less than this since its last progress has not progressed."""


@dataclass
class _Track:
    """What the coordinator remembers of one robot between rounds."""

    key: float
    anchor_xy: tuple[float, float]
    anchor_t: float                                  # last progress (moved >= PROGRESS_M)
    waiting_since: float | None = None               # first round of the current wait
    retreat_target: tuple[float, float] | None = None
    yields_to: tuple[str, ...] = ()
    precedence: bool = False                         # its retreat is reserved before the others


@dataclass
class _Resolution:
    involved: frozenset[str]
    at_s: float


@dataclass
class _Attempt:
    """One pass over the robots: the clearances, or the first infeasible robot and its blockers."""

    out: dict[str, Clearance] = field(default_factory=dict)
    infeasible: str | None = None
    blocking: tuple[str, ...] = ()
    dropped_precedence: set[str] = field(default_factory=set)


def moved_on(schedule: np.ndarray, steps: float) -> np.ndarray:
    """A schedule ``(H+1, 2)`` as seen ``steps`` (fractional) steps later: each step's position
    interpolated along it, the last one held at the end; negative ``steps``: as seen that much
    earlier, the first one held before it began."""
    sched = np.asarray(schedule, dtype=float)
    h = len(sched) - 1
    at = np.clip(np.arange(h + 1) + float(steps), 0, h)
    i0 = np.floor(at).astype(np.int64)
    i1 = np.minimum(i0 + 1, h)
    u = (at - i0)[:, None]
    return sched[i0] + u * (sched[i1] - sched[i0])


def _dist(a: tuple[float, float] | np.ndarray, b: tuple[float, float] | np.ndarray) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


class FleetCoordinator:
    """Coordinates every robot of the fleet, one :meth:`coordinate` round per navigation tick."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        self.n_steps = max(1, int(round(cfg.horizon_s / cfg.step_s)))
        self.round_interval_s = cfg.round_interval_s or cfg.step_s
        self.stats = FleetStats()
        self.order: list[str] = []
        """The priority order of the robots that had a path (first = planned first)."""
        self.reservations: dict[str, np.ndarray] = {}
        """Each robot's schedule (H+1, 2) of the last round."""
        self.reserved_at_s = -1e18  # now_s of the last round (its schedules' t = 0)
        self._radii: dict[str, float] = {}  # the last round's members' radii
        self._tracks: dict[str, _Track] = {}
        self._rng = np.random.default_rng(cfg.seed)
        self._tried: dict[frozenset[str], int] = {}
        self._pending: dict[frozenset[str], _Resolution] = {}

    # ---- the round -------------------------------------------------------------------------------
    def coordinate(self, members: Sequence[FleetMember], now_s: float,
                   free_mask: FreeMask | None = None) -> dict[str, Clearance]:
        """One coordination round (module docstring): a clearance for every member.

        ``free_mask(robot_id)`` gives that robot's free raster (True where its centre may be)
        and its grid; it is asked only when a robot must yield (None: nobody can yield).
        """
        t0 = time.perf_counter()
        by_id: dict[str, FleetMember] = {}
        for m in members:
            if m.robot_id in by_id:
                raise PlanningError(f"robot {m.robot_id} is a fleet member twice")
            by_id[m.robot_id] = m
        self._note_progress(by_id, now_s)
        self._sync_order(by_id)
        held: dict[str, tuple[str, ...]] = {}
        precedence_tried: set[str] = set()
        reorders_left = self.cfg.max_reorders
        while True:
            att = self._attempt(by_id, held, free_mask)
            precedence_tried |= att.dropped_precedence
            if att.infeasible is None:
                break
            rid = att.infeasible
            if reorders_left > 0:
                reorders_left -= 1
                self.stats.reorders += 1
                self._reprioritise(rid, att.blocking, by_id, free_mask, precedence_tried)
                continue
            held[rid] = att.blocking
        out = att.out
        self.stats.infeasible += len(held)
        self._detect_deadlocks(by_id, out, now_s)
        self.reservations = {rid: c.schedule_xy for rid, c in out.items()}
        self.reserved_at_s = now_s
        self._radii = {rid: m.radius_m for rid, m in by_id.items()}
        self.stats.rounds += 1
        self.stats.waits += sum(c.instruction == Instruction.WAIT for c in out.values())
        self.stats.yields += sum(c.instruction == Instruction.YIELD for c in out.values())
        self.stats.last_round_ms = (time.perf_counter() - t0) * 1e3
        return out

    def vet(self, members: Sequence[FleetMember], robot_ids: Sequence[str],
            now_s: float) -> dict[str, Clearance] | None:
        """Between rounds (module docstring): clearances for these members' new paths (reroutes
        around an obstacle), timed against the last round's schedules of the others, moved on
        to ``now_s``, and against the ones vetted before them (in the round's priority order).
        A path it can drive without waiting is a GO to its goal; one that must wait is a GO to
        its hold point (or a WAIT) with the robots it waits for, as a round would give the
        lowest priority. None when a round must decide: no schedules from the last
        two ``round_interval_s``, a robot in ``robot_ids`` (every robot known now) that the round did not
        schedule, a member parked, without a path or yielding, or a path no timing keeps clear."""
        dt = now_s - self.reserved_at_s
        if (not members or not 0.0 <= dt < 2.0 * self.round_interval_s
                or any(o not in self.reservations for o in robot_ids)):
            return None
        rerouted = {m.robot_id for m in members}
        for m in members:
            tr = self._tracks.get(m.robot_id)
            if m.parked or m.path_xy is None or tr is None or tr.precedence or tr.retreat_target is not None:
                return None
        table = ReservationTable(self.n_steps, capacity=len(self.reservations) + len(members))
        for oid, sched in self.reservations.items():
            if oid not in rerouted:
                table.add(oid, moved_on(sched, dt / self.cfg.step_s), self._radii[oid])
        rank = {rid: k for k, rid in enumerate(self.order)}
        out: dict[str, Clearance] = {}
        for m in sorted(members, key=lambda m: rank.get(m.robot_id, len(rank))):
            assert m.path_xy is not None, "checked above"
            prof = tune(working_path(m.xy, m.path_xy), m.radius_m, m.max_speed_mps,
                        self.cfg.step_s, table, self.cfg.separation_margin_m)
            if not prof.feasible:
                return None
            out[m.robot_id] = self._own(m, prof, table)
            table.add(m.robot_id, prof.xy, m.radius_m)
        for rid, c in out.items():  # until the next round re-plans them, on the round's time base
            self.reservations[rid] = moved_on(c.schedule_xy, -dt / self.cfg.step_s)
        self.stats.vetted += len(out)
        return out

    def retreat_target(self, robot_id: str) -> tuple[float, float] | None:
        """Where a yielding robot is headed (None: it is not yielding)."""
        tr = self._tracks.get(robot_id)
        return None if tr is None else tr.retreat_target

    def forget(self, robot_id: str) -> None:
        """The robot left: drop its place in the order, its memory and its reservation."""
        if robot_id in self.order:
            self.order.remove(robot_id)
        self._tracks.pop(robot_id, None)
        self.reservations.pop(robot_id, None)
        self._tried = {k: v for k, v in self._tried.items() if robot_id not in k}
        self._pending = {k: v for k, v in self._pending.items() if robot_id not in k}

    # ---- bookkeeping -------------------------------------------------------------------------------
    def _note_progress(self, by_id: dict[str, FleetMember], now_s: float) -> None:
        for rid, m in by_id.items():
            tr = self._tracks.get(rid)
            if tr is None:
                self._tracks[rid] = _Track(m.priority_key, m.xy, now_s)
            elif _dist(m.xy, tr.anchor_xy) >= PROGRESS_M:
                tr.anchor_xy = m.xy
                tr.anchor_t = now_s
        for key, res in list(self._pending.items()):
            if not all(r in self._tracks for r in key):
                del self._pending[key]
            elif all(self._tracks[r].anchor_t > res.at_s for r in key):
                self.stats.deadlocks_resolved += 1
                del self._pending[key]
                self._tried.pop(key, None)

    def _sync_order(self, by_id: dict[str, FleetMember]) -> None:
        """New moving robots (and robots with a new goal: a new key) join by priority key."""
        for rid in sorted(by_id, key=lambda r: (by_id[r].priority_key, r)):
            m = by_id[rid]
            tr = self._tracks[rid]
            if m.parked:
                tr.retreat_target, tr.precedence, tr.yields_to = None, False, ()
                continue
            if rid in self.order and tr.key == m.priority_key:
                continue
            if rid in self.order:
                self.order.remove(rid)
            tr.key = m.priority_key
            mine = (m.priority_key, rid)
            at = next((k for k, o in enumerate(self.order) if (self._tracks[o].key, o) > mine), len(self.order))
            self.order.insert(at, rid)

    def _reprioritise(self, rid: str, blocking: tuple[str, ...], by_id: dict[str, FleetMember],
                      free_mask: FreeMask | None, precedence_tried: set[str]) -> None:
        """An infeasible robot: yield precedence first (if it can yield at all), then the front."""
        tr = self._tracks[rid]
        movers = tuple(b for b in blocking if b in by_id and not by_id[b].parked)
        if free_mask is not None and movers and rid not in precedence_tried:
            precedence_tried.add(rid)
            tr.precedence, tr.yields_to = True, movers
            return
        tr.precedence, tr.retreat_target, tr.yields_to = False, None, ()
        self.order.remove(rid)
        self.order.insert(0, rid)

    # ---- one pass -------------------------------------------------------------------------------------
    def _attempt(self, by_id: dict[str, FleetMember], held: dict[str, tuple[str, ...]],
                 free_mask: FreeMask | None) -> _Attempt:
        H = self.n_steps
        att = _Attempt()
        table = ReservationTable(H, capacity=len(by_id))
        for rid, m in by_id.items():
            if m.parked:
                sched = stationary(m.xy, H)
                att.out[rid] = Clearance(rid, Instruction.PARKED, np.array([m.xy], dtype=float), False, (), sched)
                table.add(rid, sched, m.radius_m)
        moving = [rid for rid in self.order if rid in by_id and not by_id[rid].parked]
        for rid in moving:
            if rid in held:
                m = by_id[rid]
                sched = stationary(m.xy, H)
                att.out[rid] = Clearance(rid, Instruction.WAIT, np.array([m.xy], dtype=float), False,
                                         held[rid], sched)
                table.add(rid, sched, m.radius_m)
        for rid in moving:
            tr = self._tracks[rid]
            if rid in held or not tr.precedence:
                continue
            c = self._retreat(by_id[rid], tr, table, by_id, free_mask)
            if c is None:
                tr.precedence, tr.retreat_target = False, None
                att.dropped_precedence.add(rid)
                continue
            att.out[rid] = c
            table.add(rid, c.schedule_xy, by_id[rid].radius_m)
        for rid in moving:
            if rid in att.out:
                continue
            m = by_id[rid]
            c, blocking = self._plan(m, self._tracks[rid], table, by_id, free_mask)
            if c is None:
                att.infeasible, att.blocking = rid, blocking
                return att
            att.out[rid] = c
            table.add(rid, c.schedule_xy, m.radius_m)
        self._release(by_id, att.out)
        return att

    def _plan(self, m: FleetMember, tr: _Track, table: ReservationTable, by_id: dict[str, FleetMember],
              free_mask: FreeMask | None) -> tuple[Clearance | None, tuple[str, ...]]:
        """A robot in its place in the order: its retreat while it is on its way there, else its
        own path, else a retreat; (None, blockers) when nothing is feasible."""
        cfg = self.cfg
        if tr.retreat_target is not None and _dist(m.xy, tr.retreat_target) >= self.cfg.retreat_reached_m:
            c = self._retreat(m, tr, table, by_id, free_mask)
            if c is not None:
                return c, ()
            tr.retreat_target = None
        assert m.path_xy is not None
        path = working_path(m.xy, m.path_xy)
        prof = tune(path, m.radius_m, m.max_speed_mps, cfg.step_s, table, cfg.separation_margin_m)
        if prof.feasible:
            own = self._own(m, prof, table)
            if (prof.s_m[-1] <= 0.0 < prof.length_m and own.blocked_by and free_mask is not None
                    and all(b in by_id and by_id[b].parked for b in own.blocked_by)):
                # held for the whole horizon by parked robots only: waiting cannot help, but
                # stepping clear of them can (a robot left too close to a parked one)
                tr.yields_to = ()
                c = self._retreat(m, tr, table, by_id, free_mask, exact=True)
                if c is not None and c.instruction == Instruction.YIELD:
                    return c, ()
            tr.retreat_target, tr.yields_to = None, ()
            return own, ()
        blocking = blockers(path, m.radius_m, m.max_speed_mps, cfg.step_s, table, cfg.separation_margin_m,
                            include_standing=True)
        tr.yields_to = tuple(b for b in blocking if b in by_id and not by_id[b].parked)
        c = self._retreat(m, tr, table, by_id, free_mask)
        if c is None:
            tr.retreat_target = None
            return None, blocking
        return c, ()

    def _own(self, m: FleetMember, prof: SpeedProfile, table: ReservationTable) -> Clearance:
        """The clearance of a robot on its own path: GO to the goal, or to the hold point."""
        if not prof.waits:
            return Clearance(m.robot_id, Instruction.GO, prof.path_xy, True, (), prof.xy)
        cfg = self.cfg
        why = blockers(prof.path_xy, m.radius_m, m.max_speed_mps, cfg.step_s, table, cfg.separation_margin_m)
        hold = prof.hold_path()
        if len(hold) >= 2:
            return Clearance(m.robot_id, Instruction.GO, hold, False, why, prof.xy)
        return Clearance(m.robot_id, Instruction.WAIT, np.array([m.xy], dtype=float), False, why, prof.xy)

    def _avoid(self, m: FleetMember, tr: _Track, table: ReservationTable,
               by_id: dict[str, FleetMember], res_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The points a retreat must keep clear of, and how far: every reserved position, and
        the full paths of the robots yielded to (a retreat out of their window only would be
        swept over later)."""
        cfg = self.cfg
        extra = cfg.separation_margin_m + cfg.retreat_clearance_m
        pts = [table.xy.reshape(-1, 2)]
        lims = [np.repeat(m.radius_m + table.radius_m + extra, self.n_steps + 1)]
        for b in tr.yields_to:
            o = by_id.get(b)
            if o is None or o.path_xy is None:
                continue
            path = working_path(o.xy, o.path_xy)
            cum = arc_lengths(path)
            n = max(int(np.ceil(cum[-1] / res_m)), 1) + 1
            pts.append(points_at(path, cum, np.linspace(0.0, cum[-1], n)))
            lims.append(np.full(n, m.radius_m + o.radius_m + extra))
        return np.concatenate(pts), np.concatenate(lims)

    def _retreat(self, m: FleetMember, tr: _Track, table: ReservationTable, by_id: dict[str, FleetMember],
                 free_mask: FreeMask | None, exact: bool = False) -> Clearance | None:
        """YIELD to a retreat point (WAIT once there, within ``fleet.retreat_reached_m`` unless ``exact``),
        or None when there is none in reach."""
        if free_mask is None:
            return None
        cfg = self.cfg
        free, grid = free_mask(m.robot_id)
        avoid, lims = self._avoid(m, tr, table, by_id, grid.resolution_m)
        ret = find_retreat(free, grid, m.xy, avoid, lims, m.max_speed_mps * cfg.horizon_s, tr.retreat_target)
        if ret is None:
            return None
        tr.retreat_target = ret.target_xy
        if _dist(m.xy, ret.target_xy) < (PROGRESS_M if exact else self.cfg.retreat_reached_m):
            stay = tune(np.array([m.xy], dtype=float), m.radius_m, m.max_speed_mps, cfg.step_s, table,
                        cfg.separation_margin_m)
            if stay.feasible:
                return Clearance(m.robot_id, Instruction.WAIT, stay.path_xy, False, tr.yields_to, stay.xy)
        prof = tune(ret.path_xy, m.radius_m, m.max_speed_mps, cfg.step_s, table, cfg.separation_margin_m)
        if not prof.feasible:
            return None
        hold = prof.hold_path()
        path = hold if len(hold) >= 2 else np.array([m.xy], dtype=float)
        return Clearance(m.robot_id, Instruction.YIELD, path, False, tr.yields_to, prof.xy)

    def _release(self, by_id: dict[str, FleetMember], out: dict[str, Clearance]) -> None:
        """Robots with yield precedence at their retreat: back to their own path when it is
        clear of every other schedule of the round."""
        cfg = self.cfg
        for rid, tr in self._tracks.items():
            if not tr.precedence or rid not in out or tr.retreat_target is None:
                continue
            m = by_id[rid]
            if _dist(m.xy, tr.retreat_target) >= self.cfg.retreat_reached_m or m.path_xy is None:
                continue
            table = ReservationTable(self.n_steps, capacity=len(out))
            for o, c in out.items():
                if o != rid:
                    table.add(o, c.schedule_xy, by_id[o].radius_m)
            prof = tune(working_path(m.xy, m.path_xy), m.radius_m, m.max_speed_mps, cfg.step_s, table,
                        cfg.separation_margin_m)
            if prof.feasible:
                tr.precedence, tr.retreat_target, tr.yields_to = False, None, ()
                out[rid] = self._own(m, prof, table)

    # ---- deadlocks ------------------------------------------------------------------------------------
    def _detect_deadlocks(self, by_id: dict[str, FleetMember], out: dict[str, Clearance], now_s: float) -> None:
        after = self.cfg.deadlock_after_s
        waiting = {rid for rid, c in out.items() if c.instruction != Instruction.PARKED and c.blocked_by
                   and (c.instruction == Instruction.WAIT or float(arc_lengths(c.path_xy)[-1]) < PROGRESS_M)}
        for rid, tr in self._tracks.items():
            if rid in by_id:
                if rid not in waiting:
                    tr.waiting_since = None
                elif tr.waiting_since is None:
                    tr.waiting_since = now_s
        # live: progressed lately, or driving now (a robot on its goal or parked is not)
        live = {rid for rid, c in out.items() if now_s - self._tracks[rid].anchor_t < after
                or rid not in waiting and c.instruction != Instruction.PARKED
                and float(arc_lengths(c.path_xy)[-1]) >= PROGRESS_M}
        changed = True
        while changed:  # a robot waiting on a live robot is live itself
            changed = False
            for rid in waiting - live:
                if any(b in live for b in out[rid].blocked_by):
                    live.add(rid)
                    changed = True
        done: set[str] = set()
        for rid in [r for r in self.order if r in waiting and r not in live]:
            tr = self._tracks[rid]
            assert tr.waiting_since is not None
            if now_s - max(tr.waiting_since, tr.anchor_t) < after or rid in done:
                continue
            blk = [b for b in out[rid].blocked_by if b in self.order and b in by_id and not by_id[b].parked]
            if not blk:
                continue  # waits on parked robots only: nobody to re-prioritise
            involved = frozenset([rid, *blk])
            done |= involved
            self.stats.deadlocks_detected += 1
            tries = self._tried.get(involved, 0)
            self._tried[involved] = tries + 1
            if tries == 0:
                self.order.remove(rid)
                first = min(self.order.index(b) for b in blk)
                self.order.insert(first, rid)
            else:
                places = sorted(self.order.index(r) for r in involved)
                shuffled = [sorted(involved)[k] for k in self._rng.permutation(len(involved))]
                for p, r in zip(places, shuffled):
                    self.order[p] = r
            self._pending[involved] = _Resolution(involved, now_s)
            for r in involved:
                self._tracks[r].waiting_since = now_s


__all__ = ["PROGRESS_M", "FleetCoordinator", "FreeMask"]
