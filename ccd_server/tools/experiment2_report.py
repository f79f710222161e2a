"""``ccd-server experiment2``: the paper's second experiment as statistics.

Every layout of ``experiment2_layouts`` x every seed x every mode of ``experiment2`` (the CCD
planning on the fuzzy map, on the binary occupancy grid, on the log-odds grid, and the
local-only robot) is one simulated run (``experiment2.simulate``); the four modes of a
(layout, seed) pair see the same walls, appearing at the same place of the trip, and the same
sonar noise seed (paired runs). Runs go to ``--workers`` spawned processes; each prints one
progress line. Written under ``--out``: ``experiment2.json`` (every run with its trajectory,
and the summaries), ``experiment2.md`` (the table), ``experiment2.png`` (the metrics with 95 %
intervals per layout and mode) and ``experiment2_trajectories.png`` (seed 0's runs).
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ccd_server.tools.experiment2 import MODES, RunSettings, simulate
from ccd_server.tools.experiment2_layouts import LAYOUTS, draw
from ccd_server.tools.experiment2_stats import summarise
from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError
from wsn_common.io.cli import add_command, add_common_options, load_scenario

DEFAULT_OUT = Path("out") / "experiment2"
DEFAULT_CONFIG = "configs/paper_dynamic.toml"
QUICK_SEEDS = 3
MODE_LABEL = {"global_fuzzy": "global, fuzzy map", "global_binary": "global, binary grid",
              "global_logodds": "global, log-odds grid", "local_only": "local-only (0.5 m)"}
MODE_COLOR = {"global_fuzzy": "tab:blue", "global_binary": "tab:red", "global_logodds": "tab:green",
              "local_only": "tab:orange"}


def _one(job: tuple[ScenarioConfig, str, int, str, RunSettings]) -> dict:
    cfg, layout, seed, mode, settings = job
    return simulate(cfg, draw(layout, seed), mode, settings).to_dict()


def run_experiment(cfg: ScenarioConfig, layouts: Sequence[str], seeds: int, modes: Sequence[str] = MODES,
                   settings: RunSettings = RunSettings(), workers: int = 2,
                   progress: Callable[[int, int, dict], None] | None = None) -> dict:
    """Every run and the summaries per (layout, mode) and per mode over all layouts."""
    for lay in layouts:
        draw(lay, 0)  # ConfigError for an unknown layout
    for m in modes:
        if m not in MODES:
            raise ConfigError(f"unknown mode {m!r}; choose from {', '.join(MODES)}")
    if seeds < 1 or workers < 1:
        raise ConfigError("--seeds and --workers must be >= 1")
    jobs = [(cfg, lay, s, m, settings) for lay in layouts for s in range(seeds) for m in modes]
    wall0, cpu0 = time.perf_counter(), time.process_time()
    runs: list[dict] = []
    if workers == 1:
        for k, job in enumerate(jobs):
            runs.append(_one(job))
            if progress is not None:
                progress(k + 1, len(jobs), runs[-1])
    else:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for k, r in enumerate(pool.map(_one, jobs)):
                runs.append(r)
                if progress is not None:
                    progress(k + 1, len(jobs), r)
    summary: dict[str, dict[str, dict]] = {}
    for i, lay in enumerate(layouts):
        summary[lay] = {m: summarise([r for r in runs if r["layout"] == lay and r["mode"] == m], seed=100 * i + j)
                        for j, m in enumerate(modes)}
    summary["all"] = {m: summarise([r for r in runs if r["mode"] == m], seed=10_000 + j) for j, m in enumerate(modes)}
    return {
        "conditions": {
            "config": cfg.name, "layouts": list(layouts), "seeds": seeds, "modes": list(modes),
            "dt_s": 1.0 / cfg.nodes.rate_hz, "warmup_s": settings.warmup_s, "duration_s": settings.duration_s,
            "delivery_delay_s": settings.delivery_delay_s, "workers": workers,
            "wall_s": round(time.perf_counter() - wall0, 1),
            "run_cpu_s": round(sum(r["cpu_s"] for r in runs), 1),
            "main_cpu_s": round(time.process_time() - cpu0, 1),
        },
        "summary": summary,
        "runs": runs,
    }


def _ci(stat: dict, fmt: str = "{:.2f}") -> str:
    if stat["mean"] is None:
        return "-"
    lo, hi = stat["ci95"]
    return f"{fmt.format(stat['mean'])} [{fmt.format(lo)}, {fmt.format(hi)}]"


def markdown_table(result: dict) -> str:
    """The README table: one row per layout and mode, then the pooled rows."""
    head = ("| layout | mode | arrived | success rate [95 % CI] | path length m [95 % CI] | "
            "time to goal s [95 % CI] | in the pocket m [95 % CI] | entered an obstacle |\n"
            "|---|---|---|---|---|---|---|---|\n")
    rows = []
    for lay, per_mode in result["summary"].items():
        for m, s in per_mode.items():
            lo, hi = s["success_ci95"]
            rows.append(f"| {lay} | {m} | {s['arrived']}/{s['runs']} | {s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | "
                        f"{_ci(s['path_length_m'])} | {_ci(s['time_to_goal_s'], '{:.1f}')} | "
                        f"{_ci(s['pocket_distance_m'])} | {s['entered_obstacle']}/{s['runs']} |")
    c = result["conditions"]
    note = (f"\n{c['seeds']} seeds per layout; path length and time over the runs that arrived; CIs: Wilson "
            f"(rates), seeded percentile bootstrap of the mean (others). Steps of {c['dt_s'] * 1000:.0f} ms of "
            f"simulated time, sensor rounds reach the map {c['delivery_delay_s'] * 1000:.0f} ms after they are "
            f"taken, {c['warmup_s']:.1f} s of warm-up, {c['duration_s']:.0f} s to arrive.\n")
    return head + "\n".join(rows) + "\n" + note


def plot_metrics(result: dict, path: Path) -> None:
    """Success rate, path length, time to goal and pocket distance with 95 % CIs per layout and mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layouts = [k for k in result["summary"] if k != "all"]
    modes = result["conditions"]["modes"]
    panels = [("success_rate", "success rate"), ("path_length_m", "path length (m), arrived runs"),
              ("time_to_goal_s", "time to goal (s), arrived runs"), ("pocket_distance_m", "in the pocket (m)")]
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.6))
    width = 0.8 / max(len(modes), 1)
    for ax, (key, title) in zip(axes, panels):
        for j, m in enumerate(modes):
            xs, ys, lo, hi = [], [], [], []
            for i, lay in enumerate(layouts):
                s = result["summary"][lay][m]
                if key == "success_rate":
                    y, (a, b) = s["success_rate"], s["success_ci95"]
                else:
                    if s[key]["mean"] is None:
                        continue
                    y, (a, b) = s[key]["mean"], s[key]["ci95"]
                xs.append(i - 0.4 + width * (j + 0.5))
                ys.append(y)
                lo.append(y - a)
                hi.append(b - y)
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt="o", color=MODE_COLOR.get(m), capsize=3,
                        label=MODE_LABEL.get(m, m))
        ax.set_xticks(range(len(layouts)))
        ax.set_xticklabels(layouts, rotation=20)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"experiment 2 over {result['conditions']['seeds']} seeds per layout (95 % CIs)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(result: dict, path: Path, seed: int = 0) -> None:
    """Each layout's runs of ``seed``: the walls, the pocket, one trajectory per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    layouts = [k for k in result["summary"] if k != "all"]
    fig, axes = plt.subplots(1, len(layouts), figsize=(4.6 * len(layouts), 4.6), squeeze=False)
    for ax, lay in zip(axes[0], layouts):
        inst = draw(lay, seed)
        ax.add_patch(Rectangle(inst.pocket[:2], inst.pocket[2] - inst.pocket[0], inst.pocket[3] - inst.pocket[1],
                               color="gold", alpha=0.25, label="pocket"))
        for _oid, r in inst.static:
            ax.add_patch(Rectangle(r[:2], r[2] - r[0], r[3] - r[1], color="black"))
        for ob in inst.appearing:
            r = ob.rect
            ax.add_patch(Rectangle(r[:2], r[2] - r[0], r[3] - r[1], color="dimgray", hatch="//"))
        for run in result["runs"]:
            if run["layout"] != lay or run["seed"] != seed or not run["trajectory"]:
                continue
            xy = [(p[1], p[2]) for p in run["trajectory"]]
            xs, ys = zip(*xy)
            end = "" if run["arrived"] else " (failed)"
            ax.plot(xs, ys, color=MODE_COLOR.get(run["mode"]), lw=1.6,
                    label=f"{MODE_LABEL.get(run['mode'], run['mode'])}{end}")
            if not run["arrived"]:
                ax.plot(xs[-1], ys[-1], "x", color=MODE_COLOR.get(run["mode"]), ms=9, mew=2)
        ax.set_xlim(0, 3.2)
        ax.set_ylim(3.0, 5.0)
        ax.set_aspect("equal")
        ax.set_title(f"{lay} (seed {seed})")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(result: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "experiment2.json", out / "experiment2.md", out / "experiment2.png",
             out / "experiment2_trajectories.png"]
    paths[0].write_text(json.dumps(result, separators=(",", ":")))
    paths[1].write_text(markdown_table(result))
    plot_metrics(result, paths[2])
    plot_trajectories(result, paths[3])
    return paths


def slim(result: dict, keep_seed: int = 0) -> dict:
    """``result`` with the trajectories of seed ``keep_seed`` only (the figure's): the published copy."""
    runs = [r if r["seed"] == keep_seed else {**r, "trajectory": []} for r in result["runs"]]
    return {**result, "runs": runs}


def publish(result: dict, folder: Path) -> list[Path]:
    """The figures, the table and the slim JSON into ``folder`` (``docs/figures/experiment2``)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / "experiment2.json", folder / "experiment2.md", folder / "experiment2.png",
             folder / "experiment2_trajectories.png"]
    paths[0].write_text(json.dumps(slim(result), separators=(",", ":")))
    paths[1].write_text(markdown_table(result))
    plot_metrics(result, paths[2])
    plot_trajectories(result, paths[3])
    return paths


def cmd_experiment2(args) -> int:
    cfg = load_scenario(args)
    if args.log_level != "DEBUG":  # one line per run, not the simulated nodes' announcements
        logging.getLogger("ccd_server.map").setLevel(logging.WARNING)
    seeds = QUICK_SEEDS if args.quick else args.seeds
    layouts = [s for s in args.layouts.split(",") if s]
    modes = [s for s in args.modes.split(",") if s]
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: {out} is not a folder")
    settings = RunSettings(duration_s=args.duration)
    if args.duration <= 0:
        raise ConfigError("--duration must be > 0")

    def progress(k: int, n: int, r: dict) -> None:
        t = "-" if r["time_to_goal_s"] is None else f"{r['time_to_goal_s']:.1f} s"
        print(f"[{k}/{n}] {r['layout']} seed {r['seed']} {r['mode']}: "
              f"{'arrived' if r['arrived'] else 'FAILED'}, {r['path_length_m']:.2f} m, {t}, "
              f"pocket {r['pocket_distance_m']:.2f} m, contacts {r['contacts']} (cpu {r['cpu_s']:.1f} s)",
              file=sys.stderr, flush=True)

    result = run_experiment(cfg, layouts, seeds, modes, settings, args.workers, progress)
    paths = write_outputs(result, out)
    if args.publish is not None:
        paths += publish(result, Path(args.publish))
    print(markdown_table(result))
    print(json.dumps({"out": [str(p) for p in paths], "wall_s": result["conditions"]["wall_s"],
                      "run_cpu_s": result["conditions"]["run_cpu_s"]}))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``experiment2`` subcommand to ``ccd-server``'s parser."""
    p = add_command(sub, "experiment2", "the paper's second experiment over many seeds and layouts",
                    epilog="Writes experiment2.json/.md/.png and experiment2_trajectories.png under --out and\n"
                           "prints the table. The default (4 layouts x 20 seeds x 4 modes) takes about\n"
                           "5-10 minutes with 2 workers on a 2-core machine; --quick runs 3 seeds.")
    add_common_options(p, config_required=False, network=False)
    for action in p._actions:  # the paper's scenario unless told otherwise
        if action.dest == "config":
            action.help, action.default = "scenario TOML file", DEFAULT_CONFIG
    p.add_argument("--seeds", type=int, default=20, help="seeds per layout (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help=f"{QUICK_SEEDS} seeds per layout instead of --seeds")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="output folder (default: %(default)s)")
    p.add_argument("--layouts", default=",".join(LAYOUTS), help="comma-separated layouts (default: all)")
    p.add_argument("--modes", default=",".join(MODES), help="comma-separated modes (default: all)")
    p.add_argument("--workers", type=int, default=2, help="spawned worker processes (1: in this process)")
    p.add_argument("--duration", type=float, default=RunSettings().duration_s,
                   help="simulated seconds after the goal before a run counts as failed")
    p.add_argument("--publish", default=None, metavar="DIR",
                   help="also write the figures, the table and the JSON without most trajectories here "
                        "(docs/figures/experiment2)")
    p.set_defaults(func=cmd_experiment2)


__all__ = ["DEFAULT_OUT", "markdown_table", "plot_metrics", "plot_trajectories", "publish", "register",
           "run_experiment", "slim", "write_outputs"]
