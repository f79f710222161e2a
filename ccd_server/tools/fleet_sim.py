"""In-process fleet simulator: the CCD's ``Navigator`` and N simulated robots in simulated time.

Pure (no Zenoh, no asyncio, no I/O, no sleeping): one loop of fixed steps ``dt_s`` of
simulated time, so a minute of ten robots runs in seconds and the same call gives the same run
(plan ids are the only wall-clock input, and they only need to increase).

**Simplification: the map is the ground truth.** No sensors, no fuzzy map: S is 1 on free
raster points and 0 inside obstacles, U the opposite (``wsn_common.shapes.rasterize_shapes``).
When an obstacle appears or goes, the changed rectangle is handed to
``Navigator.map_changed`` at once. This measures **coordination** (who waits, who yields, how
close robots come, whether they all arrive), not mapping: a real CCD sees an obstacle a
sensor window later and never this sharply.

Each step at simulated time ``t``:

1. obstacles due by ``t`` appear (or go); a map change goes to ``map_changed``;
2. every robot's pose goes to ``set_pose`` (stamped ``t``);
3. ``due(t)`` gives the plans, which go to the robots' ``PlanFollower`` (``final`` included:
   the end of a ``wait`` / ``yield`` plan is a hold, not an arrival);
4. each follower's command drives its robot (``robot_client.kinematics.step``: speed and
   acceleration limits) for ``dt_s``.

Robots are bodies without physics: two robots that overlap pass through each other, and the
overlap is counted (once per contact episode, a pair touching again after it came apart is a new
one). The run ends at ``duration_s`` or when every robot has arrived.

**Obstacle rule.** An obstacle never appears on a robot, nor so close to one that it could not
stop: one due while some robot's disc, grown by :func:`appear_clearance_m` (the braking distance
at full speed, one step of reaction and ``APPEAR_MARGIN_M``), overlaps it appears at the first
later step at which none does (its ``appear_s`` is when it becomes due;
``appear_when_robot_in_cell``: the step a robot first stands in that cell). Otherwise a robot
driving at an obstacle that appears a few centimetres ahead of it hits it whatever any planner
does, and the run would measure the simulator, not the planner. ``random_instance`` in addition keeps its random obstacles clear of every
start and goal, so they never close a robot's own end points.

**Measurements** (``FleetRun``): per robot, whether it is at its goal at the end, when it got
there, the distance driven, the ``wait`` and ``yield`` plans it took, the time it stood still
before arriving, the plans it took, and its clearance from the obstacles (nearest obstacle
raster point minus its radius; a *contact* is a point within ``radius - resolution``, one raster
spacing of slack since the planner tests raster points and the robot drives between them). For
the fleet: the smallest ``distance - r_i - r_j`` of any pair over the run (negative: an
overlap), taken over each step with the robots moving straight from one pose to the next so
that a crossing between two samples is not missed; the overlap episodes; the makespan; the
summed distance; and wall times: every map change (``map_changed`` plus the ``due()`` of the
same step, the replanning one change costs) and every step's navigator calls (the poses and
``due()`` apart).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ccd_server.planning.costmap import CostField, raster_position
from ccd_server.planning.navigation import Navigator
from robot_client.follower import FollowerStatus, PlanFollower
from robot_client.kinematics import RobotState, braking_distance, step
from wsn_common.config import ObstacleConfig, RectShape, RobotConfig, ScenarioConfig
from wsn_common.discs import dilate_disc, disc_offsets
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.gridsearch import Plan, astar, xy_to_rc
from wsn_common.protocol import Goal, PlanReason, Pose, RobotDescription
from wsn_common.regions import DirtyRegion
from wsn_common.shapes import rasterize_shapes

APPEAR_MARGIN_M = 0.05  # beyond the braking distance and one step (appear_clearance_m)
STOPPED_SPEED_MPS = 0.01   # slower than this counts as standing still
SIM_EPOCH = "fleet-sim"    # the simulated CCD's epoch (plans carry it)

XY = tuple[float, float]


# ---- the results -------------------------------------------------------------------------------------
@dataclass
class RobotRecord:
    """One robot's run."""

    robot_id: str
    start: XY
    goal: XY
    radius_m: float
    arrived: bool = False               # at its goal (follower ``arrived``) when the run ended
    time_to_goal_s: float | None = None  # when it last arrived (None: not at its goal at the end)
    distance_m: float = 0.0
    wait_plans: int = 0                 # ``wait`` plans taken (holds)
    yield_plans: int = 0                # ``yield`` plans taken (retreats)
    stopped_s: float = 0.0              # time standing still while not arrived
    plans_received: int = 0             # plan messages that replaced the current plan
    messages_received: int = 0          # every plan message, keep-alives included
    no_path_plans: int = 0              # ``no_path`` plans taken
    obstacle_contacts: int = 0          # episodes of an obstacle point within radius - resolution of it
    min_obstacle_clearance_m: float = float("inf")  # nearest obstacle raster point minus radius
    final_distance_to_goal_m: float = float("nan")


@dataclass(frozen=True)
class MapChange:
    """One change of the ground truth and what the navigator spent on it (wall seconds)."""

    t_s: float
    obstacle_ids: tuple[str, ...]
    points: int             # raster points of the changed rectangle
    map_changed_s: float    # ``Navigator.map_changed``
    due_s: float            # the ``due()`` of the same step (the repairs)

    @property
    def replan_s(self) -> float:
        return self.map_changed_s + self.due_s


@dataclass
class FleetRun:
    """A whole run (module docstring)."""

    coordinated: bool
    seed: int
    dt_s: float
    robots: list[RobotRecord]
    sim_time_s: float = 0.0
    steps: int = 0
    min_separation_m: float = float("inf")  # min over the run and pairs of distance - r_i - r_j
    collisions: int = 0                     # robot-robot contact episodes
    map_changes: list[MapChange] = field(default_factory=list)
    step_pose_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # wall s per step: map + poses
    step_due_s: np.ndarray = field(default_factory=lambda: np.zeros(0))   # wall s per step: due()
    wall_s: float = 0.0
    positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))  # (steps + 1, n, 2)

    @property
    def all_arrived(self) -> bool:
        return all(r.arrived for r in self.robots)

    @property
    def makespan_s(self) -> float | None:
        """When the last robot arrived; None unless all did."""
        if not self.all_arrived:
            return None
        return max(r.time_to_goal_s or 0.0 for r in self.robots)

    @property
    def sum_path_m(self) -> float:
        return float(sum(r.distance_m for r in self.robots))

    @property
    def step_nav_s(self) -> np.ndarray:
        """Navigator wall seconds per step (map change, poses and ``due()``)."""
        return self.step_pose_s + self.step_due_s

    @property
    def replan_s(self) -> list[float]:
        """Wall seconds per map change (``map_changed`` + the ``due()`` after it)."""
        return [c.replan_s for c in self.map_changes]


@dataclass(frozen=True)
class FleetInstance:
    """Where the robots start and go, and the obstacles that appear on the way."""

    starts: list[XY]
    goals: list[XY]
    obstacles: list[ObstacleConfig]


# ---- obstacles over time -----------------------------------------------------------------------------
@dataclass
class _Timed:
    cfg: ObstacleConfig
    mask: np.ndarray            # its raster (bool)
    box: DirtyRegion            # bounding box of the mask
    due_s: float | None         # when it is due to appear (None: waiting for a cell trigger)
    active: bool = False
    gone: bool = False


class _Obstacles:
    """The ground truth over time: obstacles present from the start, timed ones, and the rule
    that an obstacle never appears on a robot (module docstring)."""

    def __init__(self, grid: Grid, obstacles: Sequence[ObstacleConfig], clearance_m: float) -> None:
        self.grid = grid
        self.clearance_m = clearance_m
        self.items: list[_Timed] = []
        for ob in obstacles:
            mask = rasterize_shapes(grid, [ob.shape]).astype(bool)
            pts = np.argwhere(mask)
            box = (DirtyRegion(int(pts[:, 0].min()), int(pts[:, 0].max()) + 1,
                               int(pts[:, 1].min()), int(pts[:, 1].max()) + 1)
                   if len(pts) else DirtyRegion.none())
            due = None if ob.appear_when_robot_in_cell is not None else (ob.appear_s or 0.0)
            item = _Timed(ob, mask, box, due)
            if due == 0.0 and not _gone_at(ob, 0.0):
                item.active = True  # present from the start: the robots are placed around it
            self.items.append(item)

    def occupancy(self) -> np.ndarray:
        occ = np.zeros(self.grid.shape, dtype=bool)
        for it in self.items:
            if it.active:
                occ |= it.mask
        return occ

    def advance(self, t: float, centers: np.ndarray, radii: np.ndarray) -> list[str]:
        """Apply what is due by ``t`` for robots at ``centers`` (n, 2); returns the ids changed."""
        changed = []
        for it in self.items:
            if it.gone:
                continue
            if it.active:
                if _gone_at(it.cfg, t):
                    it.active, it.gone = False, True
                    changed.append(it.cfg.id)
                continue
            if it.due_s is None:
                cell = it.cfg.appear_when_robot_in_cell
                inside = [self.grid.contains(x, y) and int(self.grid.cell_at(x, y)) == cell for x, y in centers]
                if any(inside):
                    it.due_s = t
                else:
                    continue
            if _gone_at(it.cfg, t):  # it went before it could appear
                it.gone = True
                continue
            if t >= it.due_s and not self._covers_a_robot(it, centers, radii):
                it.active = True
                changed.append(it.cfg.id)
        return changed

    def _covers_a_robot(self, it: _Timed, centers: np.ndarray, radii: np.ndarray) -> bool:
        res = self.grid.resolution_m
        for (x, y), r in zip(centers, radii):
            reach = (r + self.clearance_m) / res
            row, col = raster_position(self.grid, float(x), float(y))
            if (row + reach < it.box.row0 or row - reach >= it.box.row1
                    or col + reach < it.box.col0 or col - reach >= it.box.col1):
                continue
            if _nearest_pts(it.mask, row, col, reach) <= reach:
                return True
        return False


def appear_clearance_m(robot: RobotConfig, dt_s: float) -> float:
    """How far from a robot's disc an obstacle may appear (the obstacle rule): the distance it
    needs to stop from full speed, plus one step of driving on before it reacts, plus
    ``APPEAR_MARGIN_M``."""
    return float(braking_distance(robot.max_speed_mps, robot.max_accel_mps2)) + robot.max_speed_mps * dt_s \
        + APPEAR_MARGIN_M


def _gone_at(ob: ObstacleConfig, t: float) -> bool:
    return ob.disappear_s is not None and t >= ob.disappear_s


@lru_cache(maxsize=16)
def _covering_offsets(radius_pts: float) -> np.ndarray:
    """Integer offsets that hold every point within ``radius_pts`` of any fractional position
    rounding to the origin (a rounded position is at most ~0.71 point off)."""
    return disc_offsets(radius_pts + 0.75)


def _nearest_pts(mask: np.ndarray, row: float, col: float, reach_pts: float) -> float:
    """Distance (raster points) from a raster position to the nearest True point of ``mask``
    within ``reach_pts``; ``inf`` when there is none that near."""
    pts = _covering_offsets(float(reach_pts)) + np.rint([row, col]).astype(np.int64)
    keep = (pts[:, 0] >= 0) & (pts[:, 0] < mask.shape[0]) & (pts[:, 1] >= 0) & (pts[:, 1] < mask.shape[1])
    pts = pts[keep]
    pts = pts[mask[pts[:, 0], pts[:, 1]]]
    if len(pts) == 0:
        return float("inf")
    return float(np.hypot(pts[:, 0] - row, pts[:, 1] - col).min())


def _changed_region(old: np.ndarray, new: np.ndarray) -> DirtyRegion:
    diff = np.argwhere(old != new)
    if diff.size == 0:
        return DirtyRegion.none()
    return DirtyRegion(int(diff[:, 0].min()), int(diff[:, 0].max()) + 1,
                       int(diff[:, 1].min()), int(diff[:, 1].max()) + 1)


def _sets(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth S and U: S = 1 free, 0 inside; U the opposite."""
    u = occ.astype(np.float64)
    return 1.0 - u, u


# ---- the simulation ----------------------------------------------------------------------------------
def run_config(cfg: ScenarioConfig, coordinated: bool, seed: int) -> ScenarioConfig:
    """``cfg`` with fleet coordination switched on or off and the fleet's seed set."""
    return cfg.model_copy(update={"fleet": cfg.fleet.model_copy(update={"enabled": coordinated, "seed": seed})})


def simulate_fleet(cfg: ScenarioConfig, starts: Sequence[XY], goals: Sequence[XY],
                   obstacles_appearing: Sequence[ObstacleConfig] = (), *, coordinated: bool, seed: int = 0,
                   duration_s: float = 60.0, dt_s: float = 0.05) -> FleetRun:
    """Run ``len(starts)`` robots (ids ``r0``, ``r1``, ...) from ``starts`` to ``goals``.

    The world is ``cfg.world.obstacles`` plus ``obstacles_appearing`` (each with its own times);
    the robots are ``cfg.robot`` discs (radius, speed, acceleration). ``coordinated``:
    ``cfg.fleet.enabled`` for this run (off: each robot is planned alone, the others as discs);
    ``seed`` is the fleet's ``seed`` (its random re-prioritisation). Raises ``ConfigError`` for
    mismatched starts and goals, ids clashing with the config's obstacles or a bad time step.
    """
    if len(starts) != len(goals) or not starts:
        raise ConfigError(f"need as many goals as starts (and at least one), got {len(starts)} and {len(goals)}")
    if not (dt_s > 0 and duration_s > 0):
        raise ConfigError(f"dt_s and duration_s must be > 0, got {dt_s} and {duration_s}")
    ids = [o.id for o in cfg.world.obstacles] + [o.id for o in obstacles_appearing]
    if len(ids) != len(set(ids)):
        raise ConfigError("obstacle ids of the config and of obstacles_appearing must be unique")
    wall0 = time.perf_counter()
    cfg = run_config(cfg, coordinated, seed)
    grid = Grid.from_config(cfg.area)
    rc = cfg.robot
    n = len(starts)
    rids = [f"r{i}" for i in range(n)]
    radii = np.full(n, rc.radius_m)
    world = _Obstacles(grid, [*cfg.world.obstacles, *obstacles_appearing], appear_clearance_m(rc, dt_s))
    occ = world.occupancy()

    nav = Navigator(cfg, grid, ccd_epoch=SIM_EPOCH)
    nav.map_changed(DirtyRegion.full(grid.shape), *_sets(occ))
    version = 1
    states = [RobotState.at_rest(*map(float, s)) for s in starts]
    followers = [PlanFollower(rc) for _ in range(n)]
    records = [RobotRecord(rid, (float(s[0]), float(s[1])), (float(g[0]), float(g[1])), rc.radius_m)
               for rid, s, g in zip(rids, starts, goals)]
    for rid, st in zip(rids, states):
        nav.join(rid, RobotDescription(radius_m=rc.radius_m, max_speed_mps=rc.max_speed_mps), 0.0)
        nav.set_pose(rid, Pose(x=st.x, y=st.y, theta=st.theta, stamp=0.0), 0.0)
    for rid, g in zip(rids, goals):
        nav.set_goal(rid, Goal(x=float(g[0]), y=float(g[1])), 0.0)

    run = FleetRun(coordinated=coordinated, seed=seed, dt_s=dt_s, robots=records)
    n_steps = round(duration_s / dt_s)
    positions = np.empty((n_steps + 1, n, 2))
    positions[0] = [(s.x, s.y) for s in states]
    step_pose, step_due = np.zeros(n_steps), np.zeros(n_steps)
    meter = _Contacts(grid, radii)
    run.min_separation_m = meter.pairs(positions[0], positions[0])
    meter.obstacles(occ, positions[0], records)
    done = 0
    for k in range(n_steps):
        t = k * dt_s
        changed = world.advance(t, positions[k], radii)
        change: tuple[tuple[str, ...], int, float] | None = None
        if changed:
            new_occ = world.occupancy()
            region = _changed_region(occ, new_occ)
            occ = new_occ
            if not region.is_empty:
                t0 = time.perf_counter()
                nav.map_changed(region, *_sets(occ[region.slices]))
                change = (tuple(changed), region.size, time.perf_counter() - t0)
                version += 1
        t0 = time.perf_counter()
        for rid, st in zip(rids, states):
            nav.set_pose(rid, Pose(x=st.x, y=st.y, theta=st.theta, stamp=t), t)
        t1 = time.perf_counter()
        msgs = nav.due(t, version)
        t2 = time.perf_counter()
        step_pose[k], step_due[k] = t1 - t0 + (change[2] if change else 0.0), t2 - t1
        if change is not None:
            run.map_changes.append(MapChange(t, change[0], change[1], change[2], t2 - t1))
        for rid, msg in msgs:
            i = rids.index(rid)
            rec = records[i]
            rec.messages_received += 1
            if followers[i].on_plan(msg.plan_id, msg.waypoints, msg.reason, t, msg.ccd_epoch, msg.final):
                rec.plans_received += 1
                rec.wait_plans += msg.reason == PlanReason.WAIT
                rec.yield_plans += msg.reason == PlanReason.YIELD
                rec.no_path_plans += msg.reason == PlanReason.NO_PATH
        for i, (f, rec) in enumerate(zip(followers, records)):
            st = states[i]
            states[i] = new = step(st, f.command(st, t), dt_s, rc)
            rec.distance_m += float(np.hypot(new.x - st.x, new.y - st.y))
            arrived = f.status == FollowerStatus.ARRIVED
            if arrived and not rec.arrived:
                rec.time_to_goal_s = t + dt_s
            rec.arrived = arrived
            if not arrived and new.speed < STOPPED_SPEED_MPS:
                rec.stopped_s += dt_s
        positions[k + 1] = [(s.x, s.y) for s in states]
        run.min_separation_m = min(run.min_separation_m, meter.pairs(positions[k], positions[k + 1]))
        meter.obstacles(occ, positions[k + 1], records)
        done = k + 1
        if all(r.arrived for r in records):
            break
    for rec, st in zip(records, states):
        if not rec.arrived:
            rec.time_to_goal_s = None
        rec.final_distance_to_goal_m = float(np.hypot(st.x - rec.goal[0], st.y - rec.goal[1]))
    run.collisions = meter.episodes
    run.steps = done
    run.sim_time_s = done * dt_s
    run.positions = positions[:done + 1].copy()
    run.step_pose_s = step_pose[:done].copy()
    run.step_due_s = step_due[:done].copy()
    run.wall_s = time.perf_counter() - wall0
    return run


class _Contacts:
    """Robot-robot separation (over each step, not just at its ends) and contact episodes, and
    each robot's clearance from the obstacles."""

    def __init__(self, grid: Grid, radii: np.ndarray) -> None:
        self.grid = grid
        self.iu = np.triu_indices(len(radii), 1)
        self.sum_r = (radii[:, None] + radii[None, :])[self.iu]
        self.radii = radii
        self.touching = np.zeros(len(self.iu[0]), dtype=bool)
        self.on_obstacle = np.zeros(len(radii), dtype=bool)
        self.episodes = 0

    def pairs(self, before: np.ndarray, after: np.ndarray) -> float:
        """The smallest ``distance - r_i - r_j`` of any pair during the step from ``before`` to
        ``after`` (positions (n, 2), each robot moving straight between them); counts the pairs
        that start to overlap."""
        if len(self.sum_r) == 0:
            return float("inf")
        i, j = self.iu
        d0 = before[i] - before[j]
        dd = (after[i] - after[j]) - d0
        s = np.clip(-np.einsum("ij,ij->i", d0, dd) / np.maximum(np.einsum("ij,ij->i", dd, dd), 1e-18), 0.0, 1.0)
        gap = np.hypot(*(d0 + dd * s[:, None]).T) - self.sum_r
        touching = gap < 0.0
        self.episodes += int(np.count_nonzero(touching & ~self.touching))
        self.touching = touching
        return float(gap.min())

    def obstacles(self, occ: np.ndarray, xy: np.ndarray, records: list[RobotRecord]) -> None:
        """Each robot's clearance from the nearest obstacle raster point, and its contact
        episodes: an obstacle point within ``radius - resolution`` of its centre (one raster
        spacing of slack: the planner tests raster points, the robot drives between them)."""
        res = self.grid.resolution_m
        for i, ((x, y), r, rec) in enumerate(zip(xy, self.radii, records)):
            row, col = raster_position(self.grid, float(x), float(y))
            gap = _nearest_pts(occ, row, col, r / res + 2.0) * res - r
            rec.min_obstacle_clearance_m = min(rec.min_obstacle_clearance_m, gap)
            hit = gap < -res
            if hit and not self.on_obstacle[i]:
                rec.obstacle_contacts += 1
            self.on_obstacle[i] = hit


# ---- random instances --------------------------------------------------------------------------------
@dataclass(frozen=True)
class InstanceRules:
    """How ``random_instance`` draws (metres, seconds)."""

    wall_clearance_m: float = 0.6    # start or goal centre to any obstacle (of any time) or the edge
    start_spacing_m: float = 0.8     # between starts (centres)
    goal_spacing_m: float = 1.0      # between goals (centres)
    min_trip_m: float = 3.0          # straight-line start-goal distance at least
    n_obstacles: int = 3
    obstacle_side_m: tuple[float, float] = (0.3, 0.8)
    obstacle_clearance_m: float = 0.45  # from a random obstacle to any start or goal disc's edge
    appear_s: tuple[float, float] = (2.0, 25.0)
    attempts: int = 200


def random_instance(cfg: ScenarioConfig, n_robots: int, seed: int,
                    rules: InstanceRules = InstanceRules()) -> FleetInstance:
    """Random starts, goals and appearing boxes on ``cfg``'s floor, drawn with ``rules``.

    Starts and goals are kept ``wall_clearance_m`` from every obstacle of the config (static or
    timed) and from the edge, so a robot parked at its goal never closes a passage; starts are
    ``start_spacing_m`` apart, goals ``goal_spacing_m`` (distinct, not overlapping). The random
    boxes appear at uniform times in ``appear_s`` and keep ``obstacle_clearance_m`` from every
    start and goal disc; the simulator's obstacle rule keeps them off robots elsewhere. An
    instance is kept only if, with every obstacle present and the other robots parked at their
    goals (those that do not overlap its start), each robot alone has a path on the planner's own
    cost field; else it is drawn again. ``ConfigError`` when ``rules.attempts`` draws all fail.
    """
    if n_robots < 1:
        raise ConfigError(f"n_robots must be >= 1, got {n_robots}")
    rng = np.random.default_rng(seed)
    grid = Grid.from_config(cfg.area)
    r = cfg.robot.radius_m
    occ = rasterize_shapes(grid, [o.shape for o in cfg.world.obstacles]).astype(bool)
    far_pts = rules.wall_clearance_m / grid.resolution_m
    allowed = ~dilate_disc(occ, far_pts, outside=True)
    free_rc = np.argwhere(allowed)
    if len(free_rc) == 0:
        raise ConfigError(f"no point of the floor is {rules.wall_clearance_m} m from every obstacle")
    for _ in range(rules.attempts):
        starts = _spread_points(rng, grid, free_rc, n_robots, rules.start_spacing_m, [])
        if starts is None:
            continue
        goals = _spread_points(rng, grid, free_rc, n_robots, rules.goal_spacing_m, [], trip_from=starts,
                               min_trip_m=rules.min_trip_m)
        if goals is None:
            continue
        boxes = _random_boxes(rng, cfg, grid, starts + goals, r, rules)
        if boxes is None:
            continue
        if _all_connected(cfg, grid, starts, goals, [*cfg.world.obstacles, *boxes]):
            return FleetInstance(starts, goals, boxes)
    raise ConfigError(f"no valid instance of {n_robots} robots in {rules.attempts} draws (seed {seed})")


def _spread_points(rng: np.random.Generator, grid: Grid, free_rc: np.ndarray, n: int, spacing_m: float,
                   taken: list[XY], *, trip_from: list[XY] | None = None, min_trip_m: float = 0.0,
                   tries_per_point: int = 200) -> list[XY] | None:
    out: list[XY] = []
    for i in range(n):
        for _ in range(tries_per_point):
            row, col = free_rc[rng.integers(len(free_rc))]
            x, y = (float(v) for v in grid.point_xy(row, col))
            if any(np.hypot(x - px, y - py) < spacing_m for px, py in out + taken):
                continue
            if trip_from is not None and np.hypot(x - trip_from[i][0], y - trip_from[i][1]) < min_trip_m:
                continue
            out.append((x, y))
            break
        else:
            return None
    return out


def _random_boxes(rng: np.random.Generator, cfg: ScenarioConfig, grid: Grid, keep: list[XY], radius_m: float,
                  rules: InstanceRules) -> list[ObstacleConfig] | None:
    out: list[ObstacleConfig] = []
    lo, hi = rules.obstacle_side_m
    clear = radius_m + rules.obstacle_clearance_m
    for k in range(rules.n_obstacles):
        for _ in range(200):
            w, h = rng.uniform(lo, hi, 2)
            x0 = rng.uniform(0.0, grid.width_m - w)
            y0 = rng.uniform(0.0, grid.height_m - h)
            # distance from each kept point to the box
            dx = np.maximum.reduce([x0 - np.array([p[0] for p in keep]), np.zeros(len(keep)),
                                    np.array([p[0] for p in keep]) - (x0 + w)])
            dy = np.maximum.reduce([y0 - np.array([p[1] for p in keep]), np.zeros(len(keep)),
                                    np.array([p[1] for p in keep]) - (y0 + h)])
            if np.any(np.hypot(dx, dy) < clear):
                continue
            t = float(rng.uniform(*rules.appear_s))
            out.append(ObstacleConfig(id=f"random{k}", appear_s=round(t, 2),
                                      shape=RectShape(min=(float(x0), float(y0)), max=(float(x0 + w), float(y0 + h)))))
            break
        else:
            return None
    return out


def _all_connected(cfg: ScenarioConfig, grid: Grid, starts: list[XY], goals: list[XY],
                   obstacles: Sequence[ObstacleConfig]) -> bool:
    """Each robot has a path with every obstacle present and the others parked at their goals."""
    occ = rasterize_shapes(grid, [o.shape for o in obstacles])
    S, U = _sets(occ.astype(bool))
    r = cfg.robot.radius_m
    for i, (s, g) in enumerate(zip(starts, goals)):
        cost = CostField(grid.shape, grid.resolution_m, cfg.planner, r)
        cost.update(S, U, None)
        parked = [raster_position(grid, *gj) for j, gj in enumerate(goals)
                  if j != i and np.hypot(gj[0] - s[0], gj[1] - s[1]) > 2 * r]
        cost.set_lethal_discs(np.asarray(parked, dtype=float).reshape(-1, 2), [r] * len(parked))
        plan = astar(cost.weight, cost.lethal, xy_to_rc(grid, *s), xy_to_rc(grid, *g),
                     resolution_m=grid.resolution_m)
        if not isinstance(plan, Plan):
            return False
    return True


__all__ = ["APPEAR_MARGIN_M", "appear_clearance_m", "FleetInstance", "FleetRun", "InstanceRules", "MapChange", "RobotRecord",
           "random_instance", "run_config", "simulate_fleet"]
