"""Fleet coordination: ten robots on one floor, coordinated by the CCD against planned alone.

Set-up: ``configs/fleet.toml`` (10 m x 10 m, 5 cm raster, robots of 0.15 m at 0.5 m/s: a
one-lane corridor, two side passages, two aisle crossings, three scripted obstacles appearing
on the way). Each instance is ``ccd_server.tools.fleet_sim.random_instance``: ten random starts
and goals (clear of every obstacle, goals 1 m apart, trips of 3 m or more) and three random
boxes appearing at random times; the instance is kept only when every robot alone has a path
with everything present and the others parked at their goals. Every instance runs twice in
``simulate_fleet`` (simulated time, in process): **coordinated** (``fleet.enabled``: the fleet
layer schedules, holds and yields, every plan passes the separation guard) and **independent**
(``fleet.enabled`` false: every robot is planned alone, the other robots as discs in its map).

The simulator's map is the ground truth (S = 1 free, 0 inside an obstacle), handed to the
navigator the step an obstacle appears (never on a robot nor within its braking distance: the
simulator's obstacle rule): this measures coordination, not mapping. Robots and navigator step
every ``DT_S``, the fleet's own ``step_s`` (live robots report poses at 20 Hz; stepping at 0.1 s
halves the navigator's cost, which grows with the pose rate); a run ends when every robot has
arrived or at ``DURATION_S``. Robots are bodies without physics: an overlap is counted, not
prevented, so an independent robot that runs into another still arrives.

Measured per run: success (every robot at its goal, and no two overlapped on the way), the
smallest ``distance - r_i - r_j`` of any pair over the whole run (negative: overlap; the
coordinated fleet must never go below 0: the table reports it, nothing asserts it), overlap
episodes, makespan (last arrival), summed distance driven, ``wait`` / ``yield`` plans, time
standing still before arrival, obstacle contacts, and wall time: replanning per map change
(``map_changed`` + the ``due()`` after it: cost-field and D* Lite repairs of every robot, plus
the fleet round) and per step.
"""

from __future__ import annotations

import sys
import time

from common import ROOT, median, percentile, say, spread, table, target

NAME = "bench_fleet"
CONFIG = ROOT / "configs" / "fleet.toml"
N_ROBOTS = 10
N_INSTANCES = 20
N_INSTANCES_QUICK = 2
DURATION_S = 60.0
DT_S = 0.1
SEED = 100
MODES = (("coordinated", True), ("independent", False))


def _summary(run) -> dict:
    """The numbers of one run that go into results.json."""
    robots = run.robots
    return {
        "all_arrived": run.all_arrived, "arrived": sum(r.arrived for r in robots),
        "min_separation_m": run.min_separation_m, "collisions": run.collisions,
        "makespan_s": run.makespan_s, "sum_path_m": run.sum_path_m, "sim_time_s": run.sim_time_s,
        "wait_plans": sum(r.wait_plans for r in robots), "yield_plans": sum(r.yield_plans for r in robots),
        "no_path_plans": sum(r.no_path_plans for r in robots),
        "plans_received": sum(r.plans_received for r in robots),
        "stopped_s": sum(r.stopped_s for r in robots),
        "obstacle_contacts": sum(r.obstacle_contacts for r in robots),
        "min_obstacle_clearance_m": min(r.min_obstacle_clearance_m for r in robots),
        "replan_s": run.replan_s, "step_nav_s_p50": median(run.step_nav_s.tolist()),
        "step_nav_s_p95": percentile(run.step_nav_s.tolist(), 95),
        "step_nav_s_max": float(run.step_nav_s.max()) if run.steps else 0.0,
        "step_pose_s_total": float(run.step_pose_s.sum()), "step_due_s_total": float(run.step_due_s.sum()),
        "wall_s": run.wall_s,
        "robots": [{"id": r.robot_id, "start": r.start, "goal": r.goal, "arrived": r.arrived,
                    "time_to_goal_s": r.time_to_goal_s, "distance_m": r.distance_m, "wait_plans": r.wait_plans,
                    "yield_plans": r.yield_plans, "stopped_s": r.stopped_s, "plans_received": r.plans_received,
                    "final_distance_to_goal_m": r.final_distance_to_goal_m} for r in robots],
    }


def _warm_up(cfg, simulate_fleet) -> None:
    """Load every compiled kernel (numba cache) on a short two-robot run, untimed."""
    simulate_fleet(cfg, [(0.8, 0.8), (9.2, 0.8)], [(9.2, 0.8), (0.8, 0.8)], coordinated=True, duration_s=3.0, dt_s=DT_S)
    simulate_fleet(cfg, [(0.8, 0.8)], [(0.8, 3.0)], coordinated=False, duration_s=1.0, dt_s=DT_S)


def run(quick: bool) -> dict:
    from ccd_server.tools.fleet_sim import random_instance, simulate_fleet
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    n_inst = N_INSTANCES_QUICK if quick else N_INSTANCES
    _warm_up(cfg, simulate_fleet)
    say(NAME, f"{n_inst} random instances of {N_ROBOTS} robots on {CONFIG.name}, {DURATION_S:g} s each "
              f"at dt {DT_S:g} s, coordinated and independent")
    per: dict[str, list[dict]] = {m: [] for m, _ in MODES}
    seeds = []
    for k in range(n_inst):
        seed = SEED + k
        t = time.perf_counter()
        inst = random_instance(cfg, N_ROBOTS, seed)
        t_inst = time.perf_counter() - t
        seeds.append(seed)
        line = []
        for mode, coordinated in MODES:
            r = simulate_fleet(cfg, inst.starts, inst.goals, inst.obstacles, coordinated=coordinated, seed=seed,
                               duration_s=DURATION_S, dt_s=DT_S)
            s = _summary(r)
            s["seed"] = seed
            per[mode].append(s)
            mk = "-" if s["makespan_s"] is None else f"{s['makespan_s']:.1f} s"
            line.append(f"{mode} {s['arrived']}/{N_ROBOTS} arrived, makespan {mk}, min sep "
                        f"{s['min_separation_m']:+.3f} m, {s['collisions']} overlaps, wall {s['wall_s']:.1f} s")
        say(NAME, f"instance {k + 1}/{n_inst} (seed {seed}, drawn in {t_inst:.1f} s): " + "; ".join(line))
    return _report(quick, seeds, per)


def _ms(xs) -> list[float]:
    return [x * 1e3 for x in xs]


def _report(quick: bool, seeds: list[int], per: dict[str, list[dict]]) -> dict:
    co, ind = per["coordinated"], per["independent"]
    n = len(seeds)
    both = [i for i in range(n) if co[i]["all_arrived"] and ind[i]["all_arrived"]]

    def col(runs: list[dict]) -> list:
        ok = [r for r in runs if r["all_arrived"]]
        replan = _ms([x for r in runs for x in r["replan_s"]])
        steps50 = _ms([r["step_nav_s_p50"] for r in runs])
        seps = [r["min_separation_m"] for r in runs]
        return [
            f"{len(ok)}/{len(runs)}",
            f"{sum(r['all_arrived'] and r['collisions'] == 0 for r in runs)}/{len(runs)}",
            f"{sum(r['arrived'] for r in runs)}/{N_ROBOTS * len(runs)}",
            min(seps), median(seps),
            sum(r["collisions"] for r in runs), sum(r["collisions"] > 0 for r in runs),
            median([r["makespan_s"] for r in ok]),
            median([r["makespan_s"] for k, r in enumerate(runs) if k in both]),
            median([r["sum_path_m"] for k, r in enumerate(runs) if k in both]),
            median([r["wait_plans"] for r in runs]), median([r["yield_plans"] for r in runs]),
            median([r["stopped_s"] / N_ROBOTS for r in runs]),
            sum(r["obstacle_contacts"] for r in runs), min(r["min_obstacle_clearance_m"] for r in runs),
            len(replan), median(replan), percentile(replan, 95), max(replan) if replan else float("nan"),
            median(steps50), percentile(_ms([r["step_nav_s_p95"] for r in runs]), 50),
            median([r["wall_s"] for r in runs]), spread([r["wall_s"] for r in runs]),
        ]

    labels = ["instances with every robot arrived", "... and no two robots overlapping (a crash)", "robots arrived",
              "min separation - radii, worst instance (m)", "min separation - radii, median instance (m)",
              "robot overlaps (episodes)", "instances with an overlap",
              "makespan, median over its successful instances (s)",
              f"makespan, median over the {len(both)} instances both finished (s)",
              f"sum of path lengths, median over those {len(both)} (m)",
              "wait plans per instance (median)", "yield plans per instance (median)",
              "time stopped before arriving, per robot (median s)",
              "obstacle contacts (episodes, disc within radius - 5 cm)", "min obstacle clearance (m)",
              "map changes timed", "replanning per map change p50 (ms)", "replanning per map change p95 (ms)",
              "replanning per map change max (ms)", "navigator per step p50 (ms, median instance)",
              "navigator per step p95 (ms, median instance)", "wall per run (median s)", "wall per run (min..max s)"]
    c_col, i_col = col(co), col(ind)
    rows = [[lab, a, b] for lab, a, b in zip(labels, c_col, i_col)]
    pose_share = [r["step_pose_s_total"] / max(r["step_pose_s_total"] + r["step_due_s_total"], 1e-12) for r in co]
    notes = [
        f"{n} instances (seeds {seeds[0]}..{seeds[-1]}), {N_ROBOTS} robots, up to {DURATION_S:g} s simulated at "
        f"dt {DT_S:g} s; the map is the ground truth (coordination, not mapping, is measured)",
        "min separation is over every pair and the whole run, robots moving straight within a step; "
        "negative = two discs overlapped (robots have no physics here, an overlap is counted, not prevented)",
        "replanning per map change = Navigator.map_changed + the due() of the same step (every robot's "
        "cost-field and D* Lite repair, and in coordinated runs the fleet round)",
        f"the poses (Navigator.set_pose of every robot) take {median(pose_share):.0%} of the coordinated "
        "navigator's wall time per step, due() the rest (median instance)",
    ]
    inst_rows = []
    for k, seed in enumerate(seeds):
        a, b = co[k], ind[k]
        inst_rows.append([seed, f"{a['arrived']}/{N_ROBOTS}", a["min_separation_m"], a["collisions"],
                          a["makespan_s"] if a["makespan_s"] is not None else "-", a["wait_plans"], a["yield_plans"],
                          f"{b['arrived']}/{N_ROBOTS}", b["min_separation_m"], b["collisions"],
                          b["makespan_s"] if b["makespan_s"] is not None else "-"])
    tables = [
        table(f"Coordinated vs independent planning, {N_ROBOTS} robots on {CONFIG.name} ({n} random instances)",
              ["metric", "coordinated", "independent"], rows, notes),
        table("Per instance", ["seed", "coord. arrived", "coord. min sep (m)", "coord. overlaps",
                               "coord. makespan (s)", "waits", "yields", "indep. arrived", "indep. min sep (m)",
                               "indep. overlaps", "indep. makespan (s)"], inst_rows),
    ]
    def success(runs: list[dict]) -> float:
        """Every robot arrived and no two overlapped on the way (robots have no physics here)."""
        return sum(r["all_arrived"] and r["collisions"] == 0 for r in runs) / n

    co_success, ind_success = success(co), success(ind)
    replan_co = _ms([x for r in co for x in r["replan_s"]])
    targets = [
        target("coordinated: min separation - radii (worst instance)", min(r["min_separation_m"] for r in co),
               ">=", 0.0, "m"),
        target("coordinated: robot overlaps", sum(r["collisions"] for r in co), "==", 0),
        target("success rate (all arrive, no overlap): coordinated - independent", co_success - ind_success,
               ">=", 0.0),
        target("coordinated success rate (all arrive, no overlap)", co_success, ">=", 0.9),
        target("coordinated: replanning per map change p95", percentile(replan_co, 95), "<=", 50.0, "ms"),
        target("coordinated: wall per 10-robot run (median)", median([r["wall_s"] for r in co]), "<=", 10.0, "s"),
    ]
    return {"name": NAME, "title": "Fleet (coordinated vs independent planning, simulated)", "tables": tables,
            "targets": targets,
            "data": {"seeds": seeds, "n_robots": N_ROBOTS, "duration_s": DURATION_S, "dt_s": DT_S,
                     "coordinated": co, "independent": ind}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
