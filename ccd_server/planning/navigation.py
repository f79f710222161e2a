"""Per-robot navigation on the fuzzy map (pure, sans-IO).

Theory of operation. Each robot with a goal owns a ``CostField`` (its footprint, its own disc
cleared, other robots' discs lethal) and an ``IncrementalPlanner`` (D* Lite to its goal). The
service feeds ``Navigator`` three kinds of input and asks it what to publish:

- ``map_changed(region, S, U)``: the map's dirty rectangle with fresh S and U inside it; every
  cost field diffs it and hands only the changed points to its planner.
- ``set_pose``: moves the robot's start, its cleared disc and the other robots' lethal discs.
- ``set_goal``: a new planner.

``due(now)`` replans (a cheap D* Lite repair) the robots whose costs changed: at once when what
is left of the plan now crosses a lethal point after a change on its corridor, and for a new
goal (one pass later when the pass reroutes a robot); otherwise at most once per
``replan_min_interval_s`` and at most ``max_bounded_replans_per_pass`` robots a pass, the
longest waiting first (the robot's own footprint moving is no reason at all while it has a
plan). It returns a ``PathMsg`` only when the robot should change course:
what is left of the current plan crosses a lethal point now, or the repaired path is cheaper
than it by more than ``cfg.planner.cheaper_fraction`` (``map_changed`` when the change touched
the current path's corridor, ``cheaper_path`` when it happened elsewhere); for a new goal
(``new_goal``); and as a periodic keep-alive of the same plan (``refresh``). A robot with no way
to its goal gets an empty ``no_path`` plan. Sensor noise therefore does not make the plan
flicker. A ``no_path`` is re-examined on every change of the robot's costs and, with a fresh
search, at least every ``robot.stale_plan_s``: it never outlives the blockage. Reasons are
:class:`~wsn_common.protocol.PlanReason` members, no-path details
:class:`~wsn_common.protocol.NoPathDetail` members.

Trust. Every plan carries the CCD's epoch (``ccd_epoch``); plan ids increase within it. A goal
declaring a radius above ``ccd.max_robot_radius_m`` is refused (one fake robot must not make
every goal lethal), ``pose_refusal`` says which poses the service must not take (outside the
area, stamped too far ahead or older than the robot timeout), and ``expire`` drops the robots
heard nothing from for ``ccd.robot_timeout_s``, so a robot that announced itself once does not
block the others for ever.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ccd_server.planning.costmap import CostField, raster_position
from ccd_server.planning.footprint_layer import FootprintLayer
from ccd_server.planning.traffic import HOLD, PLAN, YIELD, Traffic, remaining_polyline
from wsn_common.config import ScenarioConfig
from wsn_common.discs import dilate_disc, disc_offsets
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid
from wsn_common.gridsearch import IncrementalPlanner, NoPath, Plan, path_cost, polyline_supercover, rc_to_xy, xy_to_rc
from wsn_common.protocol import (FleetRobot, Goal, NoPathDetail, PathMsg, PlanReason, Pose, RobotDescription,
                                 RobotPhase)
from wsn_common.regions import DirtyRegion
from wsn_common.robot_motion import JUMP_SPEED_FACTOR, Motion, next_motion

NO_PATH_COST = -1.0  # the cost field of a no_path message (JSON has no infinity)


@dataclass(frozen=True)
class Corridor:
    """The raster points within ``reach_pts`` of a plan's raster path, held as a mask over the
    path's bounding box (grown by the reach): a full-raster dilation per new plan cost 6 ms on
    a 500 x 500 warehouse raster, and 20 robots make dozens of plans a second."""

    box: DirtyRegion
    mask: np.ndarray  # bool, the box's shape

    @classmethod
    def around(cls, path_rc: np.ndarray, reach_pts: float, shape: tuple[int, int]) -> "Corridor":
        m = int(np.ceil(reach_pts)) + 1
        box = DirtyRegion(int(path_rc[:, 0].min()) - m, int(path_rc[:, 0].max()) + m + 1,
                          int(path_rc[:, 1].min()) - m, int(path_rc[:, 1].max()) + m + 1).expanded(0, shape)
        mask = np.zeros((box.row1 - box.row0, box.col1 - box.col0), dtype=bool)
        mask[path_rc[:, 0] - box.row0, path_rc[:, 1] - box.col0] = True
        return cls(box, dilate_disc(mask, reach_pts))

    def touches(self, flat: np.ndarray, cols: int) -> bool:
        """Whether any of these flat raster indices lies in the corridor."""
        r, c = np.divmod(np.asarray(flat, dtype=np.int64), cols)
        b = self.box
        inside = (r >= b.row0) & (r < b.row1) & (c >= b.col0) & (c < b.col1)
        return bool(inside.any() and self.mask[r[inside] - b.row0, c[inside] - b.col0].any())


@dataclass
class RobotTrack:
    robot_id: str
    radius_m: float
    pose: Pose | None = None
    goal_xy: tuple[float, float] | None = None
    cost: CostField | None = None
    planner: IncrementalPlanner | None = None
    plan: Plan | NoPath | None = None
    plan_path: np.ndarray | None = None  # raster path of the plan last published (its cost)
    drive_path: np.ndarray | None = None  # the raster points its waypoints' segments cross (its way)
    corridor: "Corridor | None" = None   # the points near its way
    plan_id: int = 0
    dirty: bool = False
    touched_corridor: bool = False
    new_goal: bool = False
    last_plan_t: float = -1e18
    last_sent_t: float = -1e18
    last_msg: PathMsg | None = None
    last_heard_t: float = -1e18  # CCD time of its last pose or goal
    max_speed_mps: float | None = None  # declared on join (None: robot.max_speed_mps)
    goal_t: float = 0.0  # CCD time of its goal: the fleet's priority (first come, first served)
    phase: RobotPhase = RobotPhase.JOINED
    blocked_by: tuple[str, ...] = ()
    sent_kind: str | None = None  # what it was last sent: traffic.PLAN, HOLD or YIELD
    sent_path: np.ndarray | None = None  # the waypoints of the last hold or yield sent
    waiting_since: float | None = None  # CCD time it began to wait on other robots
    avoid: dict[str, float] = field(default_factory=dict)  # robots it routes around, until CCD time
    new_plan_t: float = -1e18  # CCD time of its last new plan (not a refresh)
    off_plan_at: tuple | None = None  # (way, x, y) of the last off_plan answer, and the answer
    off_plan_was: bool = False
    motion: Motion | None = None  # its newest pose and velocity, for the echo filter

    @property
    def parked(self) -> bool:
        """No goal, or arrived: an obstacle in the other robots' maps. A robot on ``no_path``
        keeps its goal and is a stationary member of the fleet's schedule instead: were it an
        obstacle, two robots whose goals are each other's places would hold each other on
        ``goal_lethal`` for ever."""
        return self.phase in (RobotPhase.JOINED, RobotPhase.ARRIVED)


@dataclass
class PassWork:
    """What one ``due()`` did and how long it took (wall clock, ms): the robots searched per
    group (a group after one that sent a plan is not searched: 0) and the fleet's dispatch."""

    reroutes: int = 0
    reroutes_deferred: int = 0  # hit robots left for the next pass (planner.max_reroutes_per_pass)
    new_goals: int = 0
    repairs: int = 0
    replan_ms: float = 0.0
    fleet_ms: float = 0.0


class Navigator:
    def __init__(self, cfg: ScenarioConfig, grid: Grid, ccd_epoch: str | None = None) -> None:
        """``ccd_epoch``: the CCD start's id that every plan carries (None: no id, tests)."""
        self.cfg = cfg
        self.grid = grid
        self.ccd_epoch = ccd_epoch
        self.S = np.zeros(grid.shape)  # unknown map: nothing is safe
        self.U = np.ones(grid.shape)
        self.robots: dict[str, RobotTrack] = {}
        self.corridor_pts = cfg.planner.corridor_m / grid.resolution_m
        self.no_path_rechecks = 0  # periodic fresh searches of no_path robots (_reexamine_no_path)
        self.last_pass = PassWork()  # what the last due() did, for the service's slow-pass log
        self.traffic = Traffic(cfg, grid)
        self._layers: dict[float, FootprintLayer] = {}  # the map's part of the cost fields, by robot radius

    # ---- inputs ---------------------------------------------------------------------------------
    def track(self, robot_id: str) -> RobotTrack:
        if robot_id not in self.robots:
            self.robots[robot_id] = RobotTrack(robot_id, self.cfg.robot.radius_m)
        return self.robots[robot_id]

    def set_goal(self, robot_id: str, goal: Goal, now: float | None = None) -> None:
        """A new goal: fresh cost field and planner. Raises PlanningError for a goal off the map
        or a ``radius_m`` above ``ccd.max_robot_radius_m``; ``now`` (CCD time) is when the
        robot was last heard of."""
        self._check_radius(goal.radius_m)
        tr = self.track(robot_id)
        if now is not None:
            tr.last_heard_t = now
        if goal.cell is not None:
            if not 1 <= goal.cell <= self.grid.n_cells:
                raise PlanningError(f"goal cell {goal.cell} is not in 1..{self.grid.n_cells}")
            gx, gy = self.grid.cell_center(goal.cell)
        else:
            if goal.x is None or goal.y is None or not self.grid.contains(goal.x, goal.y):
                raise PlanningError(f"goal ({goal.x}, {goal.y}) is outside the area")
            gx, gy = goal.x, goal.y
        if (tr.planner is not None and tr.goal_xy == (float(gx), float(gy))
                and goal.radius_m in (None, tr.radius_m)):
            # the robot re-sent the goal it has (goal_resend_s: no plan yet, or its plan went
            # stale because a busy CCD's keep-alives came late): the search it has answers it, a
            # no_path is re-examined anyway. Planning afresh on every re-send let 20 robots'
            # re-sends keep a busy CCD from ever finishing a pass. The robot still hears back
            # at once: its current message goes out again at the next pass.
            tr.last_sent_t = -1e18
            return
        if goal.radius_m is not None:
            tr.radius_m = goal.radius_m
        tr.goal_xy = (float(gx), float(gy))
        tr.goal_t = time.time() if now is None else now
        tr.phase = RobotPhase.MOVING
        self._plan_afresh(tr)
        tr.plan = None
        tr.plan_path = tr.drive_path = None
        tr.corridor = None
        tr.dirty = tr.new_goal = True
        self._others_changed(tr)

    def _plan_afresh(self, tr: RobotTrack) -> None:
        """A cost field for the robot's footprint on the current map, and a new search to its goal."""
        tr.cost = CostField(self.grid.shape, self.grid.resolution_m, self.cfg.planner, tr.radius_m)
        tr.cost.update(self.S, self.U, None)
        self._apply_overlays(tr)
        tr.planner = self._fresh_planner(tr)

    def _check_radius(self, radius_m: float | None) -> None:
        cap = self.cfg.ccd.max_robot_radius_m
        if radius_m is not None and radius_m > cap:
            raise PlanningError(f"radius_m {radius_m} exceeds the CCD's limit of {cap} m")

    # ---- the robot lifecycle (docs/PROTOCOL.md §7) ----------------------------------------------
    def join(self, robot_id: str, desc: RobotDescription, now: float) -> None:
        """A robot describes itself: its footprint (capped by ``ccd.max_robot_radius_m``:
        PlanningError) and speed. A robot with a goal keeps it, planned for the new footprint."""
        self._check_radius(desc.radius_m)
        tr = self.track(robot_id)
        tr.last_heard_t = now
        tr.max_speed_mps = desc.max_speed_mps
        if desc.radius_m != tr.radius_m:
            tr.radius_m = desc.radius_m
            if tr.goal_xy is not None and tr.cost is not None:
                self._plan_afresh(tr)
                tr.dirty = True
            self._others_changed(tr)

    def leave(self, robot_id: str) -> bool:
        """The robot left (its message, its token gone, or silence): it leaves every plan."""
        if self.robots.pop(robot_id, None) is None:
            return False
        self.traffic.forget(robot_id)
        self._others_changed(None)
        return True

    def cancel(self, robot_id: str, now: float, map_version: int) -> PathMsg | None:
        """Drop the robot's goal: it stays known, parked, and is told to stop (``cancelled``)."""
        tr = self.robots.get(robot_id)
        if tr is None:
            return None
        tr.last_heard_t = now
        tr.goal_xy = tr.planner = tr.cost = tr.plan = None
        tr.plan_path = tr.drive_path = tr.corridor = None
        tr.blocked_by = ()
        self._set_phase(tr, RobotPhase.JOINED)
        return self._issue(tr, now, PLAN, map_version=map_version, waypoints=[], cost=NO_PATH_COST,
                           reason=PlanReason.CANCELLED, detail="goal cancelled")

    def fleet(self) -> list[FleetRobot]:
        """Every robot as the CCD knows it (``ccd/fleet``, ``ccd/status``)."""
        out = []
        for rid in sorted(self.robots):
            tr = self.robots[rid]
            out.append(FleetRobot(
                id=rid, radius_m=tr.radius_m, phase=tr.phase,
                x=None if tr.pose is None else tr.pose.x, y=None if tr.pose is None else tr.pose.y,
                goal=tr.goal_xy, max_speed_mps=tr.max_speed_mps,
                plan_id=tr.plan_id if tr.last_msg is not None else None, blocked_by=list(tr.blocked_by)))
        return out

    def _set_phase(self, tr: RobotTrack, phase: RobotPhase) -> None:
        was = tr.parked
        tr.phase = phase
        if tr.parked != was:
            self._others_changed(tr)

    def _check_arrival(self, tr: RobotTrack) -> bool:
        """A robot at its goal is parked: an obstacle for the others until its next goal. True
        when it arrived just now."""
        if tr.pose is None or tr.goal_xy is None or tr.parked:
            return False
        if np.hypot(tr.pose.x - tr.goal_xy[0], tr.pose.y - tr.goal_xy[1]) <= self.cfg.robot.waypoint_tolerance_m:
            tr.blocked_by = ()
            self._set_phase(tr, RobotPhase.ARRIVED)
            return True
        return False

    def off_plan(self, tr: RobotTrack) -> bool:
        """Whether the robot stands farther than half its radius (at least two raster points)
        from its way (``drive_path``): it left it (a retreat), and the straight line back to it
        may cross an obstacle."""
        if tr.pose is None or tr.drive_path is None or len(tr.drive_path) == 0:
            return False
        at = tr.off_plan_at  # asked up to three times a pose; the way itself, not its id (reused)
        if at is None or at[0] is not tr.drive_path or at[1:] != (tr.pose.x, tr.pose.y):
            r, c = self.grid.point_index(tr.pose.x, tr.pose.y)
            d2 = ((tr.drive_path[:, 0] - r) ** 2 + (tr.drive_path[:, 1] - c) ** 2).min()
            lim_pts = max(0.5 * tr.radius_m, 2 * self.grid.resolution_m) / self.grid.resolution_m
            tr.off_plan_at = (tr.drive_path, tr.pose.x, tr.pose.y)
            tr.off_plan_was = bool(d2 > lim_pts * lim_pts)
        return tr.off_plan_was

    def avoid_robots(self, tr: RobotTrack, robot_ids: list[str], now: float) -> None:
        """Deadlock resolution (``traffic``): ``tr`` routes around these robots, which hold it
        and do not move, for ``fleet.deadlock_after_s``; they become obstacles in its map."""
        until = now + self.cfg.fleet.deadlock_after_s
        new = [rid for rid in robot_ids if rid not in tr.avoid]
        for rid in robot_ids:
            tr.avoid[rid] = until
        if new:
            self._apply_overlays(tr)

    def _expire_avoid(self, tr: RobotTrack, now: float) -> None:
        gone = [rid for rid, until in tr.avoid.items() if until < now or rid not in self.robots]
        for rid in gone:
            del tr.avoid[rid]
        if gone:
            self._apply_overlays(tr)

    def _others_changed(self, changed: RobotTrack | None) -> None:
        """A robot's footprint, parking or presence changed: the others' overlays follow."""
        for other in self.robots.values():
            if other is not changed and other.cost is not None:
                self._apply_overlays(other)

    def _fresh_planner(self, tr: RobotTrack) -> IncrementalPlanner:
        """A new D* Lite search to ``tr``'s goal over its current cost field."""
        assert tr.cost is not None and tr.goal_xy is not None, "only a robot with a goal plans"
        return IncrementalPlanner(tr.cost.weight, tr.cost.lethal, xy_to_rc(self.grid, *tr.goal_xy),
                                  resolution_m=self.grid.resolution_m,
                                  cost_tolerance=self.cfg.planner.waypoint_cost_tolerance)

    def refuse_goal(self, robot_id: str, why: str, now: float, map_version: int) -> PathMsg:
        """Answer an impossible goal with an empty ``no_path`` plan (the robot must stop)."""
        tr = self.track(robot_id)
        tr.planner = tr.cost = None
        tr.goal_xy = None
        tr.plan = NoPath(NoPathDetail.OUTSIDE)
        self._set_phase(tr, RobotPhase.JOINED)
        msg = self._message(tr, PlanReason.NO_PATH, now, map_version)
        msg.detail = why
        return msg

    def pose_refusal(self, pose: Pose, now: float) -> str | None:
        """Why a pose must not be taken (``"outside"``, ``"bad_stamp"``, ``"stale_stamp"``),
        or None. ``now`` is the CCD's clock."""
        if not self.grid.contains(pose.x, pose.y):
            return "outside"
        if pose.stamp > now + self.cfg.ccd.future_stamp_tolerance_s:
            return "bad_stamp"
        if pose.stamp < now - self.cfg.ccd.robot_timeout_s:
            return "stale_stamp"
        return None

    def set_pose(self, robot_id: str, pose: Pose, now: float | None = None) -> None:
        tr = self.track(robot_id)
        tr.pose = pose
        speed = tr.max_speed_mps if tr.max_speed_mps is not None else self.cfg.robot.max_speed_mps
        tr.motion = next_motion(tr.motion, pose.x, pose.y, pose.stamp,
                                max_gap_s=self.cfg.ccd.robot_disc_horizon_s,
                                max_speed_mps=JUMP_SPEED_FACTOR * speed)
        if now is not None:
            tr.last_heard_t = now
        self._apply_overlays(tr)
        # the others' maps hold this robot only when it is parked (or fleet coordination is
        # off, or they route around it): else its moving pose changes nothing of theirs
        seen = tr.parked or not self.cfg.fleet.enabled
        for other in self.robots.values():
            if other is not tr and other.cost is not None and (seen or robot_id in other.avoid):
                self._apply_overlays(other)

    def expire(self, now: float) -> list[str]:
        """Forget the robots heard nothing from for ``ccd.robot_timeout_s``: they leave the
        other robots' plans (their discs stop being obstacles). Returns their ids."""
        limit = now - self.cfg.ccd.robot_timeout_s
        gone = [rid for rid, tr in self.robots.items() if tr.last_heard_t < limit]
        for rid in gone:
            del self.robots[rid]
            self.traffic.forget(rid)
        if gone:
            self._others_changed(None)
        return gone

    def credit_stall(self, stall_s: float) -> None:
        """The CCD itself was not running for ``stall_s`` (paused, starved): it heard nothing
        then because it listened to nothing, so that time does not count as the robots'
        silence. Without this a CCD resumed after ``ccd.robot_timeout_s`` forgets every robot
        at its first tick, before their queued poses arrive, and its echo filter with them."""
        if stall_s > 0:
            for tr in self.robots.values():
                tr.last_heard_t += stall_s

    def _apply_overlays(self, tr: RobotTrack) -> None:
        cost = tr.cost
        if cost is None:
            return
        if tr.pose is not None:
            # the robot's own footprint moves along its path by design: not a reason to replan
            rc = raster_position(self.grid, tr.pose.x, tr.pose.y)
            self._feed(tr, cost.set_cleared_disc(rc, tr.radius_m), near_path_matters=False)
            body = tr.radius_m + self.cfg.planner.own_body_margin_m
            self._feed(tr, cost.set_own_body(rc, body, self.S), near_path_matters=False)
        # with fleet coordination, a robot on its way is in the others' schedules, not their
        # maps (else two robots could never swap places); a parked one is an obstacle
        coordinated = self.cfg.fleet.enabled
        others = [(o.pose, o.radius_m) for o in self.robots.values()
                  if o is not tr and o.pose is not None
                  and (o.parked or not coordinated or o.robot_id in tr.avoid)]
        centers = [raster_position(self.grid, pose.x, pose.y) for pose, _ in others]
        # the fleet's schedules keep fleet.separation_margin_m (and one raster point, rounding)
        # more than the radii: a path around a parked robot must too, or it is held for ever
        pad = self.cfg.fleet.separation_margin_m + self.grid.resolution_m if coordinated else 0.0
        self._feed(tr, cost.set_lethal_discs(np.asarray(centers, dtype=float).reshape(-1, 2),
                                             [radius + pad for _, radius in others]))

    def _feed(self, tr: RobotTrack, changed: np.ndarray, *, near_path_matters: bool = True) -> None:
        """Hand changed costs to the robot's search. Its own footprint moving (``near_path_matters``
        False) marks it for a replan only while it has no plan or has left it (a retreat): a plan
        is not worse because the robot drove along it, and 20 robots replanning on every pose
        cost the CCD a core."""
        if changed.size == 0 or tr.planner is None or tr.cost is None:
            return
        tr.planner.update(changed, tr.cost.weight, tr.cost.lethal)
        if near_path_matters or not isinstance(tr.plan, Plan) or self.off_plan(tr):
            tr.dirty = True
        if near_path_matters and tr.corridor is not None and tr.corridor.touches(changed, self.grid.shape[1]):
            tr.touched_corridor = True

    def map_changed(self, region: DirtyRegion, S_region: np.ndarray, U_region: np.ndarray) -> None:
        if region.is_empty:
            return
        sl = region.slices
        # a dirty region says where readings came and went, not where S or U changed: sonars
        # that read the same range again add and remove the same bits (a warehouse's rack-face
        # sonars, every round, all over the floor). Only the points that changed reach the
        # robots' cost fields (a full-raster refresh per robot per change is what 20 robots on
        # 500 x 500 cannot afford).
        same = _same_values(self.S[sl], S_region) & _same_values(self.U[sl], U_region)
        if same.all():
            return
        rows = np.flatnonzero(~same.all(axis=1))
        cols = np.flatnonzero(~same.all(axis=0))
        self.S[sl] = S_region
        self.U[sl] = U_region
        self._fields_changed(DirtyRegion(region.row0 + int(rows[0]), region.row0 + int(rows[-1]) + 1,
                                         region.col0 + int(cols[0]), region.col0 + int(cols[-1]) + 1))

    def map_changed_at(self, flat: np.ndarray, S: np.ndarray, U: np.ndarray) -> None:
        """``map_changed`` for a change known point by point: ``flat`` are row-major raster
        indices, ``S`` and ``U`` the sets there (a map that knows which points its updates
        wrote need not derive, nor this compare, the sets of their whole bounding rectangle)."""
        flat = np.asarray(flat, dtype=np.int64).reshape(-1)
        if flat.size == 0:
            return
        s_all, u_all = self.S.reshape(-1), self.U.reshape(-1)  # views: both are C-contiguous
        s_old, u_old = s_all[flat], u_all[flat]
        same = _same_values(s_old, S) & _same_values(u_old, U)
        if same.all():
            return
        moved = flat[~same]
        s_all[moved] = S[~same]
        u_all[moved] = U[~same]
        r, c = np.divmod(moved, self.grid.shape[1])
        self._fields_changed(DirtyRegion(int(r.min()), int(r.max()) + 1, int(c.min()), int(c.max()) + 1))

    def _fields_changed(self, region: DirtyRegion) -> None:
        """S or U changed inside ``region`` (``self.S`` and ``self.U`` hold the new map)."""
        # the map's part of the cost fields once per robot radius (footprint_layer), then each
        # robot's own field takes the points that changed there
        fields: dict[float, list[tuple[RobotTrack, CostField]]] = {}
        for tr in self.robots.values():
            if tr.cost is not None:
                fields.setdefault(tr.cost.robot_radius_m, []).append((tr, tr.cost))
        for radius in [r for r in self._layers if r not in fields]:
            del self._layers[radius]  # no robot of that size left
        for radius, tracks in fields.items():
            layer = self._layers.get(radius)
            if layer is None:  # new: filled from the map as it is now; its robots update on their own this once
                layer = self._layers[radius] = FootprintLayer(self.grid.shape, self.grid.resolution_m,
                                                              self.cfg.planner, radius)
                layer.update(self.S, self.U, None)
                for tr, cost in tracks:
                    self._feed(tr, cost.update(self.S, self.U, region))
                continue
            changed = layer.update(self.S, self.U, region)
            for tr, cost in tracks:
                self._feed(tr, cost.follow(layer.base, layer.weight, changed, self.S, region))

    def robot_discs(self) -> np.ndarray:
        """(m, 6) ``(x, y, radius, vx, vy, pose_stamp)`` of every robot with a known pose, for
        the echo filter, which carries each disc to its readings' times (a velocity above twice
        the robot's speed is a jump, not motion: zero)."""
        rows = [(t.pose.x, t.pose.y, t.radius_m, t.motion.vx_mps, t.motion.vy_mps, t.motion.stamp)
                for t in self.robots.values() if t.pose is not None and t.motion is not None]
        return np.asarray(rows, dtype=float).reshape(-1, 6)

    def _really_blocked(self, tr: RobotTrack, path: np.ndarray) -> bool:
        """Hysteresis for keeping a plan: a lethal point of the current path blocks it only if
        the robot's footprint shrunk by one raster point there still meets S below
        ``safe_threshold - block_hysteresis`` (outside its own body and, with fleet
        coordination, outside the other moving robots' bodies: ``_under_movers``), or another
        robot that is an obstacle in its map (parked, or routed around)."""
        cost = tr.cost
        assert cost is not None, "only a robot with a goal has a plan to keep"
        lethal_pts = path[cost.lethal[path[:, 0], path[:, 1]]]
        if lethal_pts.size == 0:
            return False
        if cost.others_mask[lethal_pts[:, 0], lethal_pts[:, 1]].any():
            return True
        offs = disc_offsets(max(tr.radius_m / self.grid.resolution_m - 1.0, 0.0))
        pts = (lethal_pts[:, None, :] + offs[None, :, :]).reshape(-1, 2)
        rows, cols = self.grid.shape
        inside = (pts[:, 0] >= 0) & (pts[:, 0] < rows) & (pts[:, 1] >= 0) & (pts[:, 1] < cols)
        if not inside.all():
            return True
        s = self.S[pts[:, 0], pts[:, 1]]
        body = cost.body_mask[pts[:, 0], pts[:, 1]]
        pc = self.cfg.planner
        bad = (s < pc.safe_threshold - pc.block_hysteresis) & ~body
        if bad.any() and self.cfg.fleet.enabled:
            bad[bad] = ~self._under_movers(tr, pts[bad])
        return bool(bad.any())

    def _under_movers(self, tr: RobotTrack, pts_rc: np.ndarray) -> np.ndarray:
        """Which raster points lie under another moving robot's body (its radius plus
        ``planner.own_body_margin_m``). The sensors cannot see under a robot, so the map is dark
        there; with fleet coordination that robot is in this one's schedule, not its map, and its
        darkness is no obstacle on this one's way (else every robot whose way passes where
        another one drives was rerouted in every pass: ten searches a pass in the warehouse)."""
        under = np.zeros(len(pts_rc), dtype=bool)
        x, y = self.grid.point_xy(pts_rc[:, 0], pts_rc[:, 1])
        margin = self.cfg.planner.own_body_margin_m
        for o in self.robots.values():
            if o is not tr and o.pose is not None and not o.parked:
                under |= np.hypot(x - o.pose.x, y - o.pose.y) <= o.radius_m + margin
        return under

    # ---- outputs --------------------------------------------------------------------------------
    def _issue(self, tr: RobotTrack, now: float, kind: str, sent_path: np.ndarray | None = None,
               **fields) -> PathMsg:
        """A new plan message for ``tr`` (a new ``plan_id``), recorded as what it was last sent
        (``kind``: traffic.PLAN, HOLD or YIELD) for the keep-alives and the fleet layer."""
        tr.plan_id = max(tr.plan_id + 1, int(time.time() * 1000))
        msg = PathMsg(plan_id=tr.plan_id, stamp=now, ccd_epoch=self.ccd_epoch, **fields)
        tr.last_msg, tr.last_sent_t, tr.new_plan_t = msg, now, now
        tr.sent_kind, tr.sent_path = kind, sent_path
        return msg

    def _message(self, tr: RobotTrack, reason: PlanReason, now: float, map_version: int) -> PathMsg:
        plan = tr.plan
        if isinstance(plan, Plan):
            pts = rc_to_xy(self.grid, plan.waypoints_rc)
            if tr.goal_xy is not None and len(pts):
                pts[-1] = tr.goal_xy
            if tr.pose is not None and len(pts):
                # what is left of it from where the robot is now (it may have driven on since
                # the plan was made, e.g. while the fleet held it)
                pts = remaining_polyline(pts, (float(tr.pose.x), float(tr.pose.y)))
            wps = [(float(x), float(y)) for x, y in pts]
            return self._issue(tr, now, PLAN, map_version=map_version, waypoints=wps, cost=float(plan.cost),
                               reason=reason)
        detail = plan.reason if isinstance(plan, NoPath) else NoPathDetail.NO_PLAN
        return self._issue(tr, now, PLAN, map_version=map_version, waypoints=[], cost=NO_PATH_COST,
                           reason=PlanReason.NO_PATH, detail=detail)

    def plan_message(self, tr: RobotTrack, reason: PlanReason, now: float, map_version: int) -> PathMsg:
        """A message of the robot's own plan (``traffic``: released from a hold)."""
        return self._message(tr, reason, now, map_version)

    def hold_message(self, tr: RobotTrack, path_xy: np.ndarray, reason: PlanReason, detail: str,
                     now: float, map_version: int) -> PathMsg:
        """A plan that ends short of the goal (``final`` False): a hold or a retreat point."""
        pts = np.asarray(path_xy, dtype=float).reshape(-1, 2)
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0
        return self._issue(tr, now, YIELD if reason == PlanReason.YIELD else HOLD, pts, map_version=map_version,
                           waypoints=[(float(x), float(y)) for x, y in pts], cost=length, reason=reason,
                           detail=detail, final=False)

    def due(self, now: float, map_version: int) -> list[tuple[str, PathMsg]]:
        pc = self.cfg.planner
        refresh_s = self.cfg.robot.stale_plan_s / 3.0
        fresh: dict[str, PathMsg] = {}
        hits: list[tuple[float, RobotTrack]] = []  # (metres to the obstacle, track)
        new_goals: list[RobotTrack] = []
        bounded: list[RobotTrack] = []
        for tr in self.robots.values():
            self._expire_avoid(tr, now)
            self._reexamine_no_path(tr, now)
            if tr.planner is None or tr.pose is None or not tr.dirty:
                continue
            # the rate bound waits for nothing on the current path: an obstacle on it is
            # replanned around in the pass that brought it
            ahead_m = self._path_hit(tr)
            if ahead_m is not None:
                hits.append((ahead_m, tr))
            elif tr.new_goal:
                new_goals.append(tr)
            elif now - tr.last_plan_t >= pc.replan_min_interval_s:
                bounded.append(tr)
        bounded.sort(key=lambda t: t.last_plan_t)  # the longest waiting first; the rest next pass
        # the nearest obstacle first: a robot searched after eight others got its way 70 ms late;
        # with a cap, the rest stay marked (dirty, corridor touched) and go in the passes after
        hits.sort(key=lambda h: h[0])
        cap = pc.max_reroutes_per_pass or len(hits)
        hit = [tr for _, tr in hits[:cap]]
        # each group only in a pass the groups before it sent nothing in: a reroute goes out
        # first, a new goal's whole search (~20 ms on the warehouse's 500 x 500 raster) waits a
        # pass behind it, and the bounded repairs wait behind both
        work = PassWork(reroutes_deferred=len(hits) - len(hit))
        sent_by = ""  # the group whose searches made the fresh plans
        t0 = time.perf_counter()
        for name, group in (("reroutes", hit), ("new_goals", new_goals),
                            ("repairs", bounded[:pc.max_bounded_replans_per_pass])):
            if fresh:
                break
            sent_by = name
            setattr(work, name, len(group))
            for tr in group:
                msg = self._replan(tr, now, map_version)
                if msg is not None:
                    fresh[tr.robot_id] = msg
        settled: dict[str, PathMsg] = {}
        for tr in self.robots.values():
            if self._check_arrival(tr) and tr.sent_kind != PLAN and isinstance(tr.plan, Plan):
                # it stopped at a hold or retreat point within the tolerance of its goal: the
                # fleet no longer dispatches a parked robot, so its own plan (final, the last
                # few cm) goes now, or its client would wait at the hold for ever (a warehouse
                # robot did, 108 s); not through the fleet, which would hold it again
                settled[tr.robot_id] = self._message(tr, PlanReason.MAP_CHANGED, now, map_version)
        t1 = time.perf_counter()
        work.replan_ms = (t1 - t0) * 1e3
        if self.cfg.fleet.enabled:
            fresh = self.traffic.dispatch(self, fresh, now, map_version,
                                          reroute=bool(fresh) and sent_by == "reroutes")
            work.fleet_ms = (time.perf_counter() - t1) * 1e3
        fresh.update(settled)
        self.last_pass = work
        out = list(fresh.items())
        for tr in self.robots.values():
            if tr.robot_id in fresh:
                continue
            if tr.last_msg is not None and now - tr.last_sent_t >= refresh_s:
                m = tr.last_msg.model_copy(update={"stamp": now, "reason": PlanReason.REFRESH})
                tr.last_sent_t = now
                out.append((tr.robot_id, m))
        return out

    def _path_hit(self, tr: RobotTrack) -> float | None:
        """A change touched the corridor of the robot's plan and what is left of its way (the
        points its waypoints' segments cross, not the raster path they were cut from) now
        crosses a lethal point (an obstacle on it): replan at once, not at the rate bound. A
        change beside the plan (the darkness a moving robot leaves behind it, a shelf's echo)
        can only make another path cheaper, which the next bounded replan finds. Returns how
        far ahead the first lethal point of the way is (metres along its raster points; 0 when
        the way is unknown), None when the plan is not hit."""
        if not tr.touched_corridor:
            return None
        if tr.drive_path is None or tr.cost is None or tr.pose is None:
            return 0.0
        rest = _remaining(tr.drive_path, xy_to_rc(self.grid, tr.pose.x, tr.pose.y))
        on_way = tr.cost.lethal[rest[:, 0], rest[:, 1]]
        if not on_way.any():
            return None
        # with the hysteresis a kept plan has (_really_blocked): the segments hug the lethal
        # zone beside racks, and its edge flickering with the noise put ten robots a pass
        # into a search that kept their plans
        if not self._really_blocked(tr, rest):
            return None
        return float(np.argmax(on_way)) * self.grid.resolution_m

    def _reexamine_no_path(self, tr: RobotTrack, now: float) -> None:
        """``no_path`` is never sticky: besides every change of its costs (which marks it
        dirty), a robot on ``no_path`` is searched again from scratch at least every
        ``robot.stale_plan_s``, so neither a missed change nor a repair's state can hold it."""
        if (isinstance(tr.plan, NoPath) and tr.planner is not None and tr.cost is not None
                and now - tr.last_plan_t >= self.cfg.robot.stale_plan_s):
            tr.planner = self._fresh_planner(tr)
            tr.dirty = True
            self.no_path_rechecks += 1

    def _replan(self, tr: RobotTrack, now: float, map_version: int) -> PathMsg | None:
        cost, planner, pose = tr.cost, tr.planner, tr.pose
        assert cost is not None and planner is not None and pose is not None, "due() checks these"
        start = xy_to_rc(self.grid, pose.x, pose.y)
        new = planner.plan(start)
        tr.last_plan_t = now
        tr.dirty = False
        old_path = tr.plan_path
        way = _remaining(tr.drive_path, start)  # what the robot drives from here on
        touched, tr.touched_corridor = tr.touched_corridor, False
        reason: PlanReason | None = None
        if tr.new_goal:
            reason = PlanReason.NEW_GOAL
        elif isinstance(new, NoPath):
            if isinstance(tr.plan, Plan) and not self._really_blocked(tr, way):
                reason = None  # a flicker (e.g. at the goal's edge): keep driving the current plan
            elif not (isinstance(tr.plan, NoPath) and tr.plan.reason == new.reason):
                reason = PlanReason.NO_PATH
        elif not isinstance(tr.plan, Plan):
            reason = PlanReason.MAP_CHANGED
        elif self._really_blocked(tr, way):
            reason = PlanReason.MAP_CHANGED  # an obstacle on its way
        else:
            # the plan's cost is its raster path's (what the new one is priced by: the
            # segments' points are 4-connected and would overprice it)
            remaining = _remaining(old_path, start)
            old_cost = path_cost(remaining, cost.weight, cost.lethal, self.grid.resolution_m)
            if not np.isfinite(old_cost) and not self._really_blocked(tr, remaining):
                # only a flicker at the edge of the lethal zone (the optimal path hugs it):
                # price the old path as if those points were free
                lethal = cost.lethal.copy()
                lethal[remaining[:, 0], remaining[:, 1]] = False
                old_cost = path_cost(remaining, cost.weight, lethal, self.grid.resolution_m)
            # keep the current plan while it is still passable and not clearly worse
            if not np.isfinite(old_cost):
                reason = PlanReason.MAP_CHANGED
            elif (new.cost < old_cost * (1.0 - self.cfg.planner.cheaper_fraction)
                  and (touched or now - tr.new_plan_t >= self.cfg.planner.cheaper_min_interval_s)):
                reason = PlanReason.MAP_CHANGED if touched else PlanReason.CHEAPER_PATH
        if reason is None and isinstance(new, Plan) and self.off_plan(tr):
            reason = PlanReason.MAP_CHANGED  # e.g. back from a retreat: the old plan is behind a wall
        tr.new_goal = False
        if reason is None:
            return None
        tr.plan = new
        self._set_phase(tr, RobotPhase.NO_PATH if isinstance(new, NoPath) else RobotPhase.MOVING)
        if isinstance(new, Plan):
            tr.plan_path = new.path_rc
            tr.drive_path = polyline_supercover(new.waypoints_rc)
            tr.corridor = Corridor.around(tr.drive_path, self.corridor_pts + tr.radius_m / self.grid.resolution_m,
                                          self.grid.shape)
        else:
            tr.plan_path = tr.drive_path = None
            tr.corridor = None
        return self._message(tr, reason, now, map_version)


def _same_values(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Elementwise: equal, or both unknown (NaN)."""
    return (old == new) | (np.isnan(old) & np.isnan(new))


def _remaining(path: np.ndarray | None, start_rc: tuple[int, int]) -> np.ndarray:
    """The part of a raster path from its point nearest ``start_rc`` on, with the start prepended."""
    if path is None or len(path) == 0:
        return np.asarray([start_rc])
    d = np.abs(path - np.asarray(start_rc)).max(axis=1)
    k = int(np.argmin(d))
    rest = path[k:]
    if tuple(rest[0]) != tuple(start_rc):
        rest = np.vstack([np.asarray([start_rc]), rest])
    return rest
