"""Fleet traffic on top of the per-robot plans (pure): what each robot is told to drive now.

``Navigator`` plans every robot alone on the map (D* Lite), where a robot on its way is not an
obstacle for the others: otherwise two robots could never swap places, and a robot about to
leave a goal would make it ``goal_lethal``. ``ccd_server.fleet.FleetCoordinator`` turns those
paths into a schedule without conflicts (priorities, space-time reservations, yielding,
deadlock resolution; docs/FLEET.md). This module is the glue between the two:

- every ``fleet.round_interval_s`` (default ``fleet.step_s``; and whenever a robot's own plan changed) it builds the coordinator's
  members from the tracks (a robot's remaining path, or none for a parked or stuck robot) and
  takes the clearances back; a pass whose new plans are reroutes around an obstacle sends them
  before the round when the last round's schedules let them drive on, or up to a hold point,
  clear of every other robot (``FleetCoordinator.vet``), and the round follows in the next pass;
- it turns a clearance into a message only when the robot must change what it drives: its own
  plan again (``map_changed``) once nothing holds it, a hold point (``wait``) or a retreat
  (``yield``) with ``final`` False; a hold point is re-sent when it moves back (at once) or
  forward by ``fleet.hold_advance_m`` (so plans do not come every tick);
- every plan it sends passes the **separation guard** (``ccd_server.fleet.guard_path``): no plan
  sent brings a robot, within its first ``fleet.guard_lookahead_m``, closer to another robot's
  current disc than the sum of their radii plus ``fleet.guard_margin_m``. A plan that would is
  cut before that point and sent as a hold (``wait``, ``final`` False).

A robot that waits on robots that do not move (stuck on ``no_path``, or holding themselves)
for ``fleet.deadlock_after_s`` asks ``Navigator`` to route around them
(``RobotTrack.avoid``): they become obstacles in its own map only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ccd_server.fleet import Clearance, FleetCoordinator, FleetMember, Instruction, guard_path
from wsn_common.config import ScenarioConfig
from wsn_common.geometry import Grid
from wsn_common.gridsearch import Plan, rc_to_xy
from wsn_common.protocol import PathMsg, PlanReason, RobotPhase

if TYPE_CHECKING:  # navigation imports this module: the types only, no cycle at run time
    from ccd_server.planning.navigation import Navigator, RobotTrack

PLAN, HOLD, YIELD = "plan", "hold", "yield"  # what a robot was last sent (RobotTrack.sent_kind)


def remaining_polyline(points_xy: np.ndarray, xy: tuple[float, float]) -> np.ndarray:
    """What is left of a polyline for a robot at ``xy``: ``xy``, then the vertices after the
    segment nearest to it (a robot is always near its plan: it drives along it)."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    p = np.asarray(xy, dtype=float)
    if len(pts) < 2:
        return np.vstack([p, pts]) if len(pts) else p.reshape(1, 2)
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    d = np.hypot(*(a + ab * t[:, None] - p).T)
    k = int(np.argmin(d))
    return np.vstack([p, pts[k + 1:]])


class Traffic:
    """The fleet layer of one ``Navigator`` (see the module docstring)."""

    def __init__(self, cfg: ScenarioConfig, grid: Grid) -> None:
        self.cfg = cfg
        self.grid = grid
        self.coordinator = FleetCoordinator(cfg.fleet)
        self.last_round_t = -1e18
        self._round_owed = False  # a reroute went out between rounds: the next pass runs one
        self.clearances: dict[str, Clearance] = {}
        self.guard_cuts = 0  # plans the separation guard cut short
        self.holds_sent = 0
        self.yields_sent = 0

    def forget(self, robot_id: str) -> None:
        self.coordinator.forget(robot_id)
        self.clearances.pop(robot_id, None)

    def _member(self, nav: Navigator, tr: RobotTrack) -> FleetMember:
        """A robot with a pose as the coordinator sees it: where it is and what is left of its
        own plan (none when parked, stuck, or off its plan: then it is marked for a repair)."""
        assert tr.pose is not None, "only a robot with a pose is a fleet member"
        xy = (float(tr.pose.x), float(tr.pose.y))
        path = None
        if nav.off_plan(tr):
            tr.dirty = True  # replanned from where it stands at the next repair
        elif not tr.parked and isinstance(tr.plan, Plan) and tr.goal_xy is not None:
            pts = rc_to_xy(self.grid, tr.plan.waypoints_rc)
            pts[-1] = tr.goal_xy
            path = remaining_polyline(pts, xy)
        return FleetMember(robot_id=tr.robot_id, xy=xy, radius_m=tr.radius_m,
                           max_speed_mps=tr.max_speed_mps or self.cfg.robot.max_speed_mps,
                           path_xy=path, priority_key=tr.goal_t)

    def _members(self, nav: Navigator) -> list[FleetMember]:
        return [self._member(nav, tr) for tr in nav.robots.values() if tr.pose is not None]

    def _vetted(self, nav: Navigator, fresh: dict[str, PathMsg], now: float,
                map_version: int) -> dict[str, PathMsg] | None:
        """A pass whose new plans are reroutes: let them go between rounds when the last round's
        schedules allow it (``FleetCoordinator.vet``), each as its plan or, when it must wait
        for another robot, as a hold short of that; the next pass runs the round. None: the
        round decides now."""
        members = [self._member(nav, nav.robots[rid]) for rid in fresh]  # searched from their poses
        cs = self.coordinator.vet(members, [t.robot_id for t in nav.robots.values() if t.pose is not None], now)
        if cs is None:
            return None
        out: dict[str, PathMsg] = {}
        for rid, c in cs.items():
            tr = nav.robots[rid]
            self.clearances[rid] = c
            if self._take(nav, tr, c, now):
                out[rid] = fresh[rid]
            else:  # vet never yields: a hold short of another robot's way
                out[rid] = nav.hold_message(tr, c.path_xy, PlanReason.WAIT, _waiting_for(c), now, map_version)
        return out

    def _take(self, nav: Navigator, tr: RobotTrack, c: Clearance, now: float) -> bool:
        """The track follows its clearance (who holds it, its phase, how long it has waited);
        True when the clearance lets it drive its own plan to the goal."""
        self._note_waiting(nav, tr, c, now)
        if c.instruction == Instruction.GO and c.final:
            tr.blocked_by = ()
            tr.phase = RobotPhase.MOVING
            return True
        tr.blocked_by = tuple(c.blocked_by)
        tr.phase = {Instruction.YIELD: RobotPhase.YIELDING, Instruction.WAIT: RobotPhase.WAITING}.get(
            c.instruction, RobotPhase.MOVING)
        return False

    def dispatch(self, nav: Navigator, fresh: dict[str, PathMsg], now: float,
                 map_version: int, *, reroute: bool = False) -> dict[str, PathMsg]:
        """The messages to send this tick: ``fresh`` (the robots' own new plans) as the fleet
        allows them, plus holds, yields and releases; every one guarded. ``reroute``: ``fresh``
        is robots' ways around an obstacle; they may go before the round (``_vetted``)."""
        if not fresh and not self._round_owed and now - self.last_round_t < self.coordinator.round_interval_s:
            return fresh
        vetted = self._vetted(nav, fresh, now, map_version) if reroute and fresh else None
        if vetted is not None:
            self._round_owed = True  # the round re-plans them in their places, next pass
            return {rid: self._guarded(nav, rid, msg, now, map_version) for rid, msg in vetted.items()}
        self._round_owed = False
        self.last_round_t = now
        members = self._members(nav)

        def free_mask(robot_id: str) -> tuple[np.ndarray, Grid]:
            tr = nav.robots[robot_id]
            assert tr.cost is not None and tr.pose is not None, "only a robot with a plan yields"
            # not ~lethal: that clears the robot's own footprint, walls within it included
            free = tr.cost.map_free.copy()
            free[self.grid.point_index(tr.pose.x, tr.pose.y)] = True  # the search starts here
            return free, self.grid

        self.clearances = self.coordinator.coordinate(members, now, free_mask)
        out = dict(fresh)
        for rid, c in self.clearances.items():
            tr = nav.robots[rid]
            if tr.parked or not isinstance(tr.plan, Plan) or tr.phase == RobotPhase.NO_PATH:
                tr.blocked_by = ()
                continue
            if self._take(nav, tr, c, now):
                if rid not in out and tr.sent_kind != PLAN:
                    out[rid] = nav.plan_message(tr, PlanReason.MAP_CHANGED, now, map_version)
                continue
            kind = YIELD if c.instruction == Instruction.YIELD else HOLD
            if rid in out or kind != tr.sent_kind or self._hold_moved(tr, c.path_xy):
                reason = PlanReason.YIELD if kind == YIELD else PlanReason.WAIT
                out[rid] = nav.hold_message(tr, c.path_xy, reason, _waiting_for(c), now, map_version)
        for rid, msg in list(out.items()):
            out[rid] = self._guarded(nav, rid, msg, now, map_version)
        return out

    def _hold_moved(self, tr: RobotTrack, path_xy: np.ndarray) -> bool:
        """Whether a new hold point must be sent: it moved back (the robot would drive too
        far: at once), or forward by at least ``fleet.hold_advance_m``."""
        if tr.sent_path is None or tr.pose is None or len(path_xy) == 0:
            return True
        if tr.sent_kind == YIELD:  # retreat targets are kept steady: one that moved counts
            return bool(np.hypot(*(np.asarray(path_xy[-1]) - tr.sent_path[-1])) > 0.01)
        if len(path_xy) == 1 and len(tr.sent_path) == 1:
            return False  # "stay where you are" again: the robot is already stopping
        new_end, old_end = np.asarray(path_xy[-1], dtype=float), np.asarray(tr.sent_path[-1], dtype=float)
        here = np.asarray((tr.pose.x, tr.pose.y))
        # back by more than one schedule step (the reservations' resolution; their margin,
        # fleet.separation_margin_m, covers a hold one step too far)
        step_m = (tr.max_speed_mps or self.cfg.robot.max_speed_mps) * self.cfg.fleet.step_s
        if np.hypot(*(new_end - here)) < np.hypot(*(old_end - here)) - step_m:
            return True
        return bool(np.hypot(*(new_end - old_end)) >= self.cfg.fleet.hold_advance_m)

    def _note_waiting(self, nav: Navigator, tr: RobotTrack, c: Clearance, now: float) -> None:
        """Route around robots that hold this one for ``fleet.deadlock_after_s`` without
        moving themselves (``Navigator.avoid_robots``)."""
        if c.instruction == Instruction.GO and c.final or not c.blocked_by:
            tr.waiting_since = None
            return
        if tr.waiting_since is None:
            tr.waiting_since = now
            return
        if now - tr.waiting_since < self.cfg.fleet.deadlock_after_s:
            return
        stuck = [b for b in c.blocked_by if b in nav.robots and (
            nav.robots[b].parked or nav.robots[b].phase in (RobotPhase.NO_PATH, RobotPhase.WAITING))]
        if stuck:
            nav.avoid_robots(tr, stuck, now)
        tr.waiting_since = now

    def _guarded(self, nav: Navigator, rid: str, msg: PathMsg, now: float, map_version: int) -> PathMsg:
        tr = nav.robots[rid]
        if tr.pose is None or len(msg.waypoints) < 2:
            return msg
        here = (float(tr.pose.x), float(tr.pose.y))
        others = [((float(o.pose.x), float(o.pose.y)), o.radius_m) for o in nav.robots.values()
                  if o is not tr and o.pose is not None]
        path = np.asarray(msg.waypoints, dtype=float)
        path[0] = here
        fc = self.cfg.fleet
        cut = guard_path(here, path, tr.radius_m, others, fc.guard_margin_m, fc.guard_lookahead_m)
        if len(cut) == 1 and any(np.hypot(here[0] - o[0], here[1] - o[1]) < tr.radius_m + r + fc.guard_margin_m
                                 for o, r in others):
            # already within the margin of a robot (lag): it may move on as long as it never
            # touches one; else the guard and the schedule would hold both robots for ever
            cut = guard_path(here, path, tr.radius_m, others, 0.0, fc.guard_lookahead_m)
        if len(cut) == len(path) and np.allclose(cut[-1], path[-1]):
            return msg
        self.guard_cuts += 1
        tr.phase = RobotPhase.WAITING
        return nav.hold_message(tr, cut, PlanReason.WAIT, "separation guard: another robot is too close",
                                now, map_version)


def _waiting_for(c: Clearance) -> str:
    who = ", ".join(c.blocked_by) if c.blocked_by else "other robots"
    return f"yielding to {who}" if c.instruction == Instruction.YIELD else f"waiting for {who}"


__all__ = ["Traffic", "remaining_polyline"]
