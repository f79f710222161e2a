"""How the map and the reroute time degrade over a lossy radio and with sonar crosstalk.

``python -m ccd_server.tools.wireless_study [--quick] [--seeds N] [--out DIR] [--publish]``

Simulated time, one process per case (``--jobs``), no network: the sensor nodes' own pieces
(``World``, ``SonarSimulator``, ``Crosstalk``, ``FiringSchedule``, ``RadioLink``; readings
encoded into the batches the nodes publish) feed the CCD's own ``MapCore``, which counts the
sequence gaps of lost batches as ``lost``, exactly as live. Per case (link loss x schedule x
crosstalk x seed), on ``configs/paper_dynamic.toml``:

1. rounds ``1 / nodes.rate_hz`` apart; each round the firing schedule's slot pings (all
   sensors with ``schedule = "none"``), crosstalk changes the first echoes when on, every
   node's batches go over its link (loss, ``--delay-s`` + U(0, ``--jitter-s``)) and reach the
   map when due; the map is evaluated at each round time, after the window expiry;
2. the scenario's walls (the pocket of the paper's second experiment) appear once the map is
   built (``--appear-s``, or when a sensor's window is full if that is later) with the robot
   standing in their trigger cell, 41 (the robot is not a body in the world: no robot echoes);
3. from then on every round: A* on the map's cost field (``CostField`` + ``astar``, as the
   fleet simulator's connectivity check) from the robot to the goal cell. A plan *avoids* when
   none of its raster points lies within the robot's radius of a true wall point. The **reroute
   time** is the time from the appearance to the first round from which every plan up to the
   horizon avoids (settled); a case not settled by the horizon is censored (reported as "> H");
4. at the horizon, map quality against the ground truth raster: false-safe share (obstacle
   points with S >= the safe threshold), false-unsafe share (free points with S below it) and
   the indeterminate share (I >= ``ccd.occupancy_unknown_i``, all points).

Writes ``wireless_study.json`` (every case and the summary), ``wireless_study.md`` (the table)
and ``wireless_study.png`` into ``--out``; ``--publish`` copies them to docs/figures/wireless/.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ccd_server.mapping.map_core import MapCore
from ccd_server.planning.costmap import CostField
from sensor_nodes.crosstalk import ConeOverlaps, Crosstalk
from sensor_nodes.firing_schedule import FiringSchedule, ScheduleKind
from sensor_nodes.radio_link import DelayLine, RadioLink
from sensor_nodes.routing import node_id_for, node_share
from sensor_nodes.sonar import SonarSimulator
from wsn_common.config import ScenarioConfig, load_config
from wsn_common.discs import dilate_disc
from wsn_common.errors import ConfigError, WsnError
from wsn_common.geometry import Grid, SensorArray, scenario_sensors
from wsn_common.gridsearch import Plan, astar, xy_to_rc
from wsn_common.protocol import SensorAnnouncement, SensorInfo, encode_readings
from wsn_common.world import World

DEFAULT_CONFIG = "configs/paper_dynamic.toml"
LOSSES = (0.0, 0.05, 0.10, 0.20, 0.30)
SCHEDULES = ("none", "colouring", "colouring_window")
"""``colouring_window``: the colouring with ``aggregation.window_s`` times the slots, so a sensor
still has as many readings in its window as at the full rate (its evidence also lives longer)."""
PUBLISH_DIR = Path("docs/figures/wireless")


@dataclass(frozen=True)
class Case:
    loss: float
    schedule: str
    crosstalk: bool
    seed: int


@dataclass(frozen=True)
class Setup:
    """What every case of one study shares (not part of a case's result)."""

    config_path: str
    appear_s: float
    horizon_s: float
    delay_s: float
    jitter_s: float
    n_nodes: int
    batch_size: int  # 0: a node's whole share per batch (the node's default)
    crosstalk_prob: float


def case_config(base: ScenarioConfig, case: Case, setup: Setup, appear_s: float) -> ScenarioConfig:
    """The scenario of one case: wireless switches set, the walls due at ``appear_s``."""
    wireless = base.wireless.model_copy(update={
        "crosstalk": case.crosstalk, "schedule": "none" if case.schedule == "none" else "colouring",
        "link_loss": case.loss, "crosstalk_prob": setup.crosstalk_prob,
        "link_delay_s": setup.delay_s, "link_jitter_s": setup.jitter_s, "seed": case.seed})
    obstacles = [o.model_copy(update={"appear_s": appear_s, "appear_when_robot_in_cell": None})
                 for o in base.world.obstacles]
    world = base.world.model_copy(update={"obstacles": obstacles, "seed": base.world.seed + case.seed})
    return base.model_copy(update={"wireless": wireless, "world": world})


def robot_cell(cfg: ScenarioConfig) -> int:
    """Where the robot stands when the walls appear: their trigger cell (the paper's 41), else
    the robot's start cell, else cell 1."""
    triggers = [o.appear_when_robot_in_cell for o in cfg.world.obstacles if o.appear_when_robot_in_cell]
    return triggers[0] if triggers else (cfg.robot.start_cell or 1)


def _announcement(node_id: str, sensors: SensorArray) -> SensorAnnouncement:
    return SensorAnnouncement(node_id=node_id, stamp=0.0, sensors=[
        SensorInfo(id=int(sensors.ids[i]), x_m=float(sensors.x_m[i]), y_m=float(sensors.y_m[i]),
                   heading_rad=float(sensors.heading_rad[i]),
                   aperture_deg=float(np.rad2deg(sensors.aperture_rad[i])),
                   max_range_m=float(sensors.max_range_m[i]))
        for i in range(len(sensors))])


class _SimNode:
    """One sensor node's simulated side: its share, sonar, crosstalk, link and sequence numbers."""

    def __init__(self, cfg: ScenarioConfig, index: int, n_nodes: int, sensors: SensorArray,
                 overlaps: ConeOverlaps) -> None:
        w = cfg.wireless
        self.node_id = node_id_for(index)
        self.share = node_share(len(sensors), n_nodes, index)
        self.sensors = sensors.subset(self.share)
        self.sonar = SonarSimulator(self.sensors, cfg.sensor_model, [cfg.world.seed, index])
        self.crosstalk = (Crosstalk(overlaps, self.share, w.crosstalk_prob, direct=w.crosstalk_direct,
                                    seed=[w.seed, index, 1]) if w.crosstalk else None)
        self.link = RadioLink(w.link_loss, w.link_delay_s, w.link_jitter_s, seed=[w.seed, index, 2])
        self.seq = np.zeros(len(self.sensors), dtype=np.int64)

    def round(self, geometry, firing: np.ndarray, t: float, batch_size: int) -> list[tuple[float, bytes]]:
        """This round's delivered batches with their arrival times."""
        fired = np.flatnonzero(firing[self.share])
        if fired.size == 0:
            return []
        xt = self.crosstalk
        echo = None if xt is None else (lambda true_m: xt.first_echo_m(true_m, firing, fired))
        readings = self.sonar.read(geometry, t, index=fired, first_echo=echo)
        sent = fired[readings.sent]
        ids, seqs = self.sensors.ids[sent], self.seq[sent]
        self.seq[sent] += 1
        ranges = readings.ranges[readings.sent]
        size = batch_size or max(sent.size, 1)
        payloads = [encode_readings(ids[k:k + size], seqs[k:k + size], np.full(ids[k:k + size].size, t),
                                    ranges[k:k + size]) for k in range(0, sent.size, size)]
        fate = self.link.send(len(payloads), t)
        return [(float(fate.arrival_s[k]), p) for k, p in enumerate(payloads) if fate.delivered[k]]


@lru_cache(maxsize=4)
def _shared(config_path: str) -> tuple[Grid, SensorArray, ConeOverlaps]:
    """The layout and its overlap graph, once per process (no case changes them)."""
    cfg = load_config(config_path)
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    return grid, sensors, ConeOverlaps.of(grid, sensors)


def run_case(case: Case, setup: Setup) -> dict:
    """One simulated run; a dict of plain numbers (JSON-ready)."""
    cpu0 = time.process_time()
    base = load_config(setup.config_path)
    grid, sensors, overlaps = _shared(setup.config_path)
    kind: ScheduleKind = "none" if case.schedule == "none" else "colouring"
    schedule = FiringSchedule.of(kind, overlaps, base.nodes.rate_hz)
    if case.schedule == "colouring_window":
        base = base.model_copy(update={"aggregation": base.aggregation.model_copy(
            update={"window_s": base.aggregation.window_s * schedule.n_slots})})
    agg = base.aggregation
    # the walls appear once the map is built: a window filled (or the warm-up, if longer)
    appear_s = max(setup.appear_s, min(agg.window_s, agg.window_readings / schedule.sensor_rate_hz))
    cfg = case_config(base, case, setup, appear_s)
    world = World(cfg.world, grid)
    nodes = [_SimNode(cfg, i, setup.n_nodes, sensors, overlaps) for i in range(setup.n_nodes)]
    core = MapCore(cfg, with_baselines=False)
    for node in nodes:
        core.on_node_alive(node.node_id)
        core.on_announcement(_announcement(node.node_id, node.sensors), node.node_id)
    line: DelayLine[tuple[str, bytes]] = DelayLine()
    period = 1.0 / cfg.nodes.rate_hz
    k_appear = int(np.ceil(appear_s / period - 1e-9))
    n_rounds = k_appear + int(round(setup.horizon_s / period)) + 1
    start = xy_to_rc(grid, *grid.cell_center(robot_cell(base)))
    goal_cell = cfg.robot.goal_cell or grid.n_cells
    goal = xy_to_rc(grid, *grid.cell_center(goal_cell))
    radius_pts = cfg.robot.radius_m / grid.resolution_m
    thr = cfg.planner.safe_threshold
    avoids: list[bool] = []
    plans_found = 0
    forbidden = np.zeros(grid.shape, dtype=bool)
    truth = np.zeros(grid.shape, dtype=np.uint8)
    for k in range(n_rounds):
        t = k * period
        if world.advance(t):
            truth = world.rasterize()
            forbidden = dilate_disc(truth.astype(bool), radius_pts)
            for node in nodes:
                if node.crosstalk is not None:
                    node.crosstalk.set_reflectors(truth)
        geometry = world.geometry()
        firing = schedule.firing(schedule.slot_at(t))
        for node in nodes:
            for arrival, payload in node.round(geometry, firing, t, setup.batch_size):
                line.push(arrival, (node.node_id, payload))
        due = line.pop_due(t + 1e-9)
        if due:
            core.on_batches(due)
        core.expire(t)
        if k >= k_appear:
            sets = core.map.sets()
            cost = CostField(grid.shape, grid.resolution_m, cfg.planner, cfg.robot.radius_m)
            cost.update(sets.S, sets.U, None)
            plan = astar(cost.weight, cost.lethal, start, goal, resolution_m=grid.resolution_m,
                         cost_tolerance=cfg.planner.waypoint_cost_tolerance)
            if isinstance(plan, Plan):
                plans_found += 1
                avoids.append(not forbidden[plan.path_rc[:, 0], plan.path_rc[:, 1]].any())
            else:
                avoids.append(False)
    bad = [i for i, a in enumerate(avoids) if not a]
    settled = 0 if not bad else (bad[-1] + 1 if bad[-1] + 1 < len(avoids) else None)
    first = next((i for i, a in enumerate(avoids) if a), None)
    sets = core.map.sets()
    occ = truth.astype(bool)
    c = core.counters
    expected = c.received + c.lost
    return {
        **asdict(case),
        "n_slots": schedule.n_slots,
        "sensor_rate_hz": schedule.sensor_rate_hz,
        "reroute_rounds": settled,
        "reroute_s": None if settled is None else (k_appear + settled) * period - appear_s,
        "appear_s": appear_s,
        "first_avoid_rounds": first,
        "plans_found_share": plans_found / max(len(avoids), 1),
        "false_safe": float(np.mean(sets.S[occ] >= thr)) if occ.any() else 0.0,
        "false_unsafe": float(np.mean(sets.S[~occ] < thr)),
        "indeterminate": float(np.mean(sets.I >= cfg.ccd.occupancy_unknown_i)),
        "readings_received": int(c.received),
        "readings_lost": int(c.lost),
        "lost_share": c.lost / expected if expected else 0.0,
        "readings_rejected": int(c.rejected),
        "crosstalk_readings": int(sum(n.crosstalk.heard for n in nodes if n.crosstalk is not None)),
        "rounds": n_rounds,
        "cpu_s": time.process_time() - cpu0,
    }


def _run_one(args: tuple[Case, Setup]) -> dict:
    return run_case(*args)


def _quantile(values: list[float | None], q: float) -> float | None:
    """Quantile of possibly censored values (None = beyond the horizon: +inf); None if inf."""
    a = np.array([np.inf if v is None else v for v in values], dtype=float)
    v = float(np.quantile(a, q, method="inverted_cdf"))
    return None if not np.isfinite(v) else v


def summarise(results: list[dict]) -> list[dict]:
    """One row per (loss, schedule, crosstalk): medians and p95 over the seeds."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["loss"], r["schedule"], r["crosstalk"]), []).append(r)
    rows = []
    for (loss, schedule, crosstalk), rs in sorted(groups.items(), key=lambda kv: (
            kv[0][0], SCHEDULES.index(kv[0][1]) if kv[0][1] in SCHEDULES else len(SCHEDULES), kv[0][2])):
        rows.append({
            "loss": loss, "schedule": schedule, "crosstalk": crosstalk, "seeds": len(rs),
            "n_slots": rs[0]["n_slots"], "sensor_rate_hz": rs[0]["sensor_rate_hz"],
            "reroute_s_median": _quantile([r["reroute_s"] for r in rs], 0.5),
            "reroute_s_p95": _quantile([r["reroute_s"] for r in rs], 0.95),
            "reroute_rounds_median": _quantile([r["reroute_rounds"] for r in rs], 0.5),
            "settled_share": float(np.mean([r["reroute_s"] is not None for r in rs])),
            **{f"{m}_median": float(np.median([r[m] for r in rs]))
               for m in ("false_safe", "false_unsafe", "indeterminate", "lost_share", "plans_found_share")},
        })
    return rows


def _fmt_s(v: float | None, horizon_s: float) -> str:
    return f"> {horizon_s:g}" if v is None else f"{v:.2f}"


def _fmt_rounds(v: float | None) -> str:
    return "" if v is None else f" ({v:.0f})"


def markdown(rows: list[dict], setup: Setup, meta: dict) -> str:
    lines = [
        f"Wireless study on `{setup.config_path}`: walls appear at {setup.appear_s:g} s, horizon "
        f"{setup.horizon_s:g} s after; link delay {setup.delay_s * 1e3:g} ms + U(0, {setup.jitter_s * 1e3:g}) ms; "
        f"{meta['seeds']} seeds; crosstalk_prob {meta['crosstalk_prob']:g}. Reroute: s from the appearance "
        "to a settled avoiding plan (median / p95, \"> H\" = not settled by the horizon). Map quality at "
        "the horizon (medians).",
        "",
        "| link loss | schedule | crosstalk | slots (per-sensor Hz) | lost (CCD count) | reroute median s (rounds) | reroute p95 s "
        "| settled | false-safe | false-unsafe | indeterminate |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['loss'] * 100:.0f} % | {r['schedule']} | {'on' if r['crosstalk'] else 'off'} "
            f"| {r['n_slots']} ({r['sensor_rate_hz']:.1f}) | {r['lost_share_median'] * 100:.1f} % "
            f"| {_fmt_s(r['reroute_s_median'], setup.horizon_s)}{_fmt_rounds(r['reroute_rounds_median'])} "
            f"| {_fmt_s(r['reroute_s_p95'], setup.horizon_s)} "
            f"| {r['settled_share'] * 100:.0f} % | {r['false_safe_median'] * 100:.1f} % "
            f"| {r['false_unsafe_median'] * 100:.1f} % | {r['indeterminate_median'] * 100:.1f} % |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], setup: Setup, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    styles = {("none", False): ("tab:blue", "-"), ("none", True): ("tab:red", "-"),
              ("colouring", False): ("tab:green", "--"), ("colouring", True): ("tab:olive", "--"),
              ("colouring_window", False): ("tab:purple", ":"), ("colouring_window", True): ("tab:pink", ":")}
    cap = setup.horizon_s * 1.05
    for (schedule, crosstalk), (colour, ls) in styles.items():
        rs = [r for r in rows if r["schedule"] == schedule and r["crosstalk"] == crosstalk]
        if not rs:
            continue
        loss = [100 * r["loss"] for r in rs]
        label = f"schedule {schedule}, crosstalk {'on' if crosstalk else 'off'}"
        med = [cap if r["reroute_s_median"] is None else r["reroute_s_median"] for r in rs]
        p95 = [cap if r["reroute_s_p95"] is None else r["reroute_s_p95"] for r in rs]
        axes[0].plot(loss, med, color=colour, ls=ls, marker="o", label=label)
        axes[0].fill_between(loss, med, p95, color=colour, alpha=0.12)
        axes[1].plot(loss, [100 * r["false_unsafe_median"] for r in rs], color=colour, ls=ls, marker="o", label=label)
        axes[2].plot(loss, [100 * r["indeterminate_median"] for r in rs], color=colour, ls=ls, marker="o", label=label)
    axes[0].axhline(setup.horizon_s, color="grey", lw=0.8, ls=":")
    axes[0].set_ylabel("reroute time, s (median; band to p95)")
    axes[0].text(0.0, setup.horizon_s, " not settled by the horizon", va="bottom", fontsize=7, color="grey")
    axes[1].set_ylabel("false-unsafe free points at the horizon, %")
    axes[2].set_ylabel("indeterminate points at the horizon, %")
    for ax in axes:
        ax.set_xlabel("link loss, %")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Lossy links and sonar crosstalk ({setup.config_path}; with a colouring, "
                 "crosstalk on and off coincide: no overlapping sensors ping together)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ccd_server.tools.wireless_study", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=DEFAULT_CONFIG)
    p.add_argument("--out", default="out/wireless")
    p.add_argument("--seeds", type=int, default=None, help="seeds per condition (default 8, --quick 2)")
    p.add_argument("--quick", action="store_true", help="2 seeds, losses 0 and 30 %%, a 3 s horizon")
    p.add_argument("--appear-s", type=float, default=2.0)
    p.add_argument("--horizon-s", type=float, default=None, help="default 6 (--quick 3)")
    p.add_argument("--delay-s", type=float, default=0.01)
    p.add_argument("--jitter-s", type=float, default=0.02)
    p.add_argument("--nodes", type=int, default=None, help="default nodes.count of the config")
    p.add_argument("--batch-size", type=int, default=0, help="readings per batch (0: a node's whole share)")
    p.add_argument("--crosstalk-prob", type=float, default=None, help="default wireless.crosstalk_prob of the config")
    p.add_argument("--losses", default=None, help="comma-separated link losses (default 0,0.05,0.1,0.2,0.3; --quick 0,0.3)")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--publish", action="store_true", help=f"copy the outputs to {PUBLISH_DIR}/")
    p.add_argument("--from-json", default=None, help="only redo the table and figure of an earlier run's JSON")
    args = p.parse_args(argv)
    if args.from_json is not None:
        return _replot(Path(args.from_json), Path(args.out), args.publish)
    try:
        base = load_config(args.config)
        seeds = args.seeds if args.seeds is not None else (2 if args.quick else 8)
        horizon = args.horizon_s if args.horizon_s is not None else (3.0 if args.quick else 6.0)
        if seeds < 1 or horizon <= 0 or args.appear_s < 0 or args.jobs < 1 or args.batch_size < 0:
            raise ConfigError("--seeds, --horizon-s and --jobs must be positive, --appear-s and --batch-size >= 0")
        if args.delay_s < 0 or args.jitter_s < 0:
            raise ConfigError("--delay-s and --jitter-s must be >= 0")
        xt_prob = base.wireless.crosstalk_prob if args.crosstalk_prob is None else args.crosstalk_prob
        if not 0 <= xt_prob <= 1:
            raise ConfigError("--crosstalk-prob must be in [0, 1]")
        setup = Setup(args.config, args.appear_s, horizon, args.delay_s, args.jitter_s,
                      args.nodes or base.nodes.count, args.batch_size, xt_prob)
        if setup.n_nodes < 1:
            raise ConfigError("--nodes must be >= 1")
        losses = _losses(args.losses) if args.losses else ((0.0, 0.30) if args.quick else LOSSES)
        cases = [Case(loss, sched, xt, seed) for loss in losses for sched in SCHEDULES
                 for xt in (False, True) for seed in range(seeds)]
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if args.jobs == 1:
            results = [run_case(c, setup) for c in cases]
        else:
            with ProcessPoolExecutor(max_workers=args.jobs) as pool:
                results = list(pool.map(_run_one, [(c, setup) for c in cases]))
        wall_s = time.perf_counter() - t0
    except (WsnError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    meta = {"config": args.config, "seeds": seeds, "wall_s": wall_s, "jobs": args.jobs,
            "cpu_s": float(sum(r["cpu_s"] for r in results)), "crosstalk_prob": setup.crosstalk_prob,
            "setup": asdict(setup)}
    _write(out, meta, results, setup)
    print(f"{len(cases)} cases in {wall_s:.1f} s wall ({meta['cpu_s']:.1f} s CPU, {args.jobs} jobs); "
          f"outputs in {out}/")
    if args.publish:
        _publish(out)
    return 0


def _losses(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--losses {text!r}: not comma-separated numbers") from None
    if not all(0 <= v <= 1 for v in values):
        raise ConfigError("--losses must lie in [0, 1]")
    return values


def _write(out: Path, meta: dict, results: list[dict], setup: Setup) -> None:
    rows = summarise(results)
    (out / "wireless_study.json").write_text(json.dumps({"meta": meta, "summary": rows, "cases": results},
                                                        indent=1), encoding="utf-8")
    (out / "wireless_study.md").write_text(markdown(rows, setup, meta), encoding="utf-8")
    figure(rows, setup, out / "wireless_study.png")
    print(markdown(rows, setup, meta))


def _publish(out: Path) -> None:
    PUBLISH_DIR.mkdir(parents=True, exist_ok=True)
    for name in ("wireless_study.json", "wireless_study.md", "wireless_study.png"):
        shutil.copy(out / name, PUBLISH_DIR / name)
    print(f"published to {PUBLISH_DIR}/")


def _replot(path: Path, out: Path, publish: bool) -> int:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        setup = Setup(**data["meta"]["setup"])
        out.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"error: {path}: not a wireless study JSON ({err})", file=sys.stderr)
        return 2
    _write(out, data["meta"], data["cases"], setup)
    if publish:
        _publish(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
