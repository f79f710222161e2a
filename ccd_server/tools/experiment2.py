"""The paper's second experiment as one simulated run: a robot, the sensor network, the CCD.

Pure (no Zenoh, no asyncio, no sleeping), in simulated time, with the components of the live
system rather than a ground-truth map (unlike ``fleet_sim``):

- the world is ``wsn_common.world.World`` (the robot is a disc in it, so the sonars see it) and
  the sonars ``sensor_nodes.sonar.SonarSimulator``, one round of every sensor every
  ``1 / nodes.rate_hz`` seconds, encoded as the nodes encode them (one batch per node);
- the CCD's map is ``MapCore`` fed those bytes (registry, robot-echo filter, fuzzy map,
  log-odds baseline), and its navigator ``planning.navigation.Navigator`` plans on what
  ``planning.baseline_costs.PlanningMap`` gives for ``planner.map.kind`` (fuzzy, binary or
  log-odds: exactly what the live map service hands the navigation);
- the robot is ``robot_client.follower.PlanFollower`` driving ``robot_client.kinematics``;
  in ``local_only`` mode it plans with ``robot_client.local_nav.LocalNavigator`` from what it
  senses within ``robot.local_sensing_range_m`` (as ``robot_client.local_only`` does) and no
  CCD is involved.

**Timing** (every step is ``dt_s = 1 / nodes.rate_hz``, 50 ms in the paper's scenario): a
sensor round taken at ``t`` reaches the map at ``t + delivery_delay_s`` (default 50 ms: one
network hop, one backlog step and the map service's ``ccd.map_notify_interval_s``, which is
50 ms too); the map's change since the last step then goes to the navigator, the robot's pose
of this step is set (stamped ``t``), ``due(t)`` gives the plans and they reach the follower in
the same step; stale evidence is expired every ``ccd.expire_interval_s``. The robot waits at
its start for ``warmup_s`` (the map's window fills, as ``make demo`` waits for a warm map),
then gets its goal; times are measured from then.

**Obstacles** of a layout (``experiment2_layouts``) appear by ``World.add`` (the live world
command) ``delay_s`` after the robot first enters their trigger cell, but never within
``fleet_sim.appear_clearance_m`` of the robot's disc (the braking distance, one step and a
margin); one that would is postponed to the first step it would not.

**Metrics** (``RunResult``) come from the trajectory (one point per step): arrived (the
follower at its goal when the run ends), path length (driven until arrival or the end), time to
goal, distance driven inside the layout's pocket once its obstacles appeared, and contact with
an obstacle: some raster point of an active obstacle within ``radius - resolution`` of the
robot's centre (one raster spacing of slack, as ``fleet_sim`` counts it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ccd_server.mapping.map_core import MapCore
from ccd_server.planning.baseline_costs import PlanningMap
from ccd_server.planning.navigation import Navigator
from ccd_server.tools.experiment2_layouts import LayoutInstance
from ccd_server.tools.fleet_sim import appear_clearance_m
from robot_client.follower import FollowerStatus, PlanFollower
from robot_client.kinematics import RobotState, step
from robot_client.local_nav import LocalNavigator
from sensor_nodes.sonar import SonarSimulator
from wsn_common.config import ObstacleConfig, ScenarioConfig
from wsn_common.discs import disc_offsets
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.protocol import Goal, PlanReason, Pose, RobotDescription, SensorAnnouncement, SensorInfo, encode_readings
from wsn_common.regions import DirtyRegion
from wsn_common.world import World

MODES = ("global_fuzzy", "global_binary", "global_logodds", "local_only")
MAP_KIND = {"global_fuzzy": "fuzzy", "global_binary": "binary", "global_logodds": "logodds"}
ROBOT_ID = "r0"
EPOCH = "experiment2"


@dataclass(frozen=True)
class RunSettings:
    """The simulation's own knobs (the scenario's are in its config)."""

    warmup_s: float = 2.0            # map warm-up before the goal is sent
    duration_s: float = 60.0         # after the goal; a robot not there by then failed
    delivery_delay_s: float = 0.05   # sensor round -> map
    trajectory_every: int = 2        # keep every n-th step's position in the result


@dataclass
class RunResult:
    layout: str
    seed: int
    mode: str
    arrived: bool = False
    time_to_goal_s: float | None = None
    path_length_m: float = 0.0         # until arrival, or over the whole run
    pocket_distance_m: float = 0.0     # inside the pocket, after its obstacles appeared
    entered_obstacle: bool = False
    contacts: int = 0                  # contact episodes
    min_clearance_m: float = float("inf")  # nearest active obstacle point minus the radius
    final_distance_to_goal_m: float = float("nan")
    appeared_s: list[float] = field(default_factory=list)  # after the goal, per appearing obstacle
    plans: int = 0                     # plans that replaced the current one
    no_path_plans: int = 0
    sim_s: float = 0.0
    cpu_s: float = 0.0
    trajectory: list[list[float]] = field(default_factory=list)  # [t, x, y] after the goal, thinned

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        for k in ("min_clearance_m", "final_distance_to_goal_m"):
            v = d[k]
            d[k] = None if not np.isfinite(v) else round(float(v), 4)
        return d


def run_scenario(cfg: ScenarioConfig, inst: LayoutInstance, mode: str) -> ScenarioConfig:
    """``cfg`` for one run: the layout's static walls in the world, the mode's planning map."""
    if mode not in MODES:
        raise ConfigError(f"unknown mode {mode!r}; choose from {', '.join(MODES)}")
    static = [ObstacleConfig(id=oid, shape=shape) for oid, shape in inst.static_shapes()]
    world = cfg.world.model_copy(update={"obstacles": static, "seed": inst.seed})
    kind = MAP_KIND.get(mode, "fuzzy")
    planner = cfg.planner.model_copy(update={"map": cfg.planner.map.model_copy(update={"kind": kind})})
    return cfg.model_copy(update={"world": world, "planner": planner})


def _rect_distance(rect: tuple[float, float, float, float], x: float, y: float) -> float:
    dx = max(rect[0] - x, 0.0, x - rect[2])
    dy = max(rect[1] - y, 0.0, y - rect[3])
    return float(np.hypot(dx, dy))


def _in_rect(rect: tuple[float, float, float, float], x: float, y: float) -> bool:
    return rect[0] <= x <= rect[2] and rect[1] <= y <= rect[3]


class _Network:
    """The sensor nodes: rounds of readings as the nodes' bytes, delivered after a delay."""

    def __init__(self, cfg: ScenarioConfig, core: MapCore, seed: int) -> None:
        self.core = core
        sensors = core.sensors
        self.sonar = SonarSimulator(sensors, cfg.sensor_model, [seed, 2])
        n_nodes = max(1, cfg.nodes.count)
        self.node_of = np.arange(len(sensors)) * n_nodes // len(sensors)
        self.nodes = [f"n{k}" for k in range(n_nodes)]
        self.seq = np.zeros(len(sensors), dtype=np.int64)
        for k, node in enumerate(self.nodes):
            core.on_node_alive(node)
            pos = np.flatnonzero(self.node_of == k)
            ann = SensorAnnouncement(node_id=node, stamp=0.0, sensors=[
                SensorInfo(id=int(sensors.ids[i]), x_m=float(sensors.x_m[i]), y_m=float(sensors.y_m[i]),
                           heading_rad=float(sensors.heading_rad[i]),
                           aperture_deg=float(np.rad2deg(sensors.aperture_rad[i])),
                           max_range_m=float(sensors.max_range_m[i])) for i in pos])
            res = core.on_announcement(ann, node)
            if res.refused is not None or len(res.accepted) != pos.size:
                raise ConfigError(f"the simulated node {node}'s announcement was not accepted")
        self.queue: list[tuple[float, list[tuple[str, bytes]]]] = []

    def round(self, world: World, t: float, deliver_t: float) -> None:
        readings = self.sonar.read(world.geometry(), t)
        batches = []
        ids = self.core.sensors.ids
        for k, node in enumerate(self.nodes):
            pos = np.flatnonzero(readings.sent & (self.node_of == k))
            if pos.size:
                batches.append((node, encode_readings(ids[pos], self.seq[pos], np.full(pos.size, t),
                                                      readings.ranges[pos])))
                self.seq[pos] += 1
        self.queue.append((deliver_t, batches))

    def due(self, t: float) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        while self.queue and self.queue[0][0] <= t + 1e-9:
            out += self.queue.pop(0)[1]
        return out


class _ContactMeter:
    """Clearance of the robot's centre from the active obstacles' raster points."""

    def __init__(self, grid: Grid, radius_m: float) -> None:
        self.grid = grid
        self.radius_m = radius_m
        self.reach_pts = (radius_m + 0.25) / grid.resolution_m  # clearance reported up to 0.25 m
        self.offsets = disc_offsets(self.reach_pts)
        self.touching = False

    def clearance(self, truth: np.ndarray, x: float, y: float) -> float:
        """Distance to the nearest obstacle point minus the radius (inf: none within reach)."""
        g = self.grid
        row = (g.height_m - y) / g.resolution_m - 0.5
        col = x / g.resolution_m - 0.5
        pts = self.offsets + np.rint([row, col]).astype(np.int64)
        ok = (pts[:, 0] >= 0) & (pts[:, 0] < truth.shape[0]) & (pts[:, 1] >= 0) & (pts[:, 1] < truth.shape[1])
        pts = pts[ok]
        pts = pts[truth[pts[:, 0], pts[:, 1]] > 0]
        if len(pts) == 0:
            return float("inf")
        return float(np.hypot(pts[:, 0] - row, pts[:, 1] - col).min()) * g.resolution_m - self.radius_m


def simulate(cfg: ScenarioConfig, inst: LayoutInstance, mode: str,
             settings: RunSettings = RunSettings()) -> RunResult:
    """One run of ``mode`` on the layout instance ``inst`` (module docstring)."""
    cpu0 = time.process_time()
    cfg = run_scenario(cfg, inst, mode)
    grid = Grid.from_config(cfg.area)
    rc = cfg.robot
    if rc.start_cell is None or rc.goal_cell is None:
        raise ConfigError("experiment2 needs robot.start_cell and robot.goal_cell")
    dt = 1.0 / cfg.nodes.rate_hz
    start_xy = tuple(float(v) for v in grid.cell_center(rc.start_cell))
    goal_xy = tuple(float(v) for v in grid.cell_center(rc.goal_cell))
    world = World(cfg.world, grid)
    state = RobotState.at_rest(*start_xy)
    world.set_robot(ROBOT_ID, state.x, state.y, rc.radius_m)
    follower = PlanFollower(rc)
    res = RunResult(inst.layout, inst.seed, mode)
    meter = _ContactMeter(grid, rc.radius_m)

    local = mode == "local_only"
    if local:
        local_nav = LocalNavigator(cfg, grid, goal_xy)  # type: ignore[arg-type]
    else:
        core = MapCore(cfg, with_baselines=MAP_KIND[mode] != "fuzzy")
        planning = PlanningMap(cfg, grid, core.map, core.logodds)
        nav = Navigator(cfg, grid, ccd_epoch=EPOCH)
        net = _Network(cfg, core, inst.seed)
        nav.join(ROBOT_ID, RobotDescription(radius_m=rc.radius_m, max_speed_mps=rc.max_speed_mps), 0.0)
        pending = DirtyRegion.full(grid.shape)
        last_expire = 0.0

    triggered_at: dict[str, float] = {}
    shown: dict[str, float] = {}
    clearance_m = appear_clearance_m(rc, dt)
    truth = world.rasterize()
    goal_t = settings.warmup_s
    n_steps = int(round((settings.warmup_s + settings.duration_s) / dt))
    plan_id = 0
    for k in range(n_steps + 1):
        t = k * dt
        # the world: triggers, obstacles due (never onto the robot), the robot's disc
        cell = int(grid.cell_at(state.x, state.y)) if grid.contains(state.x, state.y) else None
        for ob in inst.appearing:
            if ob.id in shown:
                continue
            if ob.id not in triggered_at and cell == ob.trigger_cell:
                triggered_at[ob.id] = t
            if (ob.id in triggered_at and t >= triggered_at[ob.id] + ob.delay_s
                    and _rect_distance(ob.rect, state.x, state.y) > rc.radius_m + clearance_m):
                world.add(ob.id, ob.shape)
                shown[ob.id] = t
        world.set_robot(ROBOT_ID, state.x, state.y, rc.radius_m)
        if world.advance(t):
            truth = world.rasterize()
        # the robot's plans
        if local:
            if t >= goal_t:
                grew = local_nav.sense(state.x, state.y, truth)
                if grew or follower.plan_id is None:
                    plan_id += 1
                    wps = local_nav.replan(state.x, state.y)
                    reason = PlanReason.LOCAL_REPLAN if wps else PlanReason.NO_PATH
                    if follower.on_plan(plan_id, wps, reason, t):
                        res.plans += 1
                        res.no_path_plans += not wps
                elif follower.plan_id is not None:
                    follower.on_plan(follower.plan_id, follower.waypoints, PlanReason.REFRESH, t)
        else:
            net.round(world, t, t + settings.delivery_delay_s)
            batches = net.due(t)
            core.set_robot_discs(nav.robot_discs())
            if batches:
                pending = pending.union(core.on_batches(batches))
            if t - last_expire >= cfg.ccd.expire_interval_s - 1e-9:
                pending = pending.union(core.expire(t))
                last_expire = t
            region = planning.widen(pending)
            if not region.is_empty:
                sets = planning.sets(region)
                nav.map_changed(region, sets.S, sets.U)
            pending = DirtyRegion.none()
            nav.set_pose(ROBOT_ID, Pose(x=state.x, y=state.y, theta=state.theta, stamp=t), t)
            if k == int(round(goal_t / dt)):
                nav.set_goal(ROBOT_ID, Goal(cell=rc.goal_cell), t)
            for _rid, msg in nav.due(t, core.version):
                if follower.on_plan(msg.plan_id, msg.waypoints, msg.reason, t, msg.ccd_epoch, msg.final):
                    res.plans += 1
                    res.no_path_plans += msg.reason == PlanReason.NO_PATH
        if t < goal_t - 1e-9:
            continue
        # drive one step
        if not res.trajectory:
            res.trajectory.append([0.0, round(state.x, 4), round(state.y, 4)])
        was = (state.x, state.y)
        new = step(state, follower.command(state, t), dt, rc)
        state = RobotState(float(np.clip(new.x, 0.0, grid.width_m)), float(np.clip(new.y, 0.0, grid.height_m)),
                           new.theta, new.vx, new.vy)
        d = float(np.hypot(state.x - was[0], state.y - was[1]))
        if not res.arrived:
            res.path_length_m += d
            mid = (0.5 * (state.x + was[0]), 0.5 * (state.y + was[1]))
            if shown and _in_rect(inst.pocket, *mid):
                res.pocket_distance_m += d
        gap = meter.clearance(truth, state.x, state.y)
        res.min_clearance_m = min(res.min_clearance_m, gap)
        hit = gap < -grid.resolution_m
        if hit and not meter.touching:
            res.contacts += 1
        meter.touching = hit
        since = t + dt - goal_t
        if (k - int(round(goal_t / dt)) + 1) % settings.trajectory_every == 0:
            res.trajectory.append([round(since, 3), round(state.x, 4), round(state.y, 4)])
        if follower.status == FollowerStatus.ARRIVED and not res.arrived:
            res.arrived = True
            res.time_to_goal_s = round(since, 4)
            res.trajectory.append([round(since, 3), round(state.x, 4), round(state.y, 4)])
            break
    res.entered_obstacle = res.contacts > 0
    res.final_distance_to_goal_m = float(np.hypot(state.x - goal_xy[0], state.y - goal_xy[1]))
    res.appeared_s = [round(shown[o.id] - goal_t, 3) for o in inst.appearing if o.id in shown]
    res.sim_s = round(min(t + dt, settings.warmup_s + settings.duration_s) - goal_t, 3)
    res.path_length_m = round(res.path_length_m, 4)
    res.pocket_distance_m = round(res.pocket_distance_m, 4)
    res.cpu_s = round(time.process_time() - cpu0, 3)
    return res


__all__ = ["EPOCH", "MAP_KIND", "MODES", "RunResult", "RunSettings", "run_scenario", "simulate"]
