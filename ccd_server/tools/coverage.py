"""Does the sensor layout see the whole floor? The share of free raster points inside no cone.

::

    python -m ccd_server.tools.coverage --config configs/warehouse.toml [--set k=v ...]

Why: a fuzzy map knows nothing of a point no sonar reaches (it stays indeterminate, and the
planner avoids it), so a deployment must put every point a robot may drive on inside some
cone. "Free" is every raster point outside the scenario's *permanent* obstacles (present from
the start, never leaving: racks, walls); points of obstacles that come and go (people, pallets)
are floor at other times and count as free.

Two answers, both per raster point centre:

- **in a cone**: within ``max_range_m`` of some sensor and within half its aperture of its
  heading (the echo band beyond the maximum range is not counted: a reading at maximum range
  says nothing there);
- **in sight**: in a cone, and the straight segment sensor -> point crosses no permanent
  obstacle point (sampled every half raster step): a rack shadows what is behind it.

Exit status 0 when no free point is outside every cone (1 otherwise; 2 for a bad config).
Pure apart from ``main``: the functions take arrays and return numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from ccd_server.mapping.cones import ConeTable
from wsn_common.config import ScenarioConfig, load_config
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid, SensorArray, scenario_sensors
from wsn_common.shapes import rasterize_shapes


@dataclass(frozen=True)
class Coverage:
    """How much of the free floor the sensors see."""

    free_points: int
    uncovered_points: int        # free points in no cone
    unseen_points: int           # free points in no cone with a clear line of sight
    uncovered_share: float
    unseen_share: float
    cones_per_free_point_min: int
    cones_per_free_point_median: float

    @property
    def complete(self) -> bool:
        return self.uncovered_points == 0


def permanent_obstacles(cfg: ScenarioConfig, grid: Grid) -> np.ndarray:
    """(rows, cols) bool: points of obstacles present from the start that never leave."""
    shapes = [o.shape for o in cfg.world.obstacles
              if o.appear_s in (None, 0.0) and o.disappear_s is None and o.appear_when_robot_in_cell is None]
    return rasterize_shapes(grid, shapes).astype(bool)


@njit(cache=True)
def _sight_counts(offsets, points, rho, sx, sy, height, res, cols, blocked, max_range, out_in, out_seen):
    """Per raster point: cones within max range (out_in) and those with a clear segment (out_seen)."""
    n = sx.shape[0]
    step = 0.5 * res
    rows = blocked.shape[0]
    for s in range(n):
        for k in range(offsets[s], offsets[s + 1]):
            if rho[k] > max_range[s]:
                break  # entries are sorted by distance
            p = points[k]
            out_in[p] += 1
            i, j = p // cols, p % cols
            px = (j + 0.5) * res
            py = height - (i + 0.5) * res
            dx, dy = px - sx[s], py - sy[s]
            m = int(math.floor(rho[k] / step))
            clear = True
            for t in range(1, m):
                f = t * step / rho[k]
                x = sx[s] + f * dx
                y = sy[s] + f * dy
                ri = int(math.floor((height - y) / res))
                cj = int(math.floor(x / res))
                if ri < 0 or ri >= rows or cj < 0 or cj >= cols:
                    continue
                if (ri != i or cj != j) and blocked[ri, cj]:
                    clear = False
                    break
            if clear:
                out_seen[p] += 1


def coverage(grid: Grid, sensors: SensorArray, cones: ConeTable, blocked: np.ndarray) -> Coverage:
    """Coverage of the free points (``~blocked``) by ``cones`` (built for ``sensors`` on ``grid``)."""
    rows, cols = grid.shape
    n_in = np.zeros(rows * cols, dtype=np.int32)
    n_seen = np.zeros(rows * cols, dtype=np.int32)
    _sight_counts(cones.offsets, cones.points, cones.rho,
                  np.ascontiguousarray(sensors.x_m, dtype=np.float64),
                  np.ascontiguousarray(sensors.y_m, dtype=np.float64),
                  float(grid.height_m), float(grid.resolution_m), cols,
                  np.ascontiguousarray(blocked, dtype=np.bool_),
                  np.ascontiguousarray(sensors.max_range_m, dtype=np.float64), n_in, n_seen)
    free = ~blocked.reshape(-1)
    n_free = int(free.sum())
    uncovered = int(np.sum(free & (n_in == 0)))
    unseen = int(np.sum(free & (n_seen == 0)))
    on_free = n_in[free]
    return Coverage(free_points=n_free, uncovered_points=uncovered, unseen_points=unseen,
                    uncovered_share=uncovered / n_free if n_free else 0.0,
                    unseen_share=unseen / n_free if n_free else 0.0,
                    cones_per_free_point_min=int(on_free.min()) if on_free.size else 0,
                    cones_per_free_point_median=float(np.median(on_free)) if on_free.size else 0.0)


def scenario_coverage(cfg: ScenarioConfig) -> Coverage:
    """``coverage`` of a scenario's layout against its permanent obstacles."""
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    cones = ConeTable.build(grid, sensors, cfg.sensor_model)
    return coverage(grid, sensors, cones, permanent_obstacles(cfg, grid))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="scenario TOML")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cov = scenario_coverage(cfg)
    print(json.dumps(asdict(cov) | {"complete": cov.complete}))
    return 0 if cov.complete else 1


if __name__ == "__main__":
    sys.exit(main())
