"""Where the map kernel's cost step between 4k and 16k sensors comes from (issue 14).

``bench_map_kernel``'s sensor sweep (2000^2 raster, synthetic readings, explicit layouts) finds
time per round growing with slope ~1.13 in the readings: flat per reading up to 4,000 sensors,
a step, flat again from 16,000. A reading touches two kinds of memory: its sensor's cone
entries (``points`` int32, ``rho``, ``weight``, ``front``: 28 B each, streamed in order, twice:
the reading entering and the one leaving) and the raster sums at those points (16 B each,
scattered over ~12 raster rows 32 kB apart). This experiment runs the same sweep with the same
readings through ``FuzzyMap`` on three cone tables that differ only in ``points``:

- ``row-major``: as built (the map as it is);
- ``blocked``: the raster stored in 16 x 16 point blocks (one 4 kB page per block), i.e. the
  cone table's point indices permuted, so a cone touches ~1-4 pages instead of ~12;
- ``folded``: every point index folded into the first 2 MB of the raster (``p % FOLD``), so the
  raster side always hits the cache while the cone streams stay what they are -- a diagnostic,
  not a map.

If ``folded`` stays flat where ``row-major`` steps, the step is the raster side; if ``folded``
steps too, it is the cone streams (the data touched per round outgrowing the 32 MB L3).
CPU time (``time.process_time``) per round, so other processes' load does not count; the sums
of ``row-major`` and ``blocked`` are compared after the run (same values, permuted).

    .venv/bin/python benchmarks/kernel_cache_experiment.py [--quick]
"""

from __future__ import annotations

import dataclasses
import gc
import sys
import time

import numpy as np

from common import median, say, table

NAME = "kernel_cache_experiment"
AREA_M = 50.0
BLOCK = 16
FOLD_POINTS = 2**17  # 131,072 points x 16 B = 2 MB of sums: cache resident
SEED = 11


def blocked_index(points: np.ndarray, shape: tuple[int, int], b: int) -> np.ndarray:
    """Row-major flat indices -> indices of the same points in a raster of ``b`` x ``b`` blocks
    (blocks row-major, points row-major inside a block); a permutation when ``b`` divides both sides."""
    rows, cols = shape
    r, c = np.divmod(points.astype(np.int64), cols)
    blocks_per_row = cols // b
    return ((r // b) * blocks_per_row + (c // b)) * (b * b) + (r % b) * b + (c % b)


def variant(cones, kind: str):
    if kind == "row-major":
        return cones
    if kind == "blocked":
        return dataclasses.replace(cones, points=blocked_index(cones.points, cones.shape, BLOCK))
    if kind == "folded":
        return dataclasses.replace(cones, points=cones.points % FOLD_POINTS)
    raise ValueError(kind)


def cpu_rounds(fmap, idx, pool, period, warm, rounds) -> list[float]:
    for k in range(warm):
        fmap.apply(idx, pool[k], np.full(idx.size, k * period))
    out = []
    spare = pool.shape[0] - warm
    for k in range(rounds):
        stamps = np.full(idx.size, (warm + k) * period)
        ranges = pool[warm + k % spare]
        t = time.process_time()
        fmap.apply(idx, ranges, stamps)
        out.append(time.process_time() - t)
    return out


def point(n: int, rounds: int, rng) -> dict:
    from bench_map_kernel import _cfg, explicit_layout, synthetic_rounds
    from ccd_server.mapping.cones import ConeTable
    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from wsn_common.geometry import Grid, scenario_sensors

    base = _cfg(AREA_M)
    cfg = _cfg(AREA_M, explicit_layout(n, AREA_M, base.sensor_model.max_range_m, rng))
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    cones = ConeTable.build(grid, sensors, cfg.sensor_model)
    warm = cfg.aggregation.window_readings
    pool = synthetic_rounds(n, warm + 20, cfg.sensor_model, rng)
    idx = np.arange(n, dtype=np.int64)
    out = {"sensors": n, "entries_per_sensor": cones.points.size / n,
           "touched_mb": cones.points.size * (28 + 16) / 2**20}
    maps = {}
    for kind in ("row-major", "blocked", "folded"):
        fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation, cones=variant(cones, kind))
        secs = cpu_rounds(fmap, idx, pool, 1.0 / cfg.nodes.rate_hz, warm, rounds)
        out[kind] = median(secs) / n * 1e9
        if kind != "folded":
            maps[kind] = fmap
        del fmap
        gc.collect()
    # the blocked map holds the row-major map's sums, permuted
    perm = blocked_index(np.arange(grid.shape[0] * grid.shape[1]), grid.shape, BLOCK)
    out["blocked_equal"] = bool(np.array_equal(maps["blocked"]._t[perm], maps["row-major"]._t))
    return out


def slope(xs, ys) -> float:
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def run(quick: bool) -> dict:
    rng = np.random.default_rng(SEED)
    counts = [1600, 16000] if quick else [1600, 4000, 16000, 64000]  # bench_map_kernel's sweep
    rounds = 4 if quick else 10
    pts = []
    for n in counts:
        say(NAME, f"{n:,} sensors on 2000^2")
        pts.append(point(n, rounds, rng))
        p = pts[-1]
        say(NAME, f"  ns/reading: row-major {p['row-major']:.0f}, blocked {p['blocked']:.0f}, folded {p['folded']:.0f}")
    # time per round = ns/reading x readings: slope of the round time against the readings
    slopes = {k: slope(counts, [p[k] * p["sensors"] for p in pts]) for k in ("row-major", "blocked", "folded")}
    rows = [[p["sensors"], p["entries_per_sensor"], p["touched_mb"], p["row-major"], p["blocked"], p["folded"],
             "yes" if p["blocked_equal"] else "NO"] for p in pts]
    notes = [f"log-log slope of CPU time per round against readings: row-major {slopes['row-major']:.3f}, "
             f"blocked {slopes['blocked']:.3f}, folded {slopes['folded']:.3f} (1 = linear)",
             "CPU time (process_time) per round, median; steady state (windows full: one add + one remove per reading)",
             f"blocked: {BLOCK} x {BLOCK} point blocks; folded: point indices mod {FOLD_POINTS:,} (2 MB of sums, a "
             "diagnostic: the raster side always in cache)"]
    return {"name": NAME, "title": "Map kernel cost step: raster layout experiment",
            "tables": [table("ns per reading by raster layout (2000^2, synthetic readings, explicit layouts)",
                             ["sensors", "cone entries / sensor", "data touched per round MB", "row-major ns",
                              "blocked ns", "folded ns", "blocked sums == row-major (permuted)"], rows, notes)],
            "targets": [], "data": {"points": pts, "slopes": slopes}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
