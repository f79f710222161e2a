"""Per-robot navigation on the fuzzy map (pure, sans-IO).

Theory of operation. Each robot with a goal owns a ``CostField`` (its footprint, its own disc
cleared, other robots' discs lethal) and an ``IncrementalPlanner`` (D* Lite to its goal). The
service feeds ``Navigator`` three kinds of input and asks it what to publish:

- ``map_changed(region, S, U)``: the map's dirty rectangle with fresh S and U inside it; every
  cost field diffs it and hands only the changed points to its planner.
- ``set_pose``: moves the robot's start, its cleared disc and the other robots' lethal discs.
- ``set_goal``: a new planner.

``due(now)`` replans (a cheap D* Lite repair) the robots whose costs changed, at most once per
``replan_min_interval_s``, and returns a ``PathMsg`` only when the robot should change course:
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
from dataclasses import dataclass

import numpy as np

from ccd_server.planning.costmap import CostField, raster_position
from wsn_common.config import ScenarioConfig
from wsn_common.discs import dilate_disc, disc_offsets
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid
from wsn_common.gridsearch import IncrementalPlanner, NoPath, Plan, path_cost, rc_to_xy, xy_to_rc
from wsn_common.protocol import Goal, NoPathDetail, PathMsg, PlanReason, Pose
from wsn_common.regions import DirtyRegion

NO_PATH_COST = -1.0  # the cost field of a no_path message (JSON has no infinity)


@dataclass
class RobotTrack:
    robot_id: str
    radius_m: float
    pose: Pose | None = None
    goal_xy: tuple[float, float] | None = None
    cost: CostField | None = None
    planner: IncrementalPlanner | None = None
    plan: Plan | NoPath | None = None
    plan_path: np.ndarray | None = None  # raster path of the plan last published
    corridor: np.ndarray | None = None   # bool raster: points near that path
    plan_id: int = 0
    dirty: bool = False
    touched_corridor: bool = False
    new_goal: bool = False
    last_plan_t: float = -1e18
    last_sent_t: float = -1e18
    last_msg: PathMsg | None = None
    last_heard_t: float = -1e18  # CCD time of its last pose or goal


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

    # ---- inputs ---------------------------------------------------------------------------------
    def track(self, robot_id: str) -> RobotTrack:
        if robot_id not in self.robots:
            self.robots[robot_id] = RobotTrack(robot_id, self.cfg.robot.radius_m)
        return self.robots[robot_id]

    def set_goal(self, robot_id: str, goal: Goal, now: float | None = None) -> None:
        """A new goal: fresh cost field and planner. Raises PlanningError for a goal off the map
        or a ``radius_m`` above ``ccd.max_robot_radius_m``; ``now`` (CCD time) is when the
        robot was last heard of."""
        cap = self.cfg.ccd.max_robot_radius_m
        if goal.radius_m is not None and goal.radius_m > cap:
            raise PlanningError(f"radius_m {goal.radius_m} exceeds the CCD's limit of {cap} m")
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
        if goal.radius_m is not None:
            tr.radius_m = goal.radius_m
        tr.goal_xy = (float(gx), float(gy))
        tr.cost = CostField(self.grid.shape, self.grid.resolution_m, self.cfg.planner, tr.radius_m)
        tr.cost.update(self.S, self.U, None)
        self._apply_overlays(tr)
        tr.planner = self._fresh_planner(tr)
        tr.plan = None
        tr.plan_path = None
        tr.corridor = None
        tr.dirty = tr.new_goal = True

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
        tr.plan = NoPath(NoPathDetail.OUTSIDE)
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
        if now is not None:
            tr.last_heard_t = now
        for other in self.robots.values():
            if other.cost is not None:
                self._apply_overlays(other)

    def expire(self, now: float) -> list[str]:
        """Forget the robots heard nothing from for ``ccd.robot_timeout_s``: they leave the
        other robots' plans (their discs stop being obstacles). Returns their ids."""
        limit = now - self.cfg.ccd.robot_timeout_s
        gone = [rid for rid, tr in self.robots.items() if tr.last_heard_t < limit]
        for rid in gone:
            del self.robots[rid]
        if gone:
            for other in self.robots.values():
                if other.cost is not None:
                    self._apply_overlays(other)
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
        others = [(o.pose, o.radius_m) for o in self.robots.values() if o is not tr and o.pose is not None]
        centers = [raster_position(self.grid, pose.x, pose.y) for pose, _ in others]
        self._feed(tr, cost.set_lethal_discs(np.asarray(centers, dtype=float).reshape(-1, 2),
                                             [radius for _, radius in others]))

    def _feed(self, tr: RobotTrack, changed: np.ndarray, *, near_path_matters: bool = True) -> None:
        if changed.size == 0 or tr.planner is None or tr.cost is None:
            return
        tr.planner.update(changed, tr.cost.weight, tr.cost.lethal)
        tr.dirty = True
        if near_path_matters and tr.corridor is not None and tr.corridor.reshape(-1)[changed].any():
            tr.touched_corridor = True

    def map_changed(self, region: DirtyRegion, S_region: np.ndarray, U_region: np.ndarray) -> None:
        if region.is_empty:
            return
        sl = region.slices
        self.S[sl] = S_region
        self.U[sl] = U_region
        for tr in self.robots.values():
            if tr.cost is not None:
                self._feed(tr, tr.cost.update(self.S, self.U, region))

    def robot_discs(self) -> np.ndarray:
        """(m, 3) ``(x, y, radius)`` of every robot with a known pose (for the echo filter)."""
        rows = [(t.pose.x, t.pose.y, t.radius_m) for t in self.robots.values() if t.pose is not None]
        return np.asarray(rows, dtype=float).reshape(-1, 3)

    def _really_blocked(self, tr: RobotTrack, path: np.ndarray) -> bool:
        """Hysteresis for keeping a plan: a lethal point of the current path blocks it only if
        the robot's footprint shrunk by one raster point there still meets S below
        ``safe_threshold - block_hysteresis`` (outside its own body), or another robot."""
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
        return bool(np.any((s < pc.safe_threshold - pc.block_hysteresis) & ~body))

    # ---- outputs --------------------------------------------------------------------------------
    def _message(self, tr: RobotTrack, reason: PlanReason, now: float, map_version: int) -> PathMsg:
        tr.plan_id = max(tr.plan_id + 1, int(time.time() * 1000))
        plan = tr.plan
        if isinstance(plan, Plan):
            wps = [tuple(map(float, p)) for p in rc_to_xy(self.grid, plan.waypoints_rc)]
            if tr.pose is not None and wps:
                wps[0] = (float(tr.pose.x), float(tr.pose.y))
            if tr.goal_xy is not None and wps:
                wps[-1] = tr.goal_xy
            msg = PathMsg(plan_id=tr.plan_id, map_version=map_version, waypoints=wps,
                          cost=float(plan.cost), reason=reason, stamp=now, ccd_epoch=self.ccd_epoch)
        else:
            detail = plan.reason if isinstance(plan, NoPath) else NoPathDetail.NO_PLAN
            msg = PathMsg(plan_id=tr.plan_id, map_version=map_version, waypoints=[], cost=NO_PATH_COST,
                          reason=PlanReason.NO_PATH, stamp=now, detail=detail, ccd_epoch=self.ccd_epoch)
        tr.last_msg = msg
        tr.last_sent_t = now
        return msg

    def due(self, now: float, map_version: int) -> list[tuple[str, PathMsg]]:
        out = []
        pc = self.cfg.planner
        refresh_s = self.cfg.robot.stale_plan_s / 3.0
        for tr in self.robots.values():
            self._reexamine_no_path(tr, now)
            if (tr.planner is not None and tr.pose is not None and tr.dirty
                    and now - tr.last_plan_t >= pc.replan_min_interval_s):
                msg = self._replan(tr, now, map_version)
                if msg is not None:
                    out.append((tr.robot_id, msg))
                    continue
            if tr.last_msg is not None and now - tr.last_sent_t >= refresh_s:
                m = tr.last_msg.model_copy(update={"stamp": now, "reason": PlanReason.REFRESH})
                tr.last_sent_t = now
                out.append((tr.robot_id, m))
        return out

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
        touched, tr.touched_corridor = tr.touched_corridor, False
        reason: PlanReason | None = None
        if tr.new_goal:
            reason = PlanReason.NEW_GOAL
        elif isinstance(new, NoPath):
            if isinstance(tr.plan, Plan) and not self._really_blocked(tr, _remaining(old_path, start)):
                reason = None  # a flicker (e.g. at the goal's edge): keep driving the current plan
            elif not (isinstance(tr.plan, NoPath) and tr.plan.reason == new.reason):
                reason = PlanReason.NO_PATH
        elif not isinstance(tr.plan, Plan):
            reason = PlanReason.MAP_CHANGED
        else:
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
            elif new.cost < old_cost * (1.0 - self.cfg.planner.cheaper_fraction):
                reason = PlanReason.MAP_CHANGED if touched else PlanReason.CHEAPER_PATH
        tr.new_goal = False
        if reason is None:
            return None
        tr.plan = new
        if isinstance(new, Plan):
            tr.plan_path = new.path_rc
            mask = np.zeros(self.grid.shape, dtype=bool)
            mask[new.path_rc[:, 0], new.path_rc[:, 1]] = True
            tr.corridor = dilate_disc(mask, self.corridor_pts + tr.radius_m / self.grid.resolution_m)
        else:
            tr.plan_path = None
            tr.corridor = None
        return self._message(tr, reason, now, map_version)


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
