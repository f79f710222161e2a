"""Map kernel: readings/s into ``FuzzyMap`` without transport, against ``ReferenceFuzzyMap``.

Headline: a 50 m x 50 m area at 2.5 cm (2000 x 2000 raster) with the paper's ``cell_corners``
layout on 1 m cells (10,000 sensors), Dombi union and sliding windows on (the default
``AggregationConfig``: 20 readings, 1.5 s, drop on a 0.1 m jump). Readings come from the sonar
simulator (exact first hit, 1 cm noise) on a world of random boxes. The windows are filled
first; timed rounds are steady state, where every reading enters its window and pushes the
oldest one out (the new reading replaces the old one in the sums: no cone walk when the two are
equal, as for a sonar that still sees nothing, else a walk from the nearer echo band on), plus
whole-window drops where a range jumps.

``ReferenceFuzzyMap`` (the per-reading numpy version) gets the same readings of every
``REF_STRIDE``-th sensor; a ``FuzzyMap`` fed exactly that subset gives the like-for-like ratio,
and the two maps' S are compared at the end.

Scaling, with synthetic readings whose statistics do not depend on the layout (each sensor
has a fixed true range, no echo for 80 %, else U(0.05, 0.3) m, plus 1 cm noise each round) and
explicit layouts (``kind = "explicit"``: a jittered lattice, random headings):

- raster 250^2 .. 2000^2 (6.25 m .. 50 m) with 1,600 sensors: per-reading cost must be flat;
- 1,600 .. 64,000 sensors on 2000^2: time per round must grow linearly with the readings.

Both are summarised by a log-log slope (0 = flat, 1 = linear).
"""

from __future__ import annotations

import gc
import math
import resource
import sys

import numpy as np

from common import median, say, spread, table, target, timed

NAME = "bench_map_kernel"
AREA_M = 50.0
CELL_M = 1.0            # cell_corners on 1 m cells of a 50 m square: 4 * 50 * 50 = 10,000 sensors
RES_M = 0.025
SWEEP_CELL_M = 0.25     # explicit layouts ignore cells; 0.25 m divides every sweep area
N_BOXES = 1500          # random boxes of the headline world (about 1/6 of the readings echo)
REF_STRIDE = 5          # the reference map gets every 5th sensor's readings
ECHO_FRACTION = 0.2     # synthetic readings of the scaling sweeps
SEED = 7
CONE_ENTRY_BYTES = 8 * 4 + 16  # per cone entry: points, rho, weight, front + one map point (E, O)
POOL_ROUNDS = 20        # distinct noisy rounds of the sweeps, reused cyclically after the warm-up


def _cfg(area_m: float, sensors=None, cell_m: float = SWEEP_CELL_M):
    from wsn_common.config import AreaConfig, ScenarioConfig, SensorLayoutConfig

    data = {"area": AreaConfig(width_m=area_m, height_m=area_m, cell_m=cell_m, resolution_m=RES_M)}
    if sensors is not None:
        data["sensors"] = SensorLayoutConfig(kind="explicit", sensors=sensors)
    return ScenarioConfig(**data)


def explicit_layout(n: int, area_m: float, max_range_m: float, rng: np.random.Generator):
    """n ``SensorPlacement`` on a jittered lattice inside the area, random headings."""
    from wsn_common.config import SensorPlacement

    k = int(math.ceil(math.sqrt(n)))
    margin = max_range_m
    step = (area_m - 2 * margin) / k
    ii, jj = np.divmod(np.arange(n), k)
    x = margin + (jj + 0.5) * step + rng.uniform(-0.25, 0.25, n) * step
    y = margin + (ii + 0.5) * step + rng.uniform(-0.25, 0.25, n) * step
    h = rng.uniform(-math.pi, math.pi, n)
    return [SensorPlacement(id=i, x_m=float(x[i]), y_m=float(y[i]), heading_rad=float(h[i]))
            for i in range(n)]


def synthetic_rounds(n: int, rounds: int, model, rng: np.random.Generator) -> np.ndarray:
    """(rounds, n) ranges: fixed true range per sensor (NaN = nothing) plus noise each round."""
    true = np.where(rng.random(n) < ECHO_FRACTION, rng.uniform(0.05, model.max_range_m, n), np.nan)
    r = true[None, :] + model.noise_std_m * rng.standard_normal((rounds, n))
    r = np.maximum(r, 0.0)
    r[r > model.max_range_m] = np.nan
    return r


def world_rounds(cfg, sensors, grid, rounds: int, rng: np.random.Generator) -> np.ndarray:
    """(rounds, n) ranges from the sonar simulator on a world of random boxes."""
    from wsn_common.config import WorldConfig
    from sensor_nodes.sonar import SonarSimulator
    from wsn_common.world import World

    obs = []
    for k in range(N_BOXES):
        x, y = rng.uniform(0.0, AREA_M - 1.0, 2)
        w, h = rng.uniform(0.1, 1.0, 2)
        obs.append({"id": f"box{k}", "shape": {"type": "rect", "min": [x, y], "max": [x + w, y + h]}})
    world = World(WorldConfig.model_validate({"obstacles": obs}), grid)
    geo = world.geometry()
    sim = SonarSimulator(sensors, cfg.sensor_model, SEED)
    return np.stack([sim.read(geo).ranges for _ in range(rounds)])


def rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def feed(fmap, index: np.ndarray, pool: np.ndarray, period_s: float, warm: int,
         min_rounds: int, budget_s: float = 0.0, max_rounds: int = 10_000) -> list[float]:
    """Fill the windows with ``pool[:warm]``, then time rounds (one reading per listed sensor).

    Timed round k uses ``pool[warm + k % (len(pool) - warm)]`` stamped ``(warm + k) * period_s``
    (stamps keep rising when the pool is reused). Rounds continue until both ``min_rounds`` and
    ``budget_s`` seconds of timed work are reached (or ``max_rounds``). Returns seconds per
    timed round.
    """
    for k in range(warm):
        fmap.apply(index, pool[k], np.full(index.size, k * period_s))
    out: list[float] = []
    spare = pool.shape[0] - warm
    k = 0
    while k < max_rounds and (k < min_rounds or sum(out) < budget_s):
        stamps = np.full(index.size, (warm + k) * period_s)
        ranges = pool[warm + k % spare]
        dt, _ = timed(lambda: fmap.apply(index, ranges, stamps))
        out.append(dt)
        k += 1
    return out


def slope(xs, ys) -> float:
    """Least-squares slope of log(ys) against log(xs)."""
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def headline(quick: bool) -> dict:
    from ccd_server.mapping.cones import ConeTable
    from ccd_server.mapping.fuzzy_map import FuzzyMap, ReferenceFuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors

    rng = np.random.default_rng(SEED)
    cfg = _cfg(AREA_M, cell_m=CELL_M)
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    warm = cfg.aggregation.window_readings
    timed_rounds = 8 if quick else 30
    period = 1.0 / cfg.nodes.rate_hz
    say(NAME, f"headline: {grid.shape[0]}x{grid.shape[1]} raster, {len(sensors)} sensors; "
              f"simulating {warm + timed_rounds} rounds of readings on {N_BOXES} random boxes")
    ranges = world_rounds(cfg, sensors, grid, warm + timed_rounds, rng)
    echo = float(np.mean(~np.isnan(ranges)))
    rss0 = rss_mb()
    t_cones, cones = timed(lambda: ConeTable.build(grid, sensors, cfg.sensor_model))
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation, cones=cones)
    idx = np.arange(len(sensors), dtype=np.int64)
    fmap.apply(idx[:1], ranges[0, :1], np.zeros(1))  # compile / load the numba cache
    fmap.forget(idx[:1])
    say(NAME, f"headline: cones built in {t_cones:.2f} s ({cones.points.size:,} entries); "
              f"filling windows ({warm} rounds), then {timed_rounds} timed rounds")
    rounds_s = feed(fmap, idx, ranges, period, warm, min_rounds=timed_rounds,
                    budget_s=0.3 if quick else 1.0)
    fast_rate = len(sensors) / median(rounds_s)
    rss = rss_mb()
    peak = peak_rss_mb()
    say(NAME, f"headline: FuzzyMap {fast_rate:,.0f} readings/s (median round {median(rounds_s) * 1e3:.1f} ms); "
              f"RSS {rss:.0f} MB")

    # like for like: the same readings of every REF_STRIDE-th sensor into both maps
    sub = idx[::REF_STRIDE * (4 if quick else 1)]
    ref_rounds = warm + (3 if quick else 6)
    fsub = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation, cones=cones)
    ref = ReferenceFuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation, cones=cones)
    say(NAME, f"reference: {sub.size} sensors x {ref_rounds} rounds through ReferenceFuzzyMap")
    sub_r = ranges[:ref_rounds, sub]
    fsub_s = feed(fsub, sub, sub_r, period, warm, min_rounds=ref_rounds - warm, max_rounds=ref_rounds - warm)
    ref_s = feed(ref, sub, sub_r, period, warm, min_rounds=ref_rounds - warm, max_rounds=ref_rounds - warm)
    fsub_rate = sub.size / median(fsub_s)
    ref_rate = sub.size / median(ref_s)
    s_fast = fsub.sets().S
    s_ref = ref.sets().S
    s_diff = float(np.max(np.abs(s_fast - s_ref)))
    say(NAME, f"reference: {ref_rate:,.0f} readings/s; FuzzyMap on the same readings {fsub_rate:,.0f}; "
              f"max |S_fast - S_ref| = {s_diff:.2e}")
    entries = int(cones.points.size)
    del fmap, fsub, ref, cones
    gc.collect()
    return {"n_sensors": len(sensors), "shape": list(grid.shape), "echo_fraction": echo,
            "cone_entries": entries, "cone_build_s": t_cones, "round_s": rounds_s,
            "fast_rate": fast_rate, "rss_mb": rss, "rss_before_map_mb": rss0, "peak_rss_mb": peak,
            "ref_sensors": int(sub.size), "ref_round_s": ref_s, "fast_sub_round_s": fsub_s,
            "ref_rate": ref_rate, "fast_sub_rate": fsub_rate, "ratio": fsub_rate / ref_rate,
            "max_abs_S_diff": s_diff}


def sweep_point(area_m: float, n_sensors: int, rounds: int, budget_s: float,
                rng: np.random.Generator, active: int | None = None) -> dict:
    """Steady-state ns/reading of one layout with synthetic readings.

    ``active``: only that many sensors (every k-th, spread over the area) report each round;
    the map, cone table and windows still hold all ``n_sensors``.
    """
    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors

    base = _cfg(area_m)
    layout = explicit_layout(n_sensors, area_m, base.sensor_model.max_range_m, rng)
    cfg = _cfg(area_m, layout)
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation)
    warm = cfg.aggregation.window_readings
    idx = np.arange(n_sensors, dtype=np.int64)
    if active is not None:
        idx = idx[:: max(1, n_sensors // active)][:active]
    ranges = synthetic_rounds(idx.size, warm + POOL_ROUNDS, cfg.sensor_model, rng)
    rounds_s = feed(fmap, idx, ranges, 1.0 / cfg.nodes.rate_hz, warm, min_rounds=rounds, budget_s=budget_s)
    touched = int(np.diff(fmap.cones.offsets)[idx].sum())
    out = {"raster": grid.shape[0], "area_m": area_m, "sensors": n_sensors, "reporting": int(idx.size),
           "touched_cone_mb": touched * CONE_ENTRY_BYTES / 2**20,
           "cone_entries_per_sensor": fmap.cones.points.size / n_sensors,
           "round_s": rounds_s, "ns_per_reading": median(rounds_s) / idx.size * 1e9,
           "rss_mb": rss_mb()}
    del fmap
    gc.collect()
    return out


def run(quick: bool) -> dict:
    h = headline(quick)
    rng = np.random.default_rng(SEED + 1)
    rasters = [250, 2000] if quick else [250, 500, 1000, 2000]
    counts = [1600, 16000] if quick else [1600, 4000, 16000, 64000]
    rounds = 5 if quick else 12
    budget = 0.1 if quick else 0.6
    raster_pts, sensor_pts = [], []
    for n_pts in rasters:
        say(NAME, f"raster sweep: {n_pts}x{n_pts}, 1,600 sensors")
        raster_pts.append(sweep_point(n_pts * RES_M, 1600, rounds, budget, rng))
    for n in counts:
        say(NAME, f"sensor sweep: 2000x2000, {n:,} sensors")
        sensor_pts.append(sweep_point(AREA_M, n, rounds, budget, rng))
    say(NAME, f"cache check: 2000x2000, {counts[-1]:,} sensors of which 1,600 report")
    subset_pt = sweep_point(AREA_M, counts[-1], rounds, budget, rng, active=1600)
    raster_slope = slope([p["raster"] ** 2 for p in raster_pts], [p["ns_per_reading"] for p in raster_pts])
    sensor_slope = slope([p["sensors"] for p in sensor_pts], [median(p["round_s"]) for p in sensor_pts])

    tables = [
        table("Headline: 2000 x 2000 raster (2.5 cm, 50 m x 50 m), 10,000 sensors, Dombi + windows, one core",
              ["map", "sensors fed", "readings/s (median)", "ms per round (min..max)", "rounds"],
              [["FuzzyMap", h["n_sensors"], h["fast_rate"], spread([s * 1e3 for s in h["round_s"]]),
                len(h["round_s"])],
               ["FuzzyMap, reference's subset", h["ref_sensors"], h["fast_sub_rate"],
                spread([s * 1e3 for s in h["fast_sub_round_s"]]), len(h["fast_sub_round_s"])],
               ["ReferenceFuzzyMap", h["ref_sensors"], h["ref_rate"],
                spread([s * 1e3 for s in h["ref_round_s"]]), len(h["ref_round_s"])]],
              [f"steady state: windows full (20 readings), so each reading adds one contribution and "
               f"removes one; {h['echo_fraction']:.0%} of the readings are echoes",
               f"ratio FuzzyMap / ReferenceFuzzyMap on the same readings: {h['ratio']:.1f}x; "
               f"max |S_fast - S_ref| after the run: {h['max_abs_S_diff']:.1e}",
               f"resident memory after the timed rounds: {h['rss_mb']:.0f} MB "
               f"({h['rss_before_map_mb']:.0f} MB before the cones and the map; process peak "
               f"{h['peak_rss_mb']:.0f} MB); cone table built in {h['cone_build_s']:.2f} s"]),
        table("Cost growth with raster size (1,600 sensors, synthetic readings)",
              ["raster", "area", "cone entries / sensor", "ns / reading (median)", "ms per round (min..max)", "RSS MB"],
              [[f"{p['raster']}^2", f"{p['area_m']:g} m", p["cone_entries_per_sensor"], p["ns_per_reading"],
                spread([s * 1e3 for s in p["round_s"]]), p["rss_mb"]] for p in raster_pts],
              [f"log-log slope of ns/reading against raster points: {raster_slope:+.3f} (0 = flat)"]),
        table("Cost growth with sensor count (2000^2 raster, synthetic readings)",
              ["sensors", "reporting per round", "cone data per round MB", "ms per round (median)",
               "ns / reading (median)", "readings/s", "RSS MB"],
              [[p["sensors"], p["reporting"], p["touched_cone_mb"], median(p["round_s"]) * 1e3, p["ns_per_reading"],
                p["reporting"] / median(p["round_s"]), p["rss_mb"]] for p in sensor_pts + [subset_pt]],
              [f"log-log slope of time per round against readings per round: {sensor_slope:.3f} (1 = linear)",
               "last row: the largest layout with only 1,600 sensors reporting -- the same map, cone table and "
               "windows, but the cone data per round of the smallest layout",
               f"cone data per round = cone entries of the reporting sensors x {CONE_ENTRY_BYTES} B (cone "
               "arrays + the map's two int64 sums): what two whole cone walks per reading touched; a reading "
               "that replaces an equal one (80 % here: no echo again) walks none of it, and touches only its "
               "sensor's window (ring buffers of 20 ranges and stamps) and counters, spread over the "
               "sensors' arrays, so a step in ns/reading where these outgrow the last-level cache is the "
               "memory hierarchy, not the algorithm"]),
    ]
    targets = [
        target("FuzzyMap readings/s, 2000^2, 10k sensors, one core", h["fast_rate"], ">=", 300_000, "readings/s"),
        target("FuzzyMap / ReferenceFuzzyMap (same readings)", h["ratio"], ">=", 20, "x"),
        target("resident memory, headline", h["rss_mb"], "<=", 1024, "MB"),
        target("per-reading cost vs raster size: |log-log slope|", abs(raster_slope), "<=", 0.1),
        target("time vs readings: log-log slope - 1, absolute", abs(sensor_slope - 1.0), "<=", 0.1),
    ]
    return {"name": NAME, "title": "Map kernel (FuzzyMap.apply, no transport)", "tables": tables,
            "targets": targets,
            "data": {"headline": h, "raster_sweep": raster_pts, "sensor_sweep": sensor_pts, "subset_point": subset_pt,
                     "raster_slope": raster_slope, "sensor_slope": sensor_slope}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
