"""``ccd-server calibrate``: sweep the safe threshold over random partly covered cells.

The shell of the calibration (the measures are ``ccd_server/tools/calibration.py``): it draws
``--layouts`` seeded random layouts of small obstacles around the start cell, builds each map
with the project's own offline builder (``offline.build_map``: the same sonar simulator, noise
and fuzzy map as ``build-map``) for every sensor setting of the grid (delta_r x angular
modulation x union), evaluates every threshold and robot radius on it, and writes

- ``calibration.json``: per setting and threshold the false-safe points and placements, the
  escape and entry radii (quantiles over layouts), the chosen setting and how it was chosen;
- ``calibration.png``: the trade-off plot (``figures.plot_calibration``);
- ``cspace.png``: Fig. 9 with the scenario's robot: the ``--config`` scenario's own map and the
  c-space of its robot at its threshold, at 0.5, at the lowest clean threshold of its setting
  and at the lowest swept (``figures.plot_cspace``);

and prints the table. Progress lines go to stderr. Layouts are shared out over ``--workers``
spawned processes (never forked: numba and any session state stay per process); each process
compiles the kernels once (cached); then building a map of the default 4 x 4-cell area costs
~6 ms and evaluating it at every threshold and radius ~25 ms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from wsn_common.config import ScenarioConfig, config_from_json, dump_config
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.io.cli import add_command, add_common_options, load_scenario

if TYPE_CHECKING:  # the measures import numba: loaded only when the command runs
    from ccd_server.tools.calibration import MapResult, Rect, Setting

DEFAULT_OUT = Path("out") / "calibration"
DEFAULT_THRESHOLDS = "0.02,0.03,0.05,0.075,0.1,0.15,0.2,0.25,0.3,0.35,0.4,0.5,0.6,0.7"
DEFAULT_RADII = "0.0125,0.025,0.04,0.05,0.0625,0.08,0.1"
DEFAULT_DELTA_R = "0.02,0.03,0.04,0.05"
DEFAULT_UNIONS = "dombi,algebraic_sum"
DEFAULT_ROBOT_RADIUS_M = 0.04  # the target: the smallest real robot Fig. 9 should serve
CHUNKS_PER_WORKER = 5  # progress granularity


def _floats(text: str, what: str) -> np.ndarray:
    try:
        vals = np.array(sorted({float(v) for v in text.split(",") if v.strip()}))
    except ValueError:
        raise ConfigError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if vals.size == 0 or np.any(vals <= 0):
        raise ConfigError(f"{what}: expected positive numbers, got {text!r}")
    return vals


def _settings(args) -> list[Setting]:
    from ccd_server.tools.calibration import Setting

    mods = {"off": False, "on": True}
    chosen_mods = [m.strip() for m in args.modulation.split(",") if m.strip()]
    unions = [u.strip() for u in args.unions.split(",") if u.strip()]
    if not chosen_mods or any(m not in mods for m in chosen_mods):
        raise ConfigError(f"--modulation: expected off and/or on, got {args.modulation!r}")
    if not unions or any(u not in ("dombi", "algebraic_sum", "max") for u in unions):
        raise ConfigError(f"--unions: expected dombi, algebraic_sum or max, got {args.unions!r}")
    return [Setting(float(d), mods[m], u) for d in _floats(args.delta_r, "--delta-r")
            for m in chosen_mods for u in unions]


def _run_chunk(cfg_json: str, n_cells: int, layouts: list[tuple[int, int, list[Rect]]],
               settings: list[Setting], thresholds: np.ndarray, radii: np.ndarray,
               rounds: int, pad_m: float) -> list[tuple[int, dict[str, MapResult], list[float]]]:
    """Build and evaluate every (layout, setting) of one chunk (runs in a worker process)."""
    from ccd_server.tools.calibration import (CornerLayout, distance_to_rects, evaluate_map,
                                              layout_config, rect_coverage)
    from ccd_server.tools.offline import build_map

    base = config_from_json(cfg_json)
    corner = CornerLayout(n_cells)
    out: list[tuple[int, dict[str, MapResult], list[float]]] = []
    grid = Grid.from_config(layout_config(base, n_cells, [], 0, settings[0]).area)
    start = grid.point_index(*grid.cell_center(corner.start))
    for index, seed, rects in layouts:
        per: dict[str, MapResult] = {}
        coverage: list[float] = []
        dist = distance_to_rects(grid, rects)
        for k, setting in enumerate(settings):
            cfg = layout_config(base, n_cells, rects, seed, setting)
            arrays, _ = build_map(cfg, rounds)
            if k == 0:
                truth = arrays["truth"].astype(bool)
                coverage = ([float(truth[grid.cell_slice(c)].mean()) for c in corner.covered]
                            + [rect_coverage(grid.cell_bounds(c), rects) for c in corner.covered])
            per[setting.key] = evaluate_map(
                arrays["S"], arrays["truth"], dist, arrays["cell_id"], grid.resolution_m,
                thresholds, radii, start, corner.covered, corner.beyond, pad_m)
        out.append((index, per, coverage))
    return out


def draw_layouts(cfg: ScenarioConfig, n_cells: int, count: int, seed: int) -> list[tuple[int, int, list[Rect]]]:
    """``count`` seeded layouts: (index, sonar seed, rectangles); the same for every setting."""
    from ccd_server.tools.calibration import CornerLayout, Setting, layout_config, random_layout

    grid = Grid.from_config(layout_config(cfg, n_cells, [], 0, Setting(0.05, False, "dombi")).area)
    rng = np.random.default_rng([seed, 0])
    corner = CornerLayout(n_cells)
    return [(i, int(np.random.SeedSequence([seed, 1, i]).generate_state(1)[0]),
             random_layout(rng, grid, corner)) for i in range(count)]


def run_calibration(cfg: ScenarioConfig, *, layouts: int, seed: int, rounds: int, workers: int,
                    n_cells: int, settings: list[Setting], thresholds: np.ndarray,
                    radii: np.ndarray, robot_radius_m: float, margin: float, pad_m: float,
                    progress=None) -> dict:
    """The whole sweep; returns the JSON document (table, coverage, choice)."""
    from ccd_server.tools.calibration import CornerLayout, choose, summarise

    drawn = draw_layouts(cfg, n_cells, layouts, seed)
    n_chunks = max(1, min(len(drawn), workers * CHUNKS_PER_WORKER))
    chunks = [drawn[i::n_chunks] for i in range(n_chunks)]
    cfg_json = dump_config(cfg)
    parts: list[tuple[int, dict[str, MapResult], list[float]]] = []
    t0 = time.monotonic()

    def collect(part) -> None:
        parts.extend(part)
        if progress is not None:
            progress(len(parts), len(drawn), time.monotonic() - t0)

    args = (n_cells,)
    if workers == 1:
        for ch in chunks:
            collect(_run_chunk(cfg_json, *args, ch, settings, thresholds, radii, rounds, pad_m))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futs = [pool.submit(_run_chunk, cfg_json, *args, ch, settings, thresholds, radii, rounds, pad_m)
                    for ch in chunks]
            for f in as_completed(futs):
                collect(f.result())
    parts.sort(key=lambda p: p[0])  # layout order, whichever process finished first
    table = {s.key: summarise([p[1][s.key] for p in parts], thresholds, radii, robot_radius_m)
             for s in settings}
    cov = np.asarray([p[2] for p in parts])
    chosen = choose(table, margin)
    corner = CornerLayout(n_cells)
    return {
        "scenario": cfg.name, "layouts": len(drawn), "seed": seed, "rounds": rounds,
        "area_cells": n_cells, "start_cell": corner.start, "covered_cells": list(corner.covered),
        "beyond_cells": list(corner.beyond),
        "raster_coverage": _spread(cov[:, :3]),  # share of the cell's raster points in an obstacle
        "area_coverage": _spread(cov[:, 3:]),    # share of the cell's area (the drawn 2-25 %)
        "thresholds": thresholds.tolist(), "radii_m": radii.tolist(),
        "robot_radius_m": robot_radius_m, "margin": margin, "footprint_pad_m": pad_m,
        "rule": ("most permissive (setting, threshold) with zero false-safe placements and points "
                 "over every layout at every threshold from T - margin to T; ranked by the share "
                 "of layouts the robot escapes from, then the median escape radius"),
        "chosen": chosen, "elapsed_s": round(time.monotonic() - t0, 1), "table": table,
    }


def _spread(x: np.ndarray) -> dict:
    return {"min": round(float(x.min()), 4), "median": round(float(np.median(x)), 4),
            "max": round(float(x.max()), 4)}


def format_table(doc: dict) -> str:
    """The table as Markdown (one row per setting and threshold)."""
    r = doc["robot_radius_m"]
    lines = [f"| setting | T | false-safe points | false-safe placements (layouts) | "
             f"escapes, r = {r:g} m | escape radius p10 / median (m) | entry radius median (m) |",
             "|---|---|---|---|---|---|---|"]
    for key, rows in doc["table"].items():
        for row in rows:
            e = row["escape_radius_m"]
            lines.append(
                f"| {key} | {row['threshold']:g} | {row['false_safe_points']} | "
                f"{row['false_safe_placements']} ({row['layouts_with_false_safe']}) | "
                f"{100 * row['escape_share_robot']:.0f} % | {e['p10']:g} / {e['median']:g} | "
                f"{row['entry_radius_m']['median']:g} |")
    return "\n".join(lines)


def cspace_panels(cfg: ScenarioConfig, doc: dict) -> tuple[list[float], dict[float, str]]:
    """Thresholds for the scenario's Fig. 9 c-space, and what the calibration measured there.

    The scenario's own ``planner.safe_threshold``, the global default 0.5 and, when the
    scenario's sensor setting was swept, the lowest swept threshold of that setting with no
    false-safe placement (a threshold without the margin) and the lowest swept at all (what a
    dishonest threshold would buy), each noted with the calibration's false-safe placements
    and the share of layouts the robot escapes from.
    """
    from ccd_server.tools.calibration import Setting

    m = cfg.sensor_model
    key = Setting(m.delta_r_m, m.angular_modulation, cfg.aggregation.union).key
    rows = {r["threshold"]: r for r in doc["table"].get(key, [])}
    wanted = {round(cfg.planner.safe_threshold, 4), 0.5}
    clean = [t for t, r in sorted(rows.items()) if r["false_safe_placements"] == 0 and r["false_safe_points"] == 0]
    if clean:
        wanted.add(clean[0])
    if rows:
        wanted.add(min(rows))  # the most permissive threshold swept, honest or not
    notes = {}
    for t in wanted:
        r = rows.get(t)
        if r is not None:
            notes[t] = (f"calibration, {doc['layouts']} layouts: {r['false_safe_placements']} false-safe "
                        f"placements,\na {doc['robot_radius_m']:g} m robot gets out in "
                        f"{100 * r['escape_share_robot']:.0f} % of them")
    return sorted(wanted), notes


def write_cspace(cfg: ScenarioConfig, doc: dict, path: Path, rounds: int) -> None:
    """Fig. 9 with the scenario's robot: its map (``build_map``) and c-space at ``cspace_panels``."""
    from ccd_server.tools.figures import plot_cspace
    from ccd_server.tools.offline import build_map

    arrays, _ = build_map(cfg, rounds)
    thresholds, notes = cspace_panels(cfg, doc)
    m = cfg.sensor_model
    plot_cspace(arrays, path, radius_m=cfg.robot.radius_m, thresholds=thresholds, notes=notes,
                title=(f"{cfg.name}: the c-space of a robot planned as a disc of r = {cfg.robot.radius_m:g} m "
                       f"(delta_r = {m.delta_r_m:g} m, angular modulation "
                       f"{'on' if m.angular_modulation else 'off'}, {cfg.aggregation.union}, {rounds} rounds)"))


def cmd_calibrate(args) -> int:
    cfg = load_scenario(args)
    if args.layouts < 1 or args.rounds < 1 or args.workers < 1:
        raise ConfigError("--layouts, --rounds and --workers must be >= 1")
    if args.area_cells < 3:
        raise ConfigError("--area-cells must be >= 3")
    thresholds = _floats(args.thresholds, "--thresholds")
    if np.any(thresholds >= 1):
        raise ConfigError("--thresholds must lie in (0, 1)")
    radii = _floats(args.radii, "--radii")
    settings = _settings(args)
    robot = float(args.robot_radius)
    if not np.any(np.isclose(radii, robot, rtol=0, atol=1e-9)):
        raise ConfigError(f"--robot-radius {robot:g} must be one of --radii")
    margin = float(args.margin if args.margin is not None else cfg.planner.block_hysteresis)
    pad = float(args.footprint_pad if args.footprint_pad is not None else cfg.area.resolution_m / 2)
    if margin < 0 or pad < 0:
        raise ConfigError("--margin and --footprint-pad must be >= 0")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out: cannot create {out}: {e}") from None
    print(f"calibrate: {args.layouts} layouts x {len(settings)} settings x {len(thresholds)} "
          f"thresholds x {len(radii)} radii, {args.workers} worker(s)", file=sys.stderr, flush=True)

    def progress(done: int, total: int, elapsed: float) -> None:
        print(f"calibrate: {done}/{total} layouts, {elapsed:.1f} s", file=sys.stderr, flush=True)

    doc = run_calibration(cfg, layouts=args.layouts, seed=args.seed, rounds=args.rounds,
                          workers=args.workers, n_cells=args.area_cells, settings=settings,
                          thresholds=thresholds, radii=radii, robot_radius_m=robot,
                          margin=margin, pad_m=pad, progress=progress)
    (out / "calibration.json").write_text(json.dumps(doc, indent=1) + "\n")
    from ccd_server.tools.figures import plot_calibration

    plot_calibration(doc, out / "calibration.png")
    write_cspace(cfg, doc, out / "cspace.png", args.rounds)
    print(format_table(doc))
    c = doc["chosen"]
    if c is None:
        print(f"\nno setting is free of false-safe placements with a margin of {margin:g}")
    else:
        print(f"\nchosen: {c['setting']}, safe_threshold {c['threshold']:g} (margin {margin:g}, "
              f"footprint pad {pad:g} m): robot r = {robot:g} m escapes in "
              f"{100 * c['escape_share_robot']:.0f} % of the layouts a perfect map lets it escape from")
    print(f"wrote {out / 'calibration.json'}, {out / 'calibration.png'} and {out / 'cspace.png'} "
          f"({doc['elapsed_s']} s)", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``calibrate`` subcommand to ``ccd-server``'s parser."""
    p = add_command(sub, "calibrate", "sweep the safe threshold over random partly covered cells",
                    epilog="Writes calibration.json, calibration.png and cspace.png under --out and prints\n"
                           "the table. The defaults (200 layouts x 16 settings x 14 thresholds x 7 radii)\n"
                           "take about 1 minute with 2 workers on 2 free cores (2 minutes on a busy\n"
                           "2-core machine); time grows linearly with --layouts and the settings.")
    add_common_options(p, network=False)
    p.add_argument("--layouts", type=int, default=200, help="random obstacle layouts")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the layouts and the sonar noise (default: %(default)s)")
    p.add_argument("--rounds", type=int, default=20, help="rounds of every sensor per map")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="folder for calibration.json/.png, cspace.png")
    p.add_argument("--workers", type=int, default=2, help="spawned worker processes")
    p.add_argument("--area-cells", type=int, default=4, help="side of the calibration area, cells")
    p.add_argument("--thresholds", default=DEFAULT_THRESHOLDS, help="safe thresholds to sweep")
    p.add_argument("--radii", default=DEFAULT_RADII, help="robot radii to test, metres")
    p.add_argument("--delta-r", default=DEFAULT_DELTA_R, help="sensor_model.delta_r_m values")
    p.add_argument("--modulation", default="off,on", help="sensor_model.angular_modulation values")
    p.add_argument("--unions", default=DEFAULT_UNIONS, help="aggregation.union values")
    p.add_argument("--robot-radius", type=float, default=DEFAULT_ROBOT_RADIUS_M,
                   help="the physical radius whose escape ranks the settings, m; one of --radii")
    p.add_argument("--margin", type=float, default=None,
                   help="S margin below the chosen threshold that must stay clean "
                        "(default: planner.block_hysteresis)")
    p.add_argument("--footprint-pad", type=float, default=None,
                   help="the planner tests a disc of radius + this, m (default: area.resolution_m / 2)")
    p.set_defaults(func=cmd_calibrate)
