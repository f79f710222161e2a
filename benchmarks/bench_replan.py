"""Replanning: incremental D* Lite repair against planning from scratch, on a real fuzzy map.

Set-up: a 25 m x 25 m area at 2.5 cm (1000 x 1000 raster) with the paper's ``cell_corners``
layout (40,000 sensors) and random boxes; ``window_readings`` rounds of simulated readings
build the fuzzy map, and ``CostField`` turns its S and U into lethal points and weights for the
default robot (radius 0.08 m). The robot plans from near one corner to near the opposite one
and walks the whole way; the events are spread evenly over the journey.

Each event: the robot walks its step along the current plan, a box of ``BOX_M`` appears
``AHEAD_PTS`` points ahead on that plan, and every sensor whose cone reaches it sends
``window_readings`` new readings in one burst, applied to the ``FuzzyMap`` in one call: the
obstacle's whole effect on the map (its sensors' windows then hold only readings that see it)
as one map change, the largest repair one obstacle can cause. Timed as **repair** is exactly
what the CCD does with that map change: ``CostField.update`` on the dirty region (S and U of the region already
extracted, timed apart as "map sets"), ``IncrementalPlanner.update`` with the changed points and
``IncrementalPlanner.plan`` from the robot's position. Then the box is removed and its sensors
refill their windows (untimed), so every event starts from the same world.

From scratch on the same costs: our ``astar`` (numba, the same graph; its cost is the optimum
every repair must equal, rel 1e-9), ``pyastar2d`` (C++ A*) and ``scipy.sparse.csgraph.dijkstra``
on the same 8-connected graph (edge = length x mean end weight, no corner cutting; its distance
must equal the optimum too). pyastar2d has a different cost model -- node weights (a move costs
the weight of the cell entered) and its own diagonal rule -- so it is a timing comparison only;
its path is priced on our graph for information.

The repair is broken down by wrapping the calls ``wsn_common.gridsearch.dstar_lite`` makes into
its compiled kernels (``_dsl_touch``, ``_dsl_compute``, ``extract_path``, ``make_plan``) with
timers when they exist.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict

import numpy as np

from common import median, percentile, say, spread, table, target, timed

NAME = "bench_replan"
AREA_M = 25.0
RES_M = 0.025
CELL_M = 0.25
N_BOXES = 150
BOX_RANGE_M = (0.2, 1.0)
CLEAR_M = 1.0           # no random box this close to the start or the goal
AHEAD_PTS = 40          # the new obstacle appears this many raster points ahead on the plan
BOX_M = 0.2             # side of the obstacle that appears
TAIL_PTS = 20           # the box must leave this much path behind it (not on the goal)
REL_TOL = 1e-9
WINDOW = 20             # readings per sensor window in the default AggregationConfig (checked in run)
SEED = 11
_KERNELS = ("_dsl_touch", "_dsl_compute", "extract_path", "make_plan")


def _scenario():
    from wsn_common.config import AreaConfig, ScenarioConfig

    return ScenarioConfig(area=AreaConfig(width_m=AREA_M, height_m=AREA_M, cell_m=CELL_M, resolution_m=RES_M))


def _boxes(rng: np.random.Generator, keep_clear: list[tuple[float, float]]) -> list[dict]:
    out = []
    while len(out) < N_BOXES:
        x, y = rng.uniform(0.0, AREA_M - BOX_RANGE_M[1], 2)
        w, h = rng.uniform(*BOX_RANGE_M, 2)
        if any(x - CLEAR_M < px < x + w + CLEAR_M and y - CLEAR_M < py < y + h + CLEAR_M for px, py in keep_clear):
            continue
        out.append({"id": f"box{len(out)}", "shape": {"type": "rect", "min": [x, y], "max": [x + w, y + h]}})
    return out


def scipy_graph(weight: np.ndarray, lethal: np.ndarray, res: float):
    """The planner's graph as a scipy CSR matrix, each undirected edge stored once."""
    from scipy.sparse import csr_matrix

    rows, cols = weight.shape
    flat = np.arange(rows * cols).reshape(rows, cols)
    src, dst, cost = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r1 = rows - dr
        c0, c1 = max(0, -dc), cols - max(0, dc)
        a = (slice(0, r1), slice(c0, c1))
        b = (slice(dr, r1 + dr), slice(c0 + dc, c1 + dc))
        ok = ~lethal[a] & ~lethal[b]
        length = res
        if dr and dc:  # no corner cutting: both orthogonal side points must be free
            ok &= ~lethal[(slice(0, r1), slice(c0 + dc, c1 + dc))] & ~lethal[(slice(dr, r1 + dr), slice(c0, c1))]
            length = res * np.sqrt(2.0)
        src.append(flat[a][ok])
        dst.append(flat[b][ok])
        cost.append(length * (weight[a][ok] + weight[b][ok]) * 0.5)
    n = rows * cols
    return csr_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n))


def _free_near(lethal: np.ndarray, rc: tuple[int, int]) -> tuple[int, int]:
    """The non-lethal point nearest ``rc``."""
    free = np.argwhere(~lethal)
    k = int(np.argmin(np.sum((free - np.asarray(rc)) ** 2, axis=1)))
    return int(free[k, 0]), int(free[k, 1])


def _warm_up(IncrementalPlanner, astar, pyastar2d) -> None:
    """Load every compiled kernel once on a tiny raster (the numba cache loads on first call)."""
    w = np.ones((16, 16))
    lethal = np.zeros((16, 16), dtype=bool)
    p = IncrementalPlanner(w, lethal, (15, 15))
    p.plan((0, 0))
    lethal[8, :12] = True
    p.update(np.flatnonzero(lethal), w, lethal)
    p.plan((1, 1))
    astar(w, lethal, (0, 0), (15, 15))
    pyastar2d.astar_path(np.ones((16, 16), dtype=np.float32), (0, 0), (15, 15), allow_diagonal=True)


class KernelTimers:
    """Wraps the kernel calls of the D* Lite module with timers (seconds summed per name)."""

    def __init__(self, module) -> None:
        self.module = module
        self.acc: dict[str, float] = defaultdict(float)
        self.names = [n for n in _KERNELS if hasattr(module, n)]
        self._orig = {n: getattr(module, n) for n in self.names}
        for n in self.names:
            setattr(module, n, self._wrap(n, self._orig[n]))

    def _wrap(self, name, fn):
        acc = self.acc

        def timed_kernel(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                acc[name] += time.perf_counter() - t
        return timed_kernel

    def take(self) -> dict[str, float]:
        out = dict(self.acc)
        self.acc.clear()
        return out

    def restore(self) -> None:
        for n, f in self._orig.items():
            setattr(self.module, n, f)


def run(quick: bool) -> dict:
    import pyastar2d
    from scipy.sparse.csgraph import dijkstra

    import wsn_common.gridsearch.dstar_lite as planner_module
    from wsn_common.config import WorldConfig
    from ccd_server.planning.costmap import CostField
    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors
    from wsn_common.gridsearch import IncrementalPlanner, Plan, astar, path_cost
    from wsn_common.cone_geometry import first_hit_distance
    from sensor_nodes.sonar import SonarSimulator
    from wsn_common.world import World

    n_events = 8 if quick else 40
    if _scenario().aggregation.window_readings != WINDOW:
        raise RuntimeError("WINDOW must match AggregationConfig.window_readings")
    scipy_every = 4 if quick else 8
    rng = np.random.default_rng(SEED)
    cfg = _scenario()
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    start_xy, goal_xy = (1.0, AREA_M - 1.0), (AREA_M - 1.0, 1.0)
    world = World(WorldConfig.model_validate({"obstacles": _boxes(rng, [start_xy, goal_xy])}), grid)
    sim = SonarSimulator(sensors, cfg.sensor_model, SEED)
    say(NAME, f"building the fuzzy map: {grid.shape[0]}x{grid.shape[1]} raster, {len(sensors):,} sensors, "
              f"{N_BOXES} random boxes, {cfg.aggregation.window_readings} rounds")
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    idx = np.arange(len(sensors), dtype=np.int64)
    period = 1.0 / cfg.nodes.rate_hz
    geo = world.geometry()
    warm = cfg.aggregation.window_readings
    for k in range(warm):
        fmap.apply(idx, sim.read(geo).ranges, np.full(idx.size, k * period))
    stamp = warm * period  # every event reading: the next round (no window expires meanwhile)
    sets = fmap.sets()
    S, U = sets.S.copy(), sets.U.copy()
    cost = CostField(grid.shape, RES_M, cfg.planner, cfg.robot.radius_m)
    t_full, _ = timed(lambda: cost.update(S, U, None))
    lethal_frac = float(cost.lethal.mean())
    start = _free_near(cost.lethal, grid.point_index(*start_xy))
    ends = [_free_near(cost.lethal, grid.point_index(*goal_xy)), start]

    _warm_up(IncrementalPlanner, astar, pyastar2d)
    goal = ends[0]
    planner = IncrementalPlanner(cost.weight, cost.lethal, goal, resolution_m=RES_M)
    t_init, plan = timed(lambda: planner.plan(start))
    if not isinstance(plan, Plan):
        raise RuntimeError(f"no initial path: {plan}")
    step = max(1, (len(plan.path_rc) - AHEAD_PTS - TAIL_PTS) // (n_events + 1))
    say(NAME, f"map ready: {lethal_frac:.1%} of the raster lethal; full cost field {t_full * 1e3:.0f} ms; "
              f"initial D* Lite search {t_init * 1e3:.0f} ms, path of {len(plan.path_rc)} points; "
              f"the robot walks {step} points between events")

    ev: dict[str, list] = defaultdict(list)
    mismatches, scipy_mismatch, closed = [], [], []
    regoals = 0
    path, robot_i = plan.path_rc, 0
    half = BOX_M / 2
    timers = KernelTimers(planner_module)
    k = -1
    try:
        while len(ev["repair"]) < n_events and k < 3 * n_events:
            k += 1
            robot_i = min(robot_i + step, len(path) - 1)
            if len(path) - robot_i < AHEAD_PTS + TAIL_PTS:  # at the goal: turn round (new planner, untimed)
                robot = tuple(int(v) for v in path[robot_i])
                regoals += 1
                goal = ends[regoals % 2]
                planner = IncrementalPlanner(cost.weight, cost.lethal, goal, resolution_m=RES_M)
                plan = planner.plan(robot)
                path, robot_i = plan.path_rc, 0
            robot = tuple(int(v) for v in path[robot_i])
            cx, cy = grid.point_xy(*path[robot_i + AHEAD_PTS])
            box = {"type": "rect", "min": [cx - half, cy - half], "max": [cx + half, cy + half]}
            world.add(f"event{k}", box)
            geo = world.geometry()
            near = np.flatnonzero(np.hypot(sensors.x_m - cx, sensors.y_m - cy)
                                  <= sensors.max_range_m + half * np.sqrt(2.0))
            alone = World(WorldConfig(), grid)
            alone.add("box", box)
            n_see = int(np.isfinite(first_hit_distance(sensors.subset(near), alone.geometry())).sum())
            burst = [sim.read(geo, index=near).ranges for _ in range(cfg.aggregation.window_readings)]
            b_idx = np.tile(near, len(burst))
            b_rng = np.concatenate(burst)
            t_apply, region = timed(lambda: fmap.apply(b_idx, b_rng, np.full(b_idx.size, stamp)))
            t_sets, sub = timed(lambda: fmap.sets(region))
            S[region.slices], U[region.slices] = sub.S, sub.U
            old_rest = path[robot_i:]

            # ---- the timed repair ----
            timers.take()
            t_cu, changed = timed(lambda: cost.update(S, U, region))
            t_pu, _ = timed(lambda: planner.update(changed, cost.weight, cost.lethal))
            t_pl, new = timed(lambda: planner.plan(robot))
            kern = timers.take()

            def take_away() -> Plan:
                """Remove the box, let its sensors refill their windows (untimed); the new plan."""
                nonlocal region
                world.remove(f"event{k}")
                g2 = world.geometry()
                refill = np.concatenate([sim.read(g2, index=near).ranges
                                         for _ in range(cfg.aggregation.window_readings)])
                region = region.union(fmap.apply(b_idx, refill, np.full(b_idx.size, stamp)))
                s2 = fmap.sets(region)
                S[region.slices], U[region.slices] = s2.S, s2.U
                planner.update(cost.update(S, U, region), cost.weight, cost.lethal)
                out = planner.plan(robot)
                if not isinstance(out, Plan):
                    raise RuntimeError(f"event {k}: no path even after the box left ({out})")
                return out

            if not isinstance(new, Plan):  # the box closed every way: A* must agree
                fresh = astar(cost.weight, cost.lethal, robot, goal, resolution_m=RES_M)
                closed.append({"event": k, "reason": new.reason, "repair_s": t_cu + t_pu + t_pl,
                               "expanded": new.expanded, "astar_agrees": not isinstance(fresh, Plan)})
                say(NAME, f"event {k}: the box closed every way ({new.reason}, {t_pl * 1e3:.0f} ms); removed it")
                plan = take_away()
                path, robot_i = plan.path_rc, 0
                continue

            # ---- from scratch, same costs ----
            t_a, fresh = timed(lambda: astar(cost.weight, cost.lethal, robot, goal, resolution_m=RES_M))
            if not isinstance(fresh, Plan) or abs(new.cost - fresh.cost) > REL_TOL * fresh.cost:
                mismatches.append((k, new.cost, getattr(fresh, "cost", None)))
            w32 = cost.weight.astype(np.float32)
            w32[cost.lethal] = np.inf
            t_py, py_path = timed(lambda: pyastar2d.astar_path(w32, robot, goal, allow_diagonal=True))
            if py_path is not None:
                ev["py_cost_ratio"].append(path_cost(py_path, cost.weight, cost.lethal, RES_M) / fresh.cost)
            if len(ev["repair"]) % scipy_every == 0:
                t_g, graph = timed(lambda: scipy_graph(cost.weight, cost.lethal, RES_M))
                s_flat, g_flat = robot[0] * grid.shape[1] + robot[1], goal[0] * grid.shape[1] + goal[1]
                t_d, dist = timed(lambda: dijkstra(graph, directed=False, indices=s_flat))
                ev["scipy_graph"].append(t_g)
                ev["scipy_dijkstra"].append(t_d)
                if abs(dist[g_flat] - fresh.cost) > REL_TOL * fresh.cost:
                    scipy_mismatch.append((k, float(dist[g_flat]), fresh.cost))
            for key, v in (("repair", t_cu + t_pu + t_pl), ("cost_update", t_cu), ("planner_update", t_pu),
                           ("plan", t_pl), ("map_sets", t_sets), ("map_apply", t_apply), ("astar", t_a),
                           ("pyastar2d", t_py), ("expanded", new.expanded), ("changed", int(changed.size)),
                           ("blocked", bool(cost.lethal[old_rest[:, 0], old_rest[:, 1]].any())),
                           ("sensors", n_see), ("remaining_pts", len(new.path_rc)), ("astar_expanded", fresh.expanded)):
                ev[key].append(v)
            for name in timers.names:
                ev["k" + name].append(kern.get(name, 0.0))
            n = len(ev["repair"])
            if n % max(1, n_events // 8) == 0 or n == n_events:
                say(NAME, f"event {n}/{n_events}: repair {ev['repair'][-1] * 1e3:.2f} ms ({new.expanded} "
                          f"expanded, {changed.size} changed points); A* {t_a * 1e3:.0f} ms, "
                          f"pyastar2d {t_py * 1e3:.0f} ms; {len(new.path_rc)} points to go")
            plan = take_away()  # every event starts from the same world: one box at a time
            path, robot_i = plan.path_rc, 0
    finally:
        timers.restore()
    return _report(quick, n_events, ev, mismatches, scipy_mismatch, closed, regoals, step, t_init, t_full,
                   lethal_frac, timers.names)


def _report(quick, n_events, ev, mismatches, scipy_mismatch, closed, regoals, step, t_init, t_full,
            lethal_frac, kernels) -> dict:
    ms = lambda key, sel=None: [v * 1e3 for i, v in enumerate(ev[key]) if sel is None or sel[i]]  # noqa: E731
    n_ev = len(ev["repair"])
    rep, py = median(ms("repair")), median(ms("pyastar2d"))

    def row(label, key, ratio=True, count=None):
        xs = ms(key)
        return [label, count or len(xs), median(xs), percentile(xs, 95), spread(xs),
                median(xs) / rep if ratio else "-"]

    rows = [row("incremental repair (cost field + D* Lite update + plan)", "repair"),
            row("  CostField.update (dirty region)", "cost_update", False),
            row("  IncrementalPlanner.update", "planner_update", False),
            row("  IncrementalPlanner.plan", "plan", False)]
    labels = {"_dsl_touch": "    in update: rhs of the changed points (_dsl_touch)",
              "_dsl_compute": "    in plan: D* Lite search (_dsl_compute)",
              "extract_path": "    in plan: path read-out (extract_path)",
              "make_plan": "    in plan: waypoints + packaging (make_plan)"}
    rows += [row(labels[n], "k" + n, False) for n in kernels if ev.get("k" + n)]
    rows += [row("our astar from scratch (numba)", "astar"),
             row("pyastar2d from scratch (C++)", "pyastar2d"),
             row("scipy.sparse.csgraph.dijkstra (graph prebuilt)", "scipy_dijkstra"),
             row("  scipy graph construction (numpy, not in the row above)", "scipy_graph", False)]
    far = [r >= median(ev["remaining_pts"]) for r in ev["remaining_pts"]]
    near = [not f for f in far]
    by_dist = []
    for label, sel in (("farther half of the events", far), ("nearer half of the events", near)):
        r, p = median(ms("repair", sel)), median(ms("pyastar2d", sel))
        by_dist.append([label, sum(sel), median([x for x, s in zip(ev["remaining_pts"], sel) if s]),
                        r, p, median(ms("astar", sel)), p / r])
    notes = [
        f"{n_ev} events over the robot's whole journey ({step} raster points between events, {regoals} "
        f"turn-rounds at the goal); the old path was blocked in {sum(ev['blocked'])} of them; "
        f"{median(ev['sensors']):.0f} sensors see each box (median)",
        f"D* Lite expanded {median(ev['expanded']):.0f} points per repair (median, max {max(ev['expanded'])}); "
        f"A* from scratch {median(ev['astar_expanded']):.0f}; {median(ev['changed']):.0f} cost points "
        f"changed per event (median)",
        f"not in the repair: applying the burst ({WINDOW} readings from each of those sensors) to the FuzzyMap "
        f"{median(ms('map_apply')):.2f} ms and "
        f"extracting S, U of the dirty region {median(ms('map_sets')):.2f} ms (medians)",
        f"repaired cost == fresh astar cost (rel {REL_TOL:g}) in {n_ev - len(mismatches)}/{n_ev} events; "
        f"scipy distance == astar cost in {len(ev['scipy_dijkstra']) - len(scipy_mismatch)}/{len(ev['scipy_dijkstra'])}",
        f"pyastar2d uses node weights (cost of the cell entered): timing only; its paths priced on our "
        f"graph cost {median(ev['py_cost_ratio']):.3f}x the optimum (median)",
        f"{len(closed)} further boxes closed every way to the goal and are not in the table (the repair "
        f"said 'no path', A* agreed in {sum(c['astar_agrees'] for c in closed)}/{len(closed)})",
        f"set-up, not timed above: initial full D* Lite search {t_init * 1e3:.0f} ms; full-raster "
        f"CostField {t_full * 1e3:.0f} ms",
    ]
    tables = [
        table(f"Replanning on a 1000 x 1000 fuzzy cost field ({lethal_frac:.0%} lethal); a {BOX_M} m box "
              f"appears {AHEAD_PTS * RES_M:g} m ahead on the path at each event",
              ["method", "events", "median ms", "p95 ms", "min..max ms", "x repair"], rows, notes),
        table("By distance left to the goal (from-scratch planners get cheaper near the goal)",
              ["events", "n", "path points left (median)", "repair ms", "pyastar2d ms", "astar ms",
               "pyastar2d / repair"], by_dist),
    ]
    targets = [
        target("median incremental repair", rep, "<=", 5.0, "ms"),
        target("pyastar2d from scratch / repair (medians)", py / rep, ">=", 10.0, "x"),
        target("repaired cost != fresh astar cost (events)", len(mismatches), "==", 0),
        target("scipy dijkstra distance != astar cost (events)", len(scipy_mismatch), "==", 0),
        target("'no path' answers A* disagrees with", sum(not c["astar_agrees"] for c in closed), "==", 0),
        target("events measured", n_ev, ">=", n_events if quick else 30),
    ]
    return {"name": NAME, "title": "Replanning (D* Lite repair vs from-scratch planners)", "tables": tables,
            "targets": targets,
            "data": {"events": dict(ev), "closed": closed, "mismatches": mismatches,
                     "scipy_mismatches": scipy_mismatch, "initial_search_s": t_init, "full_cost_field_s": t_full,
                     "lethal_fraction": lethal_frac, "regoals": regoals, "step_pts": step}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
