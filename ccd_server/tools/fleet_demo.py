"""The live fleet demonstration (``make demo-fleet``): N robots crossing one floor, real processes.

This starts the real processes on loopback, as ``make demo`` does (``ccd-server run``,
``sensor-nodes run --nodes 2``, then one ``robot-client run`` per robot), waits for the fuzzy
map to warm up and sends the robots across the floor at once. Its own Zenoh session listens to
``{p}/ccd/fleet`` (the CCD's view: who moves, waits, yields, has arrived) and to
``{p}/robots/*/pose`` (every pose the robots publish), so the separation is measured from what
the robots said, not from what the CCD believed.

**The trips** (``crossing_trips``, seeded): the starts lie on a ring around the floor's centre
(a seeded rotation, each point moved to the nearest free spot), every goal across the ring. Of
the pairs of robots facing each other, a seeded share (at least one pair) swap places: each
one's goal is the other's start, so they must pass each other; the others go to a free spot
across, between two starts. Every start and goal keeps ``clearance_m`` from every obstacle of
the scenario (the timed ones too) and from the edge, starts and goals keep ``spacing_m`` from
each other, and each robot alone has a path with every obstacle present. Once the map is warm,
the demo names any start or goal whose footprint the fuzzy map does not call safe (the CCD
would refuse it as ``start_lethal`` / ``goal_lethal``): a warning, not a failure.

**The run.** Robots run with ``--stay``: an arrived robot stays parked at its goal (an
obstacle for the others, as on a real floor) until every robot has arrived (the CCD's
``FleetState`` says so), the robots' ``--duration`` runs out, or the watchdog gives up; then
the demo ends the robots (SIGTERM: they leave the fleet and write their traces).

**Measurements** (per robot, from its trace unless said otherwise): arrived, distance driven,
time to goal (from its own start), waits (``wait`` + ``yield`` plans taken), and min separation:
over time, the distance to the nearest other robot minus the sum of the radii, from the
recorded poses resampled on one clock (``separation``; negative: the discs overlapped). A
robot counts only while it runs (from its first pose to its last): before it joins and after it
leaves it is not on the floor. The fleet line: all arrived, makespan (the last arrival after
the first robot started; none unless all arrived), min separation overall, contacts (pairs
that overlapped at some moment).

**Limit.** The scenario's clock (``appear_s`` of its obstacles) starts when the sensor nodes
start, as in ``make demo``: obstacles due before the map is warm are there when the robots
start. The JSON gives each world event's time relative to the robots' start.

Outputs go to ``out/fleet`` (ignored by git): ``fleet_demo.json`` (every number), the figure
``fleet_demo.png``, the robots' traces in ``traces/`` and every process's log in ``logs/``.
Exit status 0 when the run completed (also when a robot did not arrive: the table says so), 1
with one ``error:`` line when it could not run (no warm map, a process died), 2 for a bad
config or an impossible set of trips.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ccd_server.tools.demo import DemoFailed, _status
from wsn_common.config import CircleShape, ScenarioConfig, load_config
from wsn_common.discs import dilate_disc
from wsn_common.errors import ConfigError, MessageError
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.gridsearch import Plan, astar, xy_to_rc
from wsn_common.io.cli import describe, exit_on_config_error, setup_logging
from wsn_common.io.endpoints import free_endpoint
from wsn_common.io.supervisor import Supervisor
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import FleetState, Keys, Pose, RobotPhase, WorldEvent
from wsn_common.shapes import rasterize_shapes, shape_outline

DEFAULT_OUT = Path("out") / "fleet"  # ignored by git
XY = tuple[float, float]
WAIT_REASONS = ("wait", "yield")  # plans that hold a robot or send it out of another's way
PROGRESS_EVERY_S = 5.0            # a progress line this often while the robots drive
ARRIVAL_GRACE_S = 1.0             # after the CCD says all arrived, let the followers say so too
START_SLACK_S = 30.0              # robot processes may take this long to start on a loaded machine
STOP_GRACE_S = 8.0                # > ccd.worker_stop_grace_s (a process ends itself within this)
ROBOT_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
                "tab:pink", "tab:olive", "tab:cyan", "navy", "darkgoldenrod", "teal")


class FleetDemoFailed(DemoFailed):
    """The fleet demo could not run; ``log`` is the log of the process to blame, if any."""

    def __init__(self, message: str, log: Path | None = None) -> None:
        super().__init__(f"{message}; see {log}" if log is not None else message)
        self.log = log


def _say(text: str) -> None:
    print(f"[fleet {time.strftime('%H:%M:%S')}] {text}", flush=True)


# ---- the trips ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trip:
    """One robot's errand: ``swap_with`` names the robot whose start is this robot's goal."""

    robot_id: str
    start: XY
    goal: XY
    swap_with: str | None = None


@dataclass(frozen=True)
class CrossingRules:
    """How ``crossing_trips`` places starts and goals (metres)."""

    # start or goal centre to any obstacle (static or timed) and the edge: the fuzzy map blurs an
    # obstacle by about a sonar arc (~0.45 m on configs/fleet.toml), plus the robot's radius
    clearance_m: float = 0.75
    spacing_m: float = 0.8      # between starts, between goals, between a goal and another's start
    ring_inset_m: float = 0.8   # the ring's radius is half the floor's shorter side minus this
    max_snap_m: float = 1.0     # how far a ring point may move to the nearest allowed spot
    swap_fraction: float = 0.5  # share of the facing pairs that swap places (at least one pair)
    attempts: int = 50


def crossing_trips(cfg: ScenarioConfig, n_robots: int, seed: int,
                   rules: CrossingRules = CrossingRules()) -> list[Trip]:
    """Seeded crossing trips for ``n_robots`` robots on ``cfg``'s floor (module docstring).

    Robot ``k`` (id ``r{k+1}``) starts at ring angle ``phi + 2 pi k / n``; robots ``k`` and
    ``k + n // 2`` face each other. ``ConfigError`` when no rotation of ``rules.attempts``
    gives valid trips (too many robots for the floor, or a floor without room on the ring).
    """
    if n_robots < 1:
        raise ConfigError(f"--robots must be >= 1, got {n_robots}")
    grid = Grid.from_config(cfg.area)
    occ = rasterize_shapes(grid, [o.shape for o in cfg.world.obstacles]).astype(bool)
    allowed = ~dilate_disc(occ, rules.clearance_m / grid.resolution_m, outside=True)
    rc = np.argwhere(allowed)
    if len(rc) == 0:
        raise ConfigError(f"no point of the floor is {rules.clearance_m} m from every obstacle and the edge")
    px, py = grid.point_xy(rc[:, 0], rc[:, 1])
    spots = np.stack([np.asarray(px, dtype=float), np.asarray(py, dtype=float)], axis=1)
    lethal = dilate_disc(occ, cfg.robot.radius_m / grid.resolution_m, outside=True)
    rng = np.random.default_rng(seed)
    centre = np.array([grid.width_m / 2.0, grid.height_m / 2.0])
    ring_m = min(grid.width_m, grid.height_m) / 2.0 - rules.ring_inset_m
    pairs = [(k, k + n_robots // 2) for k in range(n_robots // 2)]
    for _ in range(rules.attempts):
        phi = float(rng.uniform(0.0, 2.0 * math.pi))
        n_swaps = max(1, round(rules.swap_fraction * len(pairs))) if pairs else 0
        swaps = [pairs[i] for i in sorted(rng.choice(len(pairs), n_swaps, replace=False))] if pairs else []
        trips = _place(spots, centre, ring_m, phi, n_robots, swaps, rules)
        if trips is not None and all(_has_path(grid, lethal, t) for t in trips):
            return trips
    raise ConfigError(f"no valid crossing trips for {n_robots} robots in {rules.attempts} tries "
                      f"(seed {seed}): too many robots for this floor?")


def _ring_point(centre: np.ndarray, ring_m: float, angle: float) -> np.ndarray:
    return centre + ring_m * np.array([math.cos(angle), math.sin(angle)])


def _snap(spots: np.ndarray, target: np.ndarray, taken: list[XY], rules: CrossingRules) -> XY | None:
    """The allowed spot nearest ``target`` at least ``spacing_m`` from every ``taken`` point."""
    ok = np.ones(len(spots), dtype=bool)
    for x, y in taken:
        ok &= np.hypot(spots[:, 0] - x, spots[:, 1] - y) >= rules.spacing_m
    if not ok.any():
        return None
    d = np.hypot(spots[:, 0] - target[0], spots[:, 1] - target[1])
    d[~ok] = np.inf
    i = int(np.argmin(d))
    return None if d[i] > rules.max_snap_m else (round(float(spots[i, 0]), 4), round(float(spots[i, 1]), 4))


def _place(spots: np.ndarray, centre: np.ndarray, ring_m: float, phi: float, n: int,
           swaps: list[tuple[int, int]], rules: CrossingRules) -> list[Trip] | None:
    angles = [phi + 2.0 * math.pi * k / n for k in range(n)]
    starts: list[XY] = []
    for a in angles:
        p = _snap(spots, _ring_point(centre, ring_m, a), starts, rules)
        if p is None:
            return None
        starts.append(p)
    goals: list[XY | None] = [None] * n
    partner: dict[int, int] = {}
    for i, j in swaps:
        goals[i], goals[j] = starts[j], starts[i]
        partner[i], partner[j] = j, i
    # across the ring, between two starts: an odd ring's antipode already lies between two
    across = math.pi + (math.pi / n if n % 2 == 0 else 0.0)
    for k in range(n):
        if goals[k] is not None:
            continue
        others = [s for m, s in enumerate(starts) if m != k] + [g for g in goals if g is not None]
        g = _snap(spots, _ring_point(centre, ring_m, angles[k] + across), others, rules)
        if g is None:
            return None
        goals[k] = g
    out = []
    for k, (s, g) in enumerate(zip(starts, goals)):
        assert g is not None  # every goal was set above
        out.append(Trip(f"r{k + 1}", s, g, f"r{partner[k] + 1}" if k in partner else None))
    return out


def _has_path(grid: Grid, lethal: np.ndarray, trip: Trip) -> bool:
    """The robot's centre can go from start to goal with every obstacle of the scenario there."""
    plan = astar(np.ones(grid.shape), lethal, xy_to_rc(grid, *trip.start), xy_to_rc(grid, *trip.goal),
                 resolution_m=grid.resolution_m)
    return isinstance(plan, Plan)


def unsafe_ends(trips: Sequence[Trip], arrays: Mapping[str, np.ndarray], grid: Grid, radius_m: float,
                safe_threshold: float) -> list[dict]:
    """The starts and goals whose footprint touches a point the map does not call safe
    (S below ``safe_threshold``, or unknown): the CCD answers those ``start_lethal`` /
    ``goal_lethal``. Another robot standing there does not count (the map has no robots)."""
    s = np.asarray(arrays["S"], dtype=float)
    bad = dilate_disc(~(s >= safe_threshold), radius_m / grid.resolution_m)  # NaN compares False: unsafe
    out = []
    for t in trips:
        for end, (x, y) in (("start", t.start), ("goal", t.goal)):
            r, c = grid.point_index(x, y)
            if bad[int(r), int(c)]:
                out.append({"robot": t.robot_id, "end": end, "xy": [x, y]})
    return out


# ---- separation ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseTrack:
    """One robot's recorded positions: ``t_s`` (k,) seconds on a clock shared by all tracks."""

    robot_id: str
    radius_m: float
    t_s: np.ndarray
    xy: np.ndarray  # (k, 2) metres


@dataclass(frozen=True)
class Separation:
    """``separation``'s answer (metres; None where a robot never ran beside another)."""

    min_by_robot_m: dict[str, float | None]
    min_m: float | None
    closest: tuple[str, str] | None       # the pair at the minimum
    closest_t_s: float | None             # when (the tracks' clock)
    closest_xy: list[XY] = field(default_factory=list)  # where the two were then
    contact_pairs: list[tuple[str, str]] = field(default_factory=list)  # pairs that overlapped


def track_from_samples(robot_id: str, radius_m: float, samples: Sequence[Sequence[float]]) -> PoseTrack:
    """A track from ``[t, x, y]`` rows in any order (a repeated stamp keeps its first row)."""
    a = np.asarray(samples, dtype=float).reshape(-1, 3)
    t, first = np.unique(a[:, 0], return_index=True)
    return PoseTrack(robot_id, float(radius_m), t, a[first, 1:3])


def separation(tracks: Sequence[PoseTrack], dt_s: float) -> Separation:
    """Pairwise ``distance - r_i - r_j`` on one time grid of step ``dt_s``.

    Each track is interpolated linearly onto the grid inside its own span (first to last
    sample) and absent outside it, so two robots are compared only while both run.
    """
    if dt_s <= 0:
        raise ConfigError(f"dt_s must be > 0, got {dt_s}")
    live = [tr for tr in tracks if len(tr.t_s)]
    by_robot: dict[str, float | None] = {tr.robot_id: None for tr in tracks}
    if len(live) < 2:
        return Separation(by_robot, None, None, None)
    t0 = min(float(tr.t_s[0]) for tr in live)
    t1 = max(float(tr.t_s[-1]) for tr in live)
    grid_t = t0 + dt_s * np.arange(int(np.floor((t1 - t0) / dt_s)) + 1)
    # every sample time too, so a short track or a brief touch between grid steps is not missed
    grid_t = np.union1d(grid_t, np.concatenate([tr.t_s for tr in live]))
    xy = np.full((len(live), len(grid_t), 2), np.nan)
    for i, tr in enumerate(live):
        inside = (grid_t >= tr.t_s[0]) & (grid_t <= tr.t_s[-1])
        xy[i, inside, 0] = np.interp(grid_t[inside], tr.t_s, tr.xy[:, 0])
        xy[i, inside, 1] = np.interp(grid_t[inside], tr.t_s, tr.xy[:, 1])
    best: tuple[float, int, int, int] | None = None
    contacts = []
    for i in range(len(live)):
        for j in range(i + 1, len(live)):
            d = np.hypot(xy[i, :, 0] - xy[j, :, 0], xy[i, :, 1] - xy[j, :, 1]) - (live[i].radius_m + live[j].radius_m)
            if np.all(np.isnan(d)):
                continue
            k = int(np.nanargmin(d))
            dmin = float(d[k])
            for rid in (live[i].robot_id, live[j].robot_id):
                old = by_robot[rid]
                by_robot[rid] = dmin if old is None else min(old, dmin)
            if dmin < 0.0:
                contacts.append((live[i].robot_id, live[j].robot_id))
            if best is None or dmin < best[0]:
                best = (dmin, i, j, k)
    if best is None:
        return Separation(by_robot, None, None, None)
    dmin, i, j, k = best
    where = [(float(xy[i, k, 0]), float(xy[i, k, 1])), (float(xy[j, k, 0]), float(xy[j, k, 1]))]
    return Separation(by_robot, dmin, (live[i].robot_id, live[j].robot_id), float(grid_t[k]), where, contacts)


# ---- the table ----------------------------------------------------------------------------------
def _r(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(float(v), nd)


def hold_episodes(reasons: Sequence[str]) -> int:
    """Runs of consecutive ``wait`` / ``yield`` plans: the CCD renews a hold with a new plan
    while it lasts (the hold point moves), so ``waits`` counts plans and this counts holds."""
    runs, inside = 0, False
    for r in reasons:
        held = r in WAIT_REASONS
        runs += held and not inside
        inside = held
    return runs


def robot_row(trip: Trip, trace: Mapping, min_separation_m: float | None) -> dict:
    """One robot's row of the table (its trace: ``RunResult`` JSON of ``robot-client run``)."""
    reasons = [str(p[2]) for p in trace.get("plans", [])]
    arrived = bool(trace.get("arrived", False))
    return {
        "robot": trip.robot_id,
        "arrived": arrived,
        "distance_m": _r(trace.get("distance_m", 0.0)),
        "time_s": _r(trace.get("time_to_goal_s"), 2),
        "waits": sum(r in WAIT_REASONS for r in reasons),
        "holds": hold_episodes(reasons),
        "min_separation_m": _r(min_separation_m),
        "end": "arrived" if arrived else str(trace.get("status")),
        "wait_plans": reasons.count("wait"),
        "yield_plans": reasons.count("yield"),
        "plans": len(reasons),
        "keep_clear_stops": int(trace.get("keep_clear_stops", 0)),
        "status": trace.get("status"),
        "ended": trace.get("ended"),
        "start": list(trip.start),
        "goal": list(trip.goal),
        "swap_with": trip.swap_with,
    }


def fleet_row(rows: Sequence[Mapping], traces: Mapping[str, Mapping], sep: Separation) -> dict:
    """The fleet line: all arrived, makespan (last arrival after the first start), separation."""
    all_arrived = bool(rows) and all(r["arrived"] for r in rows)
    makespan = None
    starts = [float(tr["start_t"]) for tr in traces.values()]
    if all_arrived and starts:
        last = max(float(tr["start_t"]) + float(tr["time_to_goal_s"]) for tr in traces.values())
        makespan = last - min(starts)
    return {
        "robots": len(rows),
        "arrived": sum(bool(r["arrived"]) for r in rows),
        "all_arrived": all_arrived,
        "makespan_s": _r(makespan, 2),
        "min_separation_m": _r(sep.min_m),
        "closest_pair": list(sep.closest) if sep.closest else None,
        "contacts": len(sep.contact_pairs),
        "contact_pairs": [list(p) for p in sep.contact_pairs],
        "waits": sum(int(r["waits"]) for r in rows),
        "holds": sum(int(r["holds"]) for r in rows),
        "distance_m": _r(sum(float(r["distance_m"] or 0.0) for r in rows)),
    }


TABLE_COLUMNS = ("robot", "arrived", "distance_m", "time_s", "waits", "holds", "min_separation_m", "end")


def format_table(rows: Sequence[Mapping], fleet: Mapping) -> str:
    """The per-robot table and the fleet line, as printed."""
    cells = [list(TABLE_COLUMNS)] + [["-" if r[c] is None else str(r[c]) for c in TABLE_COLUMNS] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(TABLE_COLUMNS))]
    lines = [" | ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    sep = fleet["min_separation_m"]
    pair = f" ({'-'.join(fleet['closest_pair'])})" if fleet.get("closest_pair") else ""
    lines.append(
        f"fleet: {fleet['arrived']}/{fleet['robots']} arrived (all: {'yes' if fleet['all_arrived'] else 'no'}); "
        f"makespan {'-' if fleet['makespan_s'] is None else str(fleet['makespan_s']) + ' s'}; "
        f"min separation {'-' if sep is None else f'{sep} m'}{pair}; contacts {fleet['contacts']}"
        + (f" {fleet['contact_pairs']}" if fleet["contacts"] else ""))
    return "\n".join(lines)


# ---- the figure ---------------------------------------------------------------------------------
def plot_fleet(cfg: ScenarioConfig, trips: Sequence[Trip], traces: Mapping[str, Mapping], sep: Separation,
               path: Path, *, map_arrays: Mapping[str, np.ndarray] | None = None, title: str = "") -> None:
    """Every robot's trajectory over the floor: the final fuzzy map's S (light = safe) behind,
    the scenario's obstacles outlined (dashed: the timed ones, with their times), starts (o),
    goals (*), ends (square: arrived, X: not) and the two discs at the closest approach."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Polygon

    w, h = cfg.area.width_m, cfg.area.height_m
    fig = Figure(figsize=(9.0, 9.6), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 1)
    if map_arrays is not None and "S" in map_arrays:
        s = np.ma.masked_invalid(np.asarray(map_arrays["S"], dtype=float))
        ax.imshow(s, cmap="gray", vmin=0.0, vmax=1.0, extent=(0.0, w, 0.0, h), origin="upper",
                  interpolation="nearest", zorder=1, alpha=0.85)
    for ob in cfg.world.obstacles:
        timed = ob.appear_s is not None or ob.disappear_s is not None or ob.appear_when_robot_in_cell is not None
        style = {"fill": False, "ec": "tab:red", "lw": 1.3, "ls": "--" if timed else "-", "zorder": 4}
        patch: Patch
        if isinstance(ob.shape, CircleShape):
            cx, cy = ob.shape.center
            patch = Circle((cx, cy), ob.shape.radius, **style)
        else:
            v = shape_outline(ob.shape)
            patch = Polygon(v, closed=True, **style)
            cx, cy = float(v[:, 0].mean()), float(v[:, 1].mean())
        ax.add_patch(patch)
        if timed:
            when = (f"+{ob.appear_s:g} s" if ob.appear_s is not None else
                    f"cell {ob.appear_when_robot_in_cell}" if ob.appear_when_robot_in_cell else "")
            if ob.disappear_s is not None:
                when += f"..{ob.disappear_s:g} s"
            ax.text(cx, cy, f"{ob.id}\n{when}", fontsize=6, ha="center", va="center", color="tab:red", zorder=5)
    handles = []
    for k, trip in enumerate(trips):
        color = ROBOT_COLORS[k % len(ROBOT_COLORS)]
        trace = traces.get(trip.robot_id, {})
        traj = np.asarray(trace.get("trajectory", []), dtype=float).reshape(-1, 4)
        if traj.shape[0]:
            ax.plot(traj[:, 1], traj[:, 2], color=color, lw=1.5, zorder=7)
            arrived = bool(trace.get("arrived"))
            ax.plot(traj[-1, 1], traj[-1, 2], marker="s" if arrived else "X", ms=7, color=color,
                    mec="black", mew=0.6, zorder=9)
        ax.plot(*trip.start, marker="o", ms=8, mfc="white", mec=color, mew=1.8, zorder=8)
        ax.plot(*trip.goal, marker="*", ms=12, color=color, mec="black", mew=0.5, zorder=8)
        ax.text(trip.start[0], trip.start[1] + 0.22, trip.robot_id, fontsize=7, ha="center", color=color, zorder=10)
        waits = sum(str(p[2]) in WAIT_REASONS for p in trace.get("plans", []))
        state = "no trace" if not trace else ("arrived" if trace.get("arrived") else "not arrived")
        handles.append(Line2D([], [], color=color, lw=1.5,
                              label=f"{trip.robot_id}{' <-> ' + trip.swap_with if trip.swap_with else ''} "
                                    f"({state}, {waits} waits)"))
    if sep.closest is not None and sep.closest_xy:
        radius = {t.robot_id: cfg.robot.radius_m for t in trips}
        for rid, (x, y) in zip(sep.closest, sep.closest_xy):
            ax.add_patch(Circle((x, y), radius[rid], fill=False, ec="black", lw=1.0, ls=":", zorder=11))
        handles.append(Line2D([], [], ls=":", color="black",
                              label=f"closest approach {sep.min_m:.3f} m ({sep.closest[0]}-{sep.closest[1]})"))
    handles += [Line2D([], [], ls="none", marker="o", mfc="white", mec="black", label="start"),
                Line2D([], [], ls="none", marker="*", ms=10, color="grey", mec="black", label="goal"),
                Line2D([], [], ls="none", marker="s", color="grey", mec="black", label="end (arrived)"),
                Line2D([], [], ls="none", marker="X", color="grey", mec="black", label="end (not arrived)"),
                Line2D([], [], color="tab:red", label="obstacle (dashed: timed)")]
    ax.set_xlim(0.0, w)
    ax.set_ylim(0.0, h)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize=7, framealpha=0.9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)


# ---- the run ------------------------------------------------------------------------------------
class _Observer:
    """What the demo's own session hears: poses, the fleet's phases, world events."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.lock = threading.Lock()
        self.poses: dict[str, list[tuple[float, float, float]]] = {}
        self.fleet: FleetState | None = None
        self.phases: dict[str, list[tuple[float, str]]] = {}  # robot -> [(stamp, phase)] on change
        self.events: list[WorldEvent] = []
        self.bad_messages = 0

    def on_pose(self, key: str, payload: bytes) -> None:
        try:
            rid = self.keys.robot_of(key)
            pose = Pose.from_bytes(payload)
        except MessageError:  # counted, not fatal: the demo only watches
            with self.lock:
                self.bad_messages += 1
            return
        with self.lock:
            self.poses.setdefault(rid, []).append((pose.stamp, pose.x, pose.y))

    def on_fleet(self, key: str, payload: bytes) -> None:
        try:
            state = FleetState.from_bytes(payload)
        except MessageError:  # counted, not fatal: the demo only watches
            with self.lock:
                self.bad_messages += 1
            return
        with self.lock:
            self.fleet = state
            for r in state.robots:
                seen = self.phases.setdefault(r.id, [])
                if not seen or seen[-1][1] != str(r.phase):
                    seen.append((state.stamp, str(r.phase)))

    def on_event(self, key: str, payload: bytes) -> None:
        try:
            ev = WorldEvent.from_bytes(payload)
        except MessageError:  # counted, not fatal: the demo only watches
            with self.lock:
                self.bad_messages += 1
            return
        with self.lock:
            self.events.append(ev)

    def phase_counts(self, robot_ids: Sequence[str]) -> dict[str, int]:
        with self.lock:
            fleet = self.fleet
        known = {r.id: str(r.phase) for r in fleet.robots} if fleet else {}
        counts: dict[str, int] = {}
        for rid in robot_ids:
            ph = known.get(rid, "not joined")
            counts[ph] = counts.get(ph, 0) + 1
        return counts


def _log_tail(path: Path, n: int = 15) -> str:
    text = path.read_text(errors="replace") if path.exists() else ""
    return "\n".join(text.splitlines()[-n:]) or "(empty)"


def _check_alive(procs: Supervisor, when: str, logs: Path) -> None:
    for name in ("ccd", "nodes"):
        code = procs.returncode(name)
        if code is not None:
            raise FleetDemoFailed(f"{name} exited with status {code} {when}", logs / f"{name}.log")


def _wait_for_map(bus: Bus, cfg: ScenarioConfig, procs: Supervisor, logs: Path, timeout_s: float) -> None:
    """Until every sensor is alive and two windows of readings per sensor are in (as ``make demo``)."""
    n_sensors = len(scenario_sensors(cfg))
    need = 2 * cfg.aggregation.window_readings * n_sensors
    deadline = time.time() + timeout_s
    t_report = 0.0
    st = None
    while time.time() < deadline:
        _check_alive(procs, "while the map warmed up", logs)
        st = _status(bus, cfg)
        if st and st.sensors_alive == n_sensors and st.readings_applied >= need:
            _say(f"map warm: {st.sensors_alive} sensors, {st.readings_applied} readings, map v{st.map_version}")
            return
        if time.time() - t_report >= 2.0:
            _say("warming up: " + (f"{st.sensors_alive}/{n_sensors} sensors alive, "
                                   f"{st.readings_applied}/{need} readings applied" if st else "no CCD status yet"))
            t_report = time.time()
        time.sleep(0.3)
    raise FleetDemoFailed(f"the map did not warm up within {timeout_s:g} s (last status: "
                          f"{'none' if st is None else f'{st.sensors_alive}/{n_sensors} sensors, {st.readings_applied} readings'})",
                          logs / "ccd.log")


def _fetch_map(bus: Bus, keys: Keys, cfg: ScenarioConfig) -> dict[str, np.ndarray] | None:
    """The CCD's map arrays (``{p}/ccd/map``), None without a reply."""
    # the CCD may take up to ccd.query_reply_timeout_s to build the map reply
    replies = bus.get(keys.ccd_map, timeout_s=cfg.ccd.query_reply_timeout_s)
    if not replies:
        return None
    with np.load(io.BytesIO(replies[0][1])) as z:
        return {k: z[k] for k in z.files}


def run_fleet(config: str, cfg: ScenarioConfig, trips: Sequence[Trip], out: Path, *, duration_s: float,
              warmup_timeout_s: float) -> dict:
    """Start everything, drive the robots, end everything; the raw material of the report."""
    keys = Keys(cfg.network.prefix)
    logs, trace_dir = out / "logs", out / "traces"
    logs.mkdir(parents=True, exist_ok=True)
    trace_dir.mkdir(parents=True, exist_ok=True)
    for old in trace_dir.glob("*.json"):
        old.unlink()  # a trace left by an earlier run must not pass for this run's
    ep = free_endpoint()
    epoch = time.time()
    infra = Supervisor(stop_grace_s=STOP_GRACE_S, kind="demo process")
    robots = Supervisor(stop_grace_s=STOP_GRACE_S, kind="robot")
    obs = _Observer(keys)
    ids = [t.robot_id for t in trips]
    try:
        _say(f"starting ccd-server on {ep} and 2 sensor-node processes (logs in {logs})")
        infra.start("ccd", [sys.executable, "-m", "ccd_server.cli", "run", "--config", config, "--listen", ep,
                            "--no-baselines", "--report-s", "5"], log_path=logs / "ccd.log")
        infra.start("nodes", [sys.executable, "-m", "sensor_nodes.cli", "run", "--config", config, "--connect", ep,
                              "--nodes", "2", "--epoch", repr(epoch)], log_path=logs / "nodes.log")
        with Bus.open(cfg.network, connect=[ep]) as bus:
            bus.subscribe(keys.robot_pose_all, obs.on_pose)
            bus.subscribe(keys.ccd_fleet, obs.on_fleet)
            bus.subscribe(keys.world_events_all, obs.on_event)
            _wait_for_map(bus, cfg, infra, logs, warmup_timeout_s)
            warm_map = _fetch_map(bus, keys, cfg)
            unsafe = [] if warm_map is None else unsafe_ends(trips, warm_map, Grid.from_config(cfg.area),
                                                              cfg.robot.radius_m, cfg.planner.safe_threshold)
            for u in unsafe:
                _say(f"warning: {u['robot']}'s {u['end']} ({u['xy'][0]:.2f}, {u['xy'][1]:.2f}) is not safe on the "
                     f"warm map: the CCD will refuse it until the map clears there")
            _say(f"starting {len(trips)} robots ({sum(t.swap_with is not None for t in trips)} swap places)")
            t_robots = time.time()
            for t in trips:
                robots.start(t.robot_id, [
                    sys.executable, "-m", "robot_client.cli", "run", "--config", config, "--robot-id", t.robot_id,
                    "--connect", ep, "--start", f"{t.start[0]:.4f},{t.start[1]:.4f}",
                    "--goal", f"{t.goal[0]:.4f},{t.goal[1]:.4f}", "--radius-m", repr(cfg.robot.radius_m),
                    "--duration", repr(duration_s), "--stay", "--epoch", repr(epoch),
                    "--trace", str(trace_dir / f"{t.robot_id}.json")], log_path=logs / f"{t.robot_id}.log")
            ended = _drive(robots, infra, obs, ids, logs, deadline=t_robots + duration_s + START_SLACK_S)
            _say(f"ending the robots ({ended})")
            robots.stop()
            _check_traces(robots, ids, logs)
            _check_alive(infra, "during the run", logs)
            final_map = _fetch_map(bus, keys, cfg)
            final_status = _status(bus, cfg)
        traces = {rid: json.loads((trace_dir / f"{rid}.json").read_text()) for rid in ids}
        with obs.lock:
            poses = {rid: list(v) for rid, v in obs.poses.items()}
            events = list(obs.events)
            phases = {rid: list(v) for rid, v in obs.phases.items()}
        return {"traces": traces, "poses": poses, "events": events, "phases": phases, "map": final_map,
                "unsafe_ends": unsafe,
                "status": final_status, "t_robots": t_robots, "epoch": epoch, "ended": ended,
                "bad_messages": obs.bad_messages}
    finally:
        robots.stop()
        infra.stop()


def _drive(robots: Supervisor, infra: Supervisor, obs: _Observer, ids: Sequence[str], logs: Path,
           deadline: float) -> str:
    """Watch until every robot has arrived (the CCD's word) or its process ended, or the
    deadline; returns why it ended. A robot process that ended without a trace fails the run."""
    t0 = time.time()
    t_report = t0
    all_done_since: float | None = None
    while True:
        time.sleep(0.2)
        _check_alive(infra, "during the run", logs)
        _check_traces(robots, ids, logs)
        now = time.time()
        running = set(robots.running())
        if not running:
            return "every robot process ended"
        arrived = _arrived(obs)
        if all(rid in arrived or rid not in running for rid in ids):
            all_done_since = all_done_since or now
            if now - all_done_since >= ARRIVAL_GRACE_S:
                return "every robot arrived"
        else:
            all_done_since = None
        if now >= deadline:
            return "the watchdog's deadline passed"
        if now - t_report >= PROGRESS_EVERY_S:
            with obs.lock:
                n_poses = sum(len(v) for v in obs.poses.values())
            counts = obs.phase_counts(ids)
            summary = ", ".join(f"{n} {ph}" for ph, n in sorted(counts.items()))
            _say(f"+{now - t0:.0f} s: {summary}; {len(running)} robot processes running, {n_poses} poses heard")
            t_report = now


def _check_traces(robots: Supervisor, ids: Sequence[str], logs: Path) -> None:
    """A robot process that ended without writing its trace died (a clean end writes one)."""
    for rid in ids:
        code = robots.returncode(rid)
        if code is not None and not (logs.parent / "traces" / f"{rid}.json").exists():
            raise FleetDemoFailed(f"robot {rid} exited with status {code} and wrote no trace",
                                  logs / f"{rid}.log")


def _arrived(obs: _Observer) -> set[str]:
    with obs.lock:
        fleet = obs.fleet
    return {r.id for r in fleet.robots if r.phase == RobotPhase.ARRIVED} if fleet else set()


def report(cfg: ScenarioConfig, trips: Sequence[Trip], raw: Mapping) -> tuple[dict, Separation]:
    """The table, the fleet line and everything behind them, from ``run_fleet``'s material."""
    traces = raw["traces"]
    radius = {t.robot_id: cfg.robot.radius_m for t in trips}
    pose_tracks = [track_from_samples(rid, radius[rid], raw["poses"].get(rid, [])) for rid in radius]
    dt = 1.0 / cfg.robot.pose_rate_hz
    sep = separation(pose_tracks, dt)
    # the same measure from the traces (the robots' own steps): a cross-check of the recorded poses
    trace_tracks = [track_from_samples(rid, radius[rid], [[tr["start_t"] + p[0], p[1], p[2]] for p in tr["trajectory"]])
                    for rid, tr in traces.items()]
    sep_trace = separation(trace_tracks, dt)
    rows = [robot_row(t, traces[t.robot_id], sep.min_by_robot_m.get(t.robot_id)) for t in trips]
    for row in rows:
        row["poses_heard"] = len(raw["poses"].get(row["robot"], []))
    fleet = fleet_row(rows, traces, sep)
    fleet["min_separation_from_traces_m"] = _r(sep_trace.min_m)
    fleet["contacts_from_traces"] = len(sep_trace.contact_pairs)
    fleet["closest_at_s"] = None if sep.closest_t_s is None else _r(sep.closest_t_s - raw["t_robots"], 2)
    t_robots, epoch = raw["t_robots"], raw["epoch"]
    events: list[dict] = []
    for e in sorted(raw["events"], key=lambda e: e.stamp):
        if any(k["obstacle"] == e.obstacle_id and k["op"] == e.op and abs(k["scenario_t_s"] - e.scenario_t) < 1.0
               for k in events):
            continue  # every node process reports the same change, a round apart
        events.append({"obstacle": e.obstacle_id, "op": e.op, "scenario_t_s": _r(e.scenario_t, 2),
                       "after_robots_start_s": _r(e.stamp - t_robots, 2)})
    return {
        "table": rows, "fleet": fleet, "separation": asdict(sep),
        "world_events": events,
        "phases": {rid: [[_r(t - t_robots, 2), ph] for t, ph in v] for rid, v in raw["phases"].items()},
        "robots_started_after_epoch_s": _r(t_robots - epoch, 2),
        "unsafe_ends_on_warm_map": raw["unsafe_ends"],
        "ended": raw["ended"],
        "final_status": raw["status"].model_dump() if raw["status"] else None,
        "bad_messages": raw["bad_messages"],
        "traces": {rid: f"traces/{rid}.json" for rid in traces},
    }, sep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ccd_server.tools.fleet_demo", description=describe(__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--config", default="configs/fleet.toml", help="the scenario")
    ap.add_argument("--robots", type=int, default=10, help="how many robots cross the floor")
    ap.add_argument("--seed", type=int, default=0, help="seed of the trips (ring rotation, which pairs swap)")
    ap.add_argument("--duration-s", type=float, default=120.0, help="seconds each robot may drive")
    ap.add_argument("--warmup-timeout-s", type=float, default=120.0,
                    help="seconds the map may take to warm up (a cold machine first compiles the kernels)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="folder for the JSON, the figure, traces and logs")
    args = ap.parse_args(argv)
    setup_logging("WARNING")
    with exit_on_config_error():
        cfg = load_config(args.config)
        if args.duration_s <= 0:
            raise ConfigError(f"--duration-s must be > 0, got {args.duration_s}")
        trips = crossing_trips(cfg, args.robots, args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    for t in trips:
        _say(f"{t.robot_id}: ({t.start[0]:.2f}, {t.start[1]:.2f}) -> ({t.goal[0]:.2f}, {t.goal[1]:.2f})"
             + (f", swaps with {t.swap_with}" if t.swap_with else ""))

    def on_term(signum, frame):  # SIGTERM ends the demo like Ctrl-C: the finally blocks stop every child
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        raw = run_fleet(args.config, cfg, trips, out, duration_s=args.duration_s,
                        warmup_timeout_s=args.warmup_timeout_s)
    except FleetDemoFailed as err:
        print(f"error: {err}", file=sys.stderr)
        if err.log is not None and err.log.exists():
            print(f"--- {err.log} (last lines)\n{_log_tail(err.log)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted; every process the demo started was stopped", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    doc, sep = report(cfg, trips, raw)
    doc.update({"config": args.config, "seed": args.seed, "duration_s": args.duration_s,
                "robot_radius_m": cfg.robot.radius_m, "wall_s": round(time.time() - t0, 1)})
    print()
    print(format_table(doc["table"], doc["fleet"]))
    (out / "fleet_demo.json").write_text(json.dumps(doc, indent=1))
    f = doc["fleet"]
    plot_fleet(cfg, trips, raw["traces"], sep, out / "fleet_demo.png", map_arrays=raw["map"],
               title=f"{len(trips)} robots, seed {args.seed}: {f['arrived']}/{f['robots']} arrived, "
                     f"min separation {f['min_separation_m']} m, {f['contacts']} contacts")
    for e in doc["world_events"]:
        _say(f"world: {e['obstacle']} {e['op']} at scenario t {e['scenario_t_s']} s, "
             f"{e['after_robots_start_s']:+} s after the robots started")
    _say(f"figure: {out / 'fleet_demo.png'}")
    _say(f"done in {time.time() - t0:.1f} s; numbers in {out / 'fleet_demo.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
