"""The logic of ``ccd-server calibrate``: random partly covered cells, and what a threshold allows.

Why: ``planner.safe_threshold`` is an alpha-cut the paper never fixes. Too high, and the safe
area the fuzzy map keeps in a partly covered cell (the paper's Fig. 9) is cut into pockets no
real robot fits through; too low, and a robot may be placed where its body overlaps an
obstacle. This module measures both sides of that trade-off on one map, so the shell can sweep
many random layouts and sensor settings (``ccd_server/tools/calibrate.py``).

The layout is the paper's first experiment, reduced: an ``n x n``-cell corner of the area with
the robot's start cell 1 in the top-left corner, its three neighbours (2, n + 1, n + 2) partly
covered by small rectangles (2-25 % of each cell), and the cells one step further ("beyond")
free. The cones reach 0.35 m, so cells 3+ columns away see nothing of the obstacles and a
4 x 4-cell area gives the top-left 3 x 3 cells the map the full 20 x 20 area gives them.

Per map, threshold T and robot radius R (all pure numpy / numba, no I/O):

- **false-safe points**: obstacle raster points with ``S >= T``;
- **false-safe placements**: raster points whose whole footprint (the planner's disc of R plus a pad,
  ``wsn_common.discs``; outside the raster is unsafe) has ``S >= T`` while the robot's real
  disc of radius R there overlaps an obstacle (exact distance to the rectangles, not the
  raster: an obstacle edge between two raster points counts). What matters for a robot;
- **escape**: the c-space flood fill (4-connected: exactly what the 8-connected planner without
  corner cutting reaches) from the centre of the start cell reaches a cell beyond the covered
  ones, i.e. the robot gets out through partly covered cells, the paper's claim;
- **entry** per covered cell: the same fill reaches into that cell;
- the same two on the **true obstacles** (a perfect map: the disc clear of every rectangle and
  inside the area), so what the fuzzy map keeps is measured against what the layout allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from wsn_common.config import ScenarioConfig, config_from_dict
from wsn_common.discs import dilate_disc
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid

Rect = tuple[float, float, float, float]  # x0, y0, x1, y1 in metres


@dataclass(frozen=True)
class Setting:
    """One sensor-model setting of the sweep (the cone tables depend on these, not on T)."""

    delta_r_m: float
    angular_modulation: bool
    union: str

    @property
    def key(self) -> str:
        return f"dr={self.delta_r_m:g} mod={'on' if self.angular_modulation else 'off'} {self.union}"


@dataclass(frozen=True)
class CornerLayout:
    """Which cells play which part in the reduced paper layout of ``n x n`` cells."""

    n: int

    def __post_init__(self) -> None:
        if self.n < 3:
            raise ConfigError("the calibration area needs at least 3 x 3 cells")

    @property
    def start(self) -> int:
        return 1

    @property
    def covered(self) -> tuple[int, int, int]:
        return (2, self.n + 1, self.n + 2)

    @property
    def beyond(self) -> tuple[int, ...]:
        """Cells of the top-left 3 x 3 block that touch neither the start cell nor the area's
        far edge (3, n + 3, 2n + 1, 2n + 2, 2n + 3)."""
        block = [r * self.n + c + 1 for r in range(3) for c in range(3)]
        return tuple(c for c in block if c not in (self.start, *self.covered))


def random_rects(rng: np.random.Generator, bounds: Rect, coverage: tuple[float, float],
                 min_side_m: float, max_rects: int) -> list[Rect]:
    """1..max_rects axis-aligned rectangles inside one cell covering about U(coverage) of it.

    Sizes: the drawn share is split at random between the rectangles, each gets a log-uniform
    aspect ratio in [1/3, 3]; sides are clipped to [min_side_m, cell side], so an obstacle always
    holds a raster point when ``min_side_m`` exceeds the raster spacing, and trimmed so no
    rectangle exceeds its share (1/k) of the largest coverage. Positions are uniform
    with the rectangle inside the cell. Rectangles may overlap (the real coverage is then
    smaller, and is what the shell reports).
    """
    x0, y0, x1, y1 = bounds
    side = min(x1 - x0, y1 - y0)
    lo, hi = coverage
    if not (0 < lo <= hi < 1) or min_side_m <= 0 or max_rects < 1 or min_side_m > side:
        raise ConfigError("coverage must be 0 < lo <= hi < 1, min_side_m in (0, cell], max_rects >= 1")
    k = int(rng.integers(1, max_rects + 1))
    total = float(rng.uniform(lo, hi)) * (x1 - x0) * (y1 - y0)
    shares = rng.dirichlet(np.ones(k)) if k > 1 else np.ones(1)
    rects: list[Rect] = []
    cap = hi * (x1 - x0) * (y1 - y0) / k  # each rectangle's share of the largest coverage
    for share in shares:
        aspect = float(np.exp(rng.uniform(np.log(1 / 3), np.log(3))))
        w = float(np.clip(np.sqrt(total * share * aspect), min_side_m, side))
        h = float(np.clip(total * share / w, min_side_m, side))
        if w * h > cap:  # the minimum side made it too large: trim the longer side
            if w >= h:
                w = max(min_side_m, cap / h)
            else:
                h = max(min_side_m, cap / w)
        ax = float(rng.uniform(x0, x1 - w))
        ay = float(rng.uniform(y0, y1 - h))
        rects.append((round(ax, 4), round(ay, 4), round(ax + w, 4), round(ay + h, 4)))
    return rects


def random_layout(rng: np.random.Generator, grid: Grid, layout: CornerLayout,
                  coverage: tuple[float, float] = (0.02, 0.25), min_side_m: float = 0.03,
                  max_rects: int = 2) -> list[Rect]:
    """Obstacles for every covered cell of ``layout`` (see :func:`random_rects`)."""
    rects: list[Rect] = []
    for c in layout.covered:
        rects += random_rects(rng, grid.cell_bounds(c), coverage, min_side_m, max_rects)
    return rects


def layout_config(base: ScenarioConfig, n_cells: int, rects: list[Rect], seed: int,
                  setting: Setting) -> ScenarioConfig:
    """``base`` on an ``n_cells x n_cells`` area with these obstacles, sonar seed and setting."""
    d = base.model_dump()
    side = n_cells * base.area.cell_m
    d["name"] = f"{base.name}-calibration"
    d["area"].update(width_m=side, height_m=side)
    d["sensor_model"].update(delta_r_m=setting.delta_r_m, angular_modulation=setting.angular_modulation)
    d["aggregation"]["union"] = setting.union
    d["world"] = {"seed": int(seed), "obstacles": [
        {"id": f"ob{i}", "shape": {"type": "rect", "min": [r[0], r[1]], "max": [r[2], r[3]]}}
        for i, r in enumerate(rects)]}
    d["robot"]["start_cell"] = None
    d["robot"]["goal_cell"] = None
    return config_from_dict(d, source="<calibration layout>")


def rect_coverage(bounds: Rect, rects: list[Rect]) -> float:
    """Share of the cell ``bounds`` the rectangles cover (overlaps counted twice: an upper bound)."""
    x0, y0, x1, y1 = bounds
    area = 0.0
    for a0, b0, a1, b1 in rects:
        area += max(0.0, min(x1, a1) - max(x0, a0)) * max(0.0, min(y1, b1) - max(y0, b0))
    return area / ((x1 - x0) * (y1 - y0))


def distance_to_rects(grid: Grid, rects: list[Rect]) -> np.ndarray:
    """Exact distance (m) from every raster point centre to the nearest rectangle (0 inside)."""
    x = grid.x_m[None, :]
    y = grid.y_m[:, None]
    out = np.full(grid.shape, np.inf)
    for x0, y0, x1, y1 in rects:
        dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
        out = np.minimum(out, np.hypot(dx, dy))
    return out


@njit(cache=True)
def flood_fill(free: np.ndarray, start_r: int, start_c: int) -> np.ndarray:
    """4-connected region of ``free`` holding the start (all False if the start is not free)."""
    rows, cols = free.shape
    seen = np.zeros((rows, cols), dtype=np.bool_)
    if not free[start_r, start_c]:
        return seen
    stack = np.empty((rows * cols, 2), dtype=np.int64)
    stack[0, 0] = start_r
    stack[0, 1] = start_c
    seen[start_r, start_c] = True
    n = 1
    while n > 0:
        n -= 1
        r = stack[n, 0]
        c = stack[n, 1]
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            i = r + dr
            j = c + dc
            if 0 <= i < rows and 0 <= j < cols and free[i, j] and not seen[i, j]:
                seen[i, j] = True
                stack[n, 0] = i
                stack[n, 1] = j
                n += 1
    return seen


@dataclass
class MapResult:
    """What one map allows, per threshold (axis 0) and robot radius (axis 1)."""

    obstacle_points: int
    false_safe_points: np.ndarray       # (T,) int
    overlapping: np.ndarray             # (R,) int: placements whose disc overlaps an obstacle
    false_safe_placements: np.ndarray   # (T, R) int
    escapes: np.ndarray                 # (T, R) bool
    enters: np.ndarray                  # (T, R, covered) bool
    ideal_escapes: np.ndarray           # (R,) bool: on the true obstacles (a perfect map)
    ideal_enters: np.ndarray            # (R, covered) bool


def evaluate_map(s: np.ndarray, truth: np.ndarray, dist_m: np.ndarray, cell_id: np.ndarray,
                 resolution_m: float, thresholds: np.ndarray, radii_m: np.ndarray,
                 start_rc: tuple[int, int], covered: tuple[int, ...],
                 beyond: tuple[int, ...], pad_m: float = 0.0) -> MapResult:
    """The measures of the module docstring on one map (S NaN = unknown = unsafe).

    ``pad_m``: the planner tests a footprint of ``R + pad_m`` for a robot of radius R. The raster
    disc of radius R only checks point centres within R, while the robot's real disc reaches
    up to half a raster spacing into the squares of the points just outside it; a pad of
    ``resolution_m / 2`` covers that. Overlap is always judged on the real disc of R.
    """
    s = np.nan_to_num(np.asarray(s, dtype=float), nan=0.0)
    truth = np.asarray(truth, dtype=bool)
    n_t, n_r = len(thresholds), len(radii_m)
    beyond_mask = np.isin(cell_id, beyond)
    cov_masks = [cell_id == c for c in covered]
    overlapping = np.array([int(np.count_nonzero(dist_m < r)) for r in radii_m])
    fs_pts = np.array([int(np.count_nonzero(truth & (s >= t))) for t in thresholds])
    fs_plc = np.zeros((n_t, n_r), dtype=np.int64)
    esc = np.zeros((n_t, n_r), dtype=bool)
    ent = np.zeros((n_t, n_r, len(covered)), dtype=bool)
    def fill(free: np.ndarray) -> tuple[bool, list[bool]]:
        reach = flood_fill(free, start_rc[0], start_rc[1])
        return bool(np.any(reach & beyond_mask)), [bool(np.any(reach & m)) for m in cov_masks]

    for a, t in enumerate(thresholds):
        bad = s < t
        for b, r in enumerate(radii_m):
            free = ~dilate_disc(bad, (r + pad_m) / resolution_m, outside=True)
            fs_plc[a, b] = int(np.count_nonzero(free & (dist_m < r)))
            esc[a, b], ent[a, b] = fill(free)
    ideal_esc = np.zeros(n_r, dtype=bool)
    ideal_ent = np.zeros((n_r, len(covered)), dtype=bool)
    nothing = np.zeros(s.shape, dtype=bool)
    for b, r in enumerate(radii_m):  # a perfect map: the disc clear of the obstacles and walls
        free = (dist_m >= r) & ~dilate_disc(nothing, r / resolution_m, outside=True)
        ideal_esc[b], ideal_ent[b] = fill(free)
    return MapResult(int(truth.sum()), fs_pts, overlapping, fs_plc, esc, ent, ideal_esc, ideal_ent)


def largest_radius(flags: np.ndarray, radii_m: np.ndarray) -> np.ndarray:
    """Largest radius whose flag is True along the last axis, counting only an unbroken run
    from the smallest radius (0 where even the smallest fails). ``flags`` (..., R)."""
    run = np.cumprod(flags.astype(np.int64), axis=-1).astype(bool)
    idx = run.sum(axis=-1)
    padded = np.concatenate([[0.0], np.asarray(radii_m, dtype=float)])
    return padded[idx]


def summarise(results: list[MapResult], thresholds: np.ndarray, radii_m: np.ndarray,
              robot_radius_m: float) -> list[dict]:
    """One row per threshold: the layouts' measures summed or as shares / quantiles."""
    fs_pts = np.stack([m.false_safe_points for m in results])          # (L, T)
    fs_plc = np.stack([m.false_safe_placements for m in results])      # (L, T, R)
    overl = np.stack([m.overlapping for m in results])                 # (L, R)
    esc = np.stack([m.escapes for m in results])                       # (L, T, R)
    ent = np.stack([m.enters for m in results])                        # (L, T, R, C)
    obst = sum(m.obstacle_points for m in results)
    ideal = np.stack([m.ideal_escapes for m in results])               # (L, R)
    esc_r = largest_radius(esc, radii_m)                               # (L, T)
    ent_r = largest_radius(np.moveaxis(ent, 3, 2), radii_m)            # (L, T, C)
    ideal_r = largest_radius(ideal, radii_m)                           # (L,)
    robot_b = int(np.searchsorted(radii_m, robot_radius_m - 1e-12))
    if robot_b >= len(radii_m) or abs(radii_m[robot_b] - robot_radius_m) > 1e-9:
        raise ConfigError(f"the robot radius {robot_radius_m:g} m must be one of the radii swept")
    possible = ideal[:, robot_b]                                       # layouts it can escape from
    rows = []
    for a, t in enumerate(thresholds):
        plc = fs_plc[:, a, :]
        rows.append({
            "threshold": round(float(t), 4),
            "false_safe_points": int(fs_pts[:, a].sum()),
            "false_safe_point_rate": float(fs_pts[:, a].sum() / max(obst, 1)),
            "false_safe_placements": int(plc.sum()),
            "false_safe_placement_rate": float(plc.sum() / max(int(overl.sum()), 1)),
            "false_safe_placements_by_radius": {f"{r:g}": int(plc[:, b].sum()) for b, r in enumerate(radii_m)},
            "layouts_with_false_safe": int(np.count_nonzero(plc.sum(axis=1) > 0)),
            "escape_share_robot": float(esc[possible, a, robot_b].mean()) if possible.any() else 0.0,
            "escape_radius_m": _quantiles(esc_r[:, a]),
            "kept_radius_fraction": _quantiles(esc_r[:, a][ideal_r > 0] / ideal_r[ideal_r > 0])
            if np.any(ideal_r > 0) else None,
            "entry_radius_m": _quantiles(ent_r[:, a, :].ravel()),
            "ideal_escape_share_robot": float(possible.mean()),
            "ideal_escape_radius_m": _quantiles(ideal_r),
        })
    return rows


def _quantiles(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    # "lower": a quantile of radii is one of the radii swept, not an interpolation between them
    return {q: float(np.quantile(x, p, method="lower")) for q, p in (("p10", 0.1), ("median", 0.5), ("p90", 0.9))} | {
        "mean": float(x.mean())}


def choose(table: dict[str, list[dict]], margin: float) -> dict | None:
    """The most permissive (setting, threshold) that stays free of false-safe placements and
    points **at the threshold minus ``margin``** too, over every layout.

    Permissive = the largest share of the layouts a perfect map lets the scenario's robot
    escape from in which the fuzzy map lets it escape too, then the
    largest median escape radius, then the lowest threshold. The margin is in S: the chosen T
    is such that T - margin is still clean, which covers a running plan the hysteresis keeps
    down to ``T - planner.block_hysteresis``. None when no setting qualifies.
    """
    best = None
    for key, rows in table.items():
        clean = {r["threshold"]: r["false_safe_placements"] == 0 and r["false_safe_points"] == 0
                 for r in rows}
        for r in rows:
            lower = [c for t, c in clean.items() if r["threshold"] - margin - 1e-9 <= t <= r["threshold"] + 1e-9]
            needed = any(t <= r["threshold"] - margin + 1e-9 for t in clean)
            if not (needed and all(lower)):
                continue
            score = (r["escape_share_robot"], r["escape_radius_m"]["median"], -r["threshold"])
            if best is None or score > best[0]:
                best = (score, {"setting": key, **r})
    return None if best is None else best[1]
