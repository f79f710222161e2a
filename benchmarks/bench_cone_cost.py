"""Cone cost: the map kernel's CPU time per reading against sonar range and raster resolution.

Why: covering a floor is a trade between many short sonars on small cells and fewer long ones
on big cells. The sensor count falls with the square of the range, but a reading of a longer
sonar may walk a bigger cone: a 90 degree cone of reach ``r + delta_r`` holds about
``pi (r + delta_r)^2 / 4 / res^2`` raster points. This benchmark measures what one reading
costs (``FuzzyMap.apply``, steady state: the reading enters its window and pushes the oldest
out, and replaces it in the sums) for ranges 0.3 .. 2.0 m on rasters of 2.5, 5 and 10 cm, in two
worlds, and fits ``cost = a + b * points per cone`` (``a``: the per-reading overhead, ``b``: the
per-point cost) to the changing one. ``docs/WAREHOUSE.md`` chooses the warehouse deployment
from this table.

- **static**: each sonar's true range is fixed (80 % no echo, else U(0.05, range) m) plus 1 cm
  noise each round, as in ``bench_map_kernel``. A sonar that sees nothing again replaces an
  equal reading and walks nothing; an echo walks its echo band only. What a floor where little
  moves costs.
- **changing**: every range is drawn anew each round (80 % no echo, else U(0.05, range) m), so
  a reading differs from the one it pushes out and the walks go from the nearer of the two
  echoes to the end of the farther one: the cone size matters, as it did for every reading
  before the kernel replaced readings (two whole cone walks each).

Conditions: one process, one core, CPU time (``time.process_time``: the machine is shared, so
wall time would measure the neighbours); the same ``N_SENSORS`` sensors on a jittered lattice
(random headings, ``kind = "explicit"``) over ``AREA_M`` x ``AREA_M`` at every point, Dombi union
and the default sliding windows (20 readings). The windows are filled first; the timed rounds
are then repeated until ``BUDGET_S`` of CPU time (at least ``MIN_ROUNDS``).
"""

from __future__ import annotations

import gc
import math
import sys
import time

import numpy as np

from bench_map_kernel import ECHO_FRACTION, explicit_layout, synthetic_rounds
from common import ROOT, median, say, spread, table, target

NAME = "bench_cone_cost"
AREA_M = 20.0
N_SENSORS = 1000
RANGES_M = (0.3, 0.6, 1.0, 1.5, 2.0)
RESOLUTIONS_M = (0.025, 0.05, 0.1)
MIN_ROUNDS = 8
BUDGET_S = 0.6
POOL_ROUNDS = 20
SEED = 11
REGIMES = ("static", "changing")
FIT_MAX_REL_RESIDUAL = 0.35  # target: the linear fit explains every point within this share


def _cfg(res_m: float, max_range_m: float, sensors=None):
    from wsn_common.config import AreaConfig, ScenarioConfig, SensorLayoutConfig, SensorModelConfig

    data = {"area": AreaConfig(width_m=AREA_M, height_m=AREA_M, cell_m=1.0, resolution_m=res_m),
            "sensor_model": SensorModelConfig(max_range_m=max_range_m)}
    if sensors is not None:
        data["sensors"] = SensorLayoutConfig(kind="explicit", sensors=sensors)
    return ScenarioConfig(**data)


def nominal_points(max_range_m: float, res_m: float, delta_r_m: float, aperture_deg: float = 90.0) -> float:
    """Raster points of one cone of reach ``max_range + delta_r``: sector area / point area."""
    reach = max_range_m + delta_r_m
    return math.pi * reach * reach * (aperture_deg / 360.0) / (res_m * res_m)


def changing_rounds(n: int, rounds: int, model, rng: np.random.Generator) -> np.ndarray:
    """(rounds, n) ranges drawn anew every round: no echo for 80 %, else U(0.05, range) m."""
    echo = rng.random((rounds, n)) < ECHO_FRACTION
    return np.where(echo, rng.uniform(0.05, model.max_range_m, (rounds, n)), np.nan)


def measure(max_range_m: float, res_m: float, quick: bool, rng: np.random.Generator,
            regime: str = "static") -> dict:
    """CPU seconds per reading of one (range, resolution) in one world (``REGIMES``), steady state."""
    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors

    n = N_SENSORS // (4 if quick else 1)
    base = _cfg(res_m, max_range_m)
    layout = explicit_layout(n, AREA_M, max_range_m, rng)
    cfg = _cfg(res_m, max_range_m, layout)
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    t0 = time.process_time()
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    build_s = time.process_time() - t0
    idx = np.arange(n, dtype=np.int64)
    warm = cfg.aggregation.window_readings
    rounds_of = synthetic_rounds if regime == "static" else changing_rounds
    pool = rounds_of(n, warm + POOL_ROUNDS, base.sensor_model, rng)
    period = 1.0 / cfg.nodes.rate_hz
    for k in range(warm):
        fmap.apply(idx, pool[k], np.full(n, k * period))
    rounds: list[float] = []
    k = 0
    budget = BUDGET_S / (4 if quick else 1)
    while k < MIN_ROUNDS or sum(rounds) < budget:
        ranges = pool[warm + k % POOL_ROUNDS]
        stamps = np.full(n, (warm + k) * period)
        t = time.process_time()
        fmap.apply(idx, ranges, stamps)
        rounds.append(time.process_time() - t)
        k += 1
    pts = np.diff(fmap.cones.offsets)
    out = {"range_m": max_range_m, "res_m": res_m, "regime": regime, "sensors": n, "raster": list(grid.shape),
           "points_per_cone": float(pts.mean()),
           "nominal_points": nominal_points(max_range_m, res_m, cfg.sensor_model.delta_r_m),
           "cone_entries": int(fmap.cones.points.size), "cone_build_s": build_s,
           "round_s": rounds, "us_per_reading": median(rounds) / n * 1e6,
           "us_per_reading_min": min(rounds) / n * 1e6}
    del fmap
    gc.collect()
    return out


def fit(points: list[float], cost: list[float]) -> tuple[float, float, float, float]:
    """Least squares ``cost = a + b * points``: (a, b, R^2, max |relative residual|)."""
    x = np.asarray(points, float)
    y = np.asarray(cost, float)
    b, a = np.polyfit(x, y, 1)
    pred = a + b * x
    ss_res = float(np.sum((y - pred) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    return float(a), float(b), r2, float(np.max(np.abs(y - pred) / y))


def plot(pts: list[dict], a: float, b: float, path) -> None:
    """CPU per reading against points per cone, one marker per resolution (filled: changing
    world, open: static), the changing world's fit as a line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.6), dpi=130, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for res, marker in zip(RESOLUTIONS_M, "osD"):
        for regime in REGIMES:
            sel = [p for p in pts if p["res_m"] == res and p["regime"] == regime]
            if not sel:
                continue
            ax.plot([p["points_per_cone"] for p in sel], [p["us_per_reading"] for p in sel], marker, ls="none",
                    mfc=None if regime == "changing" else "none", label=f"{res * 100:g} cm raster, {regime}")
            if regime == "changing":
                for p in sel:
                    ax.annotate(f"{p['range_m']:g} m", (p["points_per_cone"], p["us_per_reading"]), fontsize=7,
                                xytext=(4, -9), textcoords="offset points")
    x = np.geomspace(5, max(p["points_per_cone"] for p in pts) * 1.2, 100)
    ax.plot(x, a + b * x, "k--", lw=0.8, label=f"changing: fit {a:.2f} us + {b * 1e3:.2f} ns x points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("raster points per cone")
    ax.set_ylabel("CPU us per reading (one core)")
    ax.set_title("FuzzyMap.apply per reading against sonar range and raster resolution", fontsize=9)
    ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


def run(quick: bool) -> dict:
    from wsn_common.config import SensorModelConfig

    from ccd_server.mapping.fuzzy_map import FuzzyMap  # noqa: F401  (compile once before timing)

    rng = np.random.default_rng(SEED)
    ranges = RANGES_M[::2] if quick else RANGES_M
    resolutions = RESOLUTIONS_M[1:] if quick else RESOLUTIONS_M
    measure(0.3, 0.1, True, rng)  # numba compile / cache load outside the table
    pts = []
    for res in resolutions:
        for r in ranges:
            for regime in REGIMES:
                p = measure(r, res, quick, rng, regime)
                say(NAME, f"range {r} m on a {res * 100:g} cm raster, {regime}: {p['points_per_cone']:.0f} points "
                          f"per cone, {p['us_per_reading']:.2f} us CPU per reading")
                pts.append(p)
    changing = [p for p in pts if p["regime"] == "changing"]
    a, b, r2, worst = fit([p["points_per_cone"] for p in changing], [p["us_per_reading"] for p in changing])
    figure = ROOT / "out" / NAME / "cone_cost.png"
    plot(pts, a, b, figure)
    dr = SensorModelConfig().delta_r_m
    by = {(p["range_m"], p["res_m"], p["regime"]): p for p in pts}
    rows = []
    for r in ranges:
        row: list = [f"{r:g} m"]
        for res in resolutions:
            row += [by[(r, res, "static")]["points_per_cone"]]
            row += [by[(r, res, regime)]["us_per_reading"] for regime in REGIMES]
        rows.append(row)
    headers = ["range"]
    for res in resolutions:
        cm = f"{res * 100:g} cm"
        headers += [f"points/cone {cm}"] + [f"us/reading {cm}, {regime}" for regime in REGIMES]
    detail = [[f"{p['range_m']:g} m", f"{p['res_m'] * 100:g} cm", p["regime"], f"{p['raster'][0]}^2", p["sensors"],
               p["points_per_cone"], p["nominal_points"], p["us_per_reading"],
               spread([s / p["sensors"] * 1e6 for s in p["round_s"]]), len(p["round_s"]),
               a + b * p["points_per_cone"] if p["regime"] == "changing" else "-"] for p in pts]
    tables = [
        table("CPU time per reading against sonar range and raster resolution (one core, steady state)",
              headers, rows,
              [f"{pts[0]['sensors']:,} sensors over {AREA_M:g} m x {AREA_M:g} m, 90 degree cones of reach "
               f"range + delta_r ({dr:g} m), Dombi union, 20-reading windows; 20 % echoes",
               "us/reading = median CPU time (time.process_time) of a round / readings in it; a reading "
               "replaces the window's oldest in the sums",
               "static: each sonar's range fixed, 1 cm noise (a sonar that still sees nothing walks nothing); "
               "changing: every range drawn anew each round (walks from the nearer echo to the farther)",
               f"fit (changing): cost = {a:.3f} us + {b * 1e3:.3f} ns x points per cone (R^2 {r2:.3f}, worst "
               f"point {worst:.0%} off); figure: {figure.relative_to(ROOT)}"]),
        table("Every point of the sweep",
              ["range", "resolution", "world", "raster", "sensors", "points/cone", "nominal pi(r+dr)^2/4/res^2",
               "us/reading (median)", "us/reading (min..max)", "rounds", "fit us/reading"], detail,
              ["nominal: the sector's area over one raster point's; measured: the raster points whose "
               "centres fall inside the cone (no cone is cut by the area's edge: the layout keeps a "
               "range's margin)"]),
    ]
    targets = [target("linear fit a + b*points (changing world): worst relative residual", worst, "<=",
                      FIT_MAX_REL_RESIDUAL)]
    return {"name": NAME, "title": "Cone cost (FuzzyMap.apply per reading vs range and resolution)",
            "tables": tables, "targets": targets,
            "data": {"points": pts, "fit": {"a_us": a, "b_us_per_point": b, "r2": r2, "max_rel_residual": worst}}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
