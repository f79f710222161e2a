"""Figures of a map file: the fuzzy map next to the binary occupancy grid, and robot runs.

Everything here reads the arrays of a map file (``build-map``'s ``.npz``, the ``ccd/map``
reply; see :func:`ccd_server.mapping.map_core.map_arrays`): 2-D rasters with row 0 at the **top** of the
area, plus ``x_m`` / ``y_m`` (point centres, metres) and ``resolution_m``. Images are drawn with
``extent`` in metres and ``origin="upper"``, so axes read in world coordinates with the origin at
the bottom-left, as everywhere in the project.

Conventions of the drawings (the paper's Figs. 8 and 9):

- the fuzzy map is S as a grey scale, **light = safe, dark = unsafe**; unknown (NaN) points are
  drawn in a tint of their own;
- the binary occupancy grid is dark where a cell is occupied;
- ground-truth obstacles are outlined in red along the raster's point edges (exactly the points
  the world marks as inside an obstacle), the ``S = safe_threshold`` contour is dashed blue;
- thin lines mark the cells; the paper's cell IDs are written in the top-left cells (all cells
  when the area is small enough for the numbers to stay legible);
- the zoom panels tint green the points the robot's centre can reach from the centre of cell 1
  with its footprint clear (the planner's test: S >= safe_threshold everywhere under the disc of
  ``robot_radius_m``), on the fuzzy map and, with S = 1 - occupancy, on the binary grid: the
  paper's story is whether that region leaves cell 1.

No pyplot: every function builds its own :class:`matplotlib.figure.Figure` on an Agg canvas, so
nothing leaks into global state and the module is safe in servers and tests.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from wsn_common.config import PlannerConfig
from ccd_server.planning.costmap import CostField

TRUTH_COLOR = "tab:red"
CONTOUR_COLOR = "tab:blue"
UNKNOWN_COLOR = "#c9b458"  # NaN (no evidence at all) in the S image
GRID_COLOR = "#7f7f7f"
REACH_COLOR = (0.15, 0.75, 0.25)  # where the robot can go from the centre of cell 1
REACH_ALPHA = 0.35
LABEL_ALL_CELLS_MAX = 64  # label every cell when the area has at most this many
LABEL_CORNER_CELLS = 3  # otherwise the top-left LABEL_CORNER_CELLS x LABEL_CORNER_CELLS cells
ZOOM_CELLS = 4  # the zoom panel shows the top-left ZOOM_CELLS x ZOOM_CELLS cells
CROP_MARGIN_CELLS = 2  # plot_trajectories(crop=True): cells shown around the runs
CROP_LABEL_ALL_MAX = 150  # label every cell of a cropped view with at most this many
RUN_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")
DPI = 150


# --------------------------------------------------------------------------------------------
# Raster geometry recovered from the arrays
# --------------------------------------------------------------------------------------------


class _Frame:
    """Sizes of the raster and of its cells, read from a map file's arrays."""

    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        cell_id = np.asarray(arrays["cell_id"])
        self.res = float(np.asarray(arrays["resolution_m"]))
        self.rows, self.cols = cell_id.shape
        self.width = self.cols * self.res
        self.height = self.rows * self.res
        first_row = cell_id[0]
        self.k = int(np.count_nonzero(first_row == first_row[0]))  # points per cell side
        self.cell_m = self.k * self.res
        self.n_cell_rows = self.rows // self.k
        self.n_cell_cols = self.cols // self.k
        self.cell_id = cell_id

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return (0.0, self.width, 0.0, self.height)

    def cell_label(self, r: int, c: int) -> int:
        return int(self.cell_id[r * self.k, c * self.k])

    def cell_center(self, r: int, c: int) -> tuple[float, float]:
        return ((c + 0.5) * self.cell_m, self.height - (r + 0.5) * self.cell_m)


def _grey_cmap() -> ListedColormap:
    grey = np.linspace(0.0, 1.0, 256)
    return ListedColormap(np.stack([grey, grey, grey], axis=1), name="safe_grey").with_extremes(
        bad=UNKNOWN_COLOR)


def _mask_edges(mask: np.ndarray, frame: _Frame) -> np.ndarray:
    """Segments (n, 2, 2) along the point edges between True and False points of ``mask``.

    Edges on the raster border are included, so an obstacle against a wall is closed.
    """
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    res, h = frame.res, frame.height
    segs = []
    # horizontal edges: between padded rows i and i+1 -> raster edge at row index i (top of row i)
    hi, hj = np.nonzero(m[1:, 1:-1] != m[:-1, 1:-1])
    y = h - hi * res
    segs.append(np.stack([np.stack([hj * res, y], 1), np.stack([(hj + 1) * res, y], 1)], 1))
    vi, vj = np.nonzero(m[1:-1, 1:] != m[1:-1, :-1])
    x = vj * res
    segs.append(np.stack([np.stack([x, h - vi * res], 1), np.stack([x, h - (vi + 1) * res], 1)], 1))
    return np.concatenate(segs, axis=0).astype(float) if segs else np.zeros((0, 2, 2))


# --------------------------------------------------------------------------------------------
# Drawing helpers (one Axes each)
# --------------------------------------------------------------------------------------------


def _draw_cells(ax, frame: _Frame, *, labels: str = "corner", fontsize: float = 6.0,
                box: tuple[int, int, int, int] | None = None) -> None:
    """Cell lines and the paper's cell IDs. ``labels``: 'corner', 'all' or 'none'.

    ``box`` = (row0, row1, col0, col1), half-open cell ranges (row 0 = top), limits everything to
    those cells; 'corner' labels the top-left ``LABEL_CORNER_CELLS`` square of the box.
    """
    r0, r1, c0, c1 = (0, frame.n_cell_rows, 0, frame.n_cell_cols) if box is None else box
    cm, h = frame.cell_m, frame.height
    xs = np.arange(c0, c1 + 1) * cm
    ys = h - np.arange(r0, r1 + 1) * cm
    lines = ([[(x, h - r1 * cm), (x, h - r0 * cm)] for x in xs]
             + [[(c0 * cm, y), (c1 * cm, y)] for y in ys])
    ax.add_collection(LineCollection(lines, colors=GRID_COLOR, linewidths=0.4, alpha=0.8, zorder=3))
    if labels == "none":
        return
    if labels == "corner":
        r1, c1 = min(r1, r0 + LABEL_CORNER_CELLS), min(c1, c0 + LABEL_CORNER_CELLS)
    for r in range(r0, r1):
        for c in range(c0, c1):
            ax.text((c + 0.06) * cm, h - (r + 0.06) * cm, str(frame.cell_label(r, c)), fontsize=fontsize,
                    ha="left", va="top", color="black", zorder=6,
                    bbox=dict(boxstyle="round,pad=0.12", fc="white", ec="none", alpha=0.75))


def _draw_truth(ax, arrays: Mapping[str, np.ndarray], frame: _Frame, lw: float = 1.2) -> None:
    truth = np.asarray(arrays["truth"]).astype(bool)
    if truth.any():
        ax.add_collection(LineCollection(_mask_edges(truth, frame), colors=TRUTH_COLOR,
                                         linewidths=lw, zorder=5))


def _draw_safe_contour(ax, arrays: Mapping[str, np.ndarray], lw: float = 0.9) -> None:
    s = np.asarray(arrays["S"], dtype=float)
    level = float(np.asarray(arrays["safe_threshold"]))
    s = np.where(np.isnan(s), 0.0, s)  # unknown is never safe
    if s.min() < level < s.max():
        x = np.asarray(arrays["x_m"], dtype=float)
        y = np.asarray(arrays["y_m"], dtype=float)
        ax.contour(x, y[::-1], s[::-1], levels=[level], colors=CONTOUR_COLOR, linewidths=lw,
                   linestyles="--", zorder=4)


def reachable_from(s: np.ndarray, resolution_m: float, safe_threshold: float, radius_m: float,
                   start_rc: tuple[int, int]) -> np.ndarray:
    """Raster points a disc robot's centre can reach from ``start_rc`` with its footprint safe.

    Parameters
    ----------
    s : np.ndarray
        (rows, cols) safe memberships (NaN = unknown, never safe), row 0 = top.
    resolution_m, safe_threshold, radius_m : float
        Raster spacing (m), the planner's threshold, the robot's radius (m).
    start_rc : (int, int)
        Raster (row, col) of the start.

    Returns
    -------
    np.ndarray
        (rows, cols) bool; 4-connected flood fill of the non-lethal points, which is exactly what
        the 8-connected planner without corner cutting can reach. All False if the start is lethal.
    """
    field = CostField(s.shape, resolution_m, PlannerConfig(safe_threshold=safe_threshold), radius_m)
    s = np.asarray(s, dtype=float)
    field.update(s, 1.0 - np.nan_to_num(s, nan=0.0), None)
    free = ~np.asarray(field.lethal)
    reach = np.zeros_like(free)
    if not free[start_rc]:
        return reach
    reach[start_rc] = True
    while True:
        grown = reach.copy()
        grown[1:] |= reach[:-1]
        grown[:-1] |= reach[1:]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= free
        if np.array_equal(grown, reach):
            return reach
        reach = grown


def _verdict(reach: np.ndarray, frame: _Frame) -> str:
    """What the region reachable from cell 1 means: out past cell 1's neighbours (the paper's
    way out), only into those neighbours, or nowhere."""
    near = [frame.cell_label(r, c) for r in range(min(2, frame.n_cell_rows))
            for c in range(min(2, frame.n_cell_cols))]  # cell 1 and its neighbours
    reached = set(np.unique(frame.cell_id[reach]).tolist())
    if reached - set(near):
        return "gets out of cell 1"
    if reached - {near[0]}:
        return f"enters {', '.join(str(c) for c in sorted(reached - {near[0]}))}, no way out"
    return "cannot leave cell 1"


def _draw_reach(ax, reach: np.ndarray, frame: _Frame) -> None:
    rgba = np.zeros(reach.shape + (4,))
    rgba[..., :3] = REACH_COLOR
    rgba[..., 3] = np.where(reach, REACH_ALPHA, 0.0)
    ax.imshow(rgba, extent=frame.extent, origin="upper", interpolation="nearest", zorder=2)


def _draw_s(ax, arrays: Mapping[str, np.ndarray], frame: _Frame):
    s = np.ma.masked_invalid(np.asarray(arrays["S"], dtype=float))
    return ax.imshow(s, cmap=_grey_cmap(), vmin=0.0, vmax=1.0, extent=frame.extent, origin="upper",
                     interpolation="nearest", zorder=1)


def _finish_axes(ax, frame: _Frame, title: str, box: tuple[int, int, int, int] | None = None) -> None:
    r0, r1, c0, c1 = (0, frame.n_cell_rows, 0, frame.n_cell_cols) if box is None else box
    ax.set_xlim(c0 * frame.cell_m, c1 * frame.cell_m)
    ax.set_ylim(frame.height - r1 * frame.cell_m, frame.height - r0 * frame.cell_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)


def _legend_handles(arrays: Mapping[str, np.ndarray], robot: bool = False) -> list:
    level = float(np.asarray(arrays["safe_threshold"]))
    h = [Line2D([], [], color=TRUTH_COLOR, lw=1.2, label="obstacle (ground truth)"),
         Line2D([], [], color=CONTOUR_COLOR, lw=0.9, ls="--", label=f"S = {level:g} (safe threshold)")]
    if robot:
        r = float(np.asarray(arrays["robot_radius_m"]))
        h.append(Line2D([], [], color="tab:green", lw=1.0, label=f"robot footprint (r = {r:g} m)"))
        h.append(Line2D([], [], ls="none", marker="s", ms=8, color=REACH_COLOR, alpha=REACH_ALPHA + 0.2,
                        label="reachable from cell 1"))
    return h


def _crop_box(frame: _Frame, xy: np.ndarray, margin_cells: int) -> tuple[int, int, int, int]:
    """Cell ranges (row0, row1, col0, col1) holding every point of ``xy`` (k, 2), plus a margin."""
    if xy.size == 0:
        return (0, frame.n_cell_rows, 0, frame.n_cell_cols)
    cols = np.floor(xy[:, 0] / frame.cell_m).astype(int)
    rows = np.floor((frame.height - xy[:, 1]) / frame.cell_m).astype(int)
    return (max(0, int(rows.min()) - margin_cells), min(frame.n_cell_rows, int(rows.max()) + 1 + margin_cells),
            max(0, int(cols.min()) - margin_cells), min(frame.n_cell_cols, int(cols.max()) + 1 + margin_cells))


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)


# --------------------------------------------------------------------------------------------
# Public
# --------------------------------------------------------------------------------------------


def plot_static_map(arrays: Mapping[str, np.ndarray], path: Path, title: str, *, zoom: bool = True) -> None:
    """The fuzzy map (Fig. 9) and the binary occupancy grid (Fig. 8) side by side, as a PNG.

    Parameters
    ----------
    arrays : mapping of str to np.ndarray
        A map file: ``S``, ``occupancy``, ``truth``, ``cell_id`` (all (rows, cols), row 0 = top),
        ``x_m`` (cols,), ``y_m`` (rows,), ``resolution_m``, ``safe_threshold``,
        ``robot_radius_m`` (0-d).
    path : Path
        Output PNG file (its folder is created).
    title : str
        Figure title (e.g. the scenario name).
    zoom : bool
        Add a second row: both maps on the top-left ``ZOOM_CELLS`` x ``ZOOM_CELLS`` cells, every
        cell labelled, the robot's footprint drawn at the centre of cell 1 and the points it can
        reach from there tinted green.
    """
    frame = _Frame(arrays)
    label_mode = "all" if frame.n_cell_rows * frame.n_cell_cols <= LABEL_ALL_CELLS_MAX else "corner"
    fig = _new_figure(11.0, 10.6 if zoom else 5.6)
    axes = np.atleast_2d(fig.subplots(2 if zoom else 1, 2))
    fig.suptitle(title, fontsize=12)
    occ_s = 1.0 - np.clip(np.asarray(arrays["occupancy"], dtype=float), 0.0, 1.0)
    occ_arrays = {**arrays, "S": occ_s}

    ax = axes[0, 0]
    im = _draw_s(ax, arrays, frame)
    _draw_cells(ax, frame, labels=label_mode, fontsize=5.0)
    _draw_truth(ax, arrays, frame, lw=0.8)
    _draw_safe_contour(ax, arrays, lw=0.6)
    _finish_axes(ax, frame, "fuzzy map: safe set S (light = safe, dark = unsafe)")
    cb = fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.5, pad=0.02)
    cb.set_label("S (fuzzy map), 1 - occupied (binary grid)", fontsize=8)
    cb.ax.tick_params(labelsize=7)

    ax = axes[0, 1]
    _draw_s(ax, occ_arrays, frame)
    _draw_cells(ax, frame, labels=label_mode, fontsize=5.0)
    _draw_truth(ax, arrays, frame, lw=0.8)
    _finish_axes(ax, frame, "binary occupancy grid (dark = occupied cell)")

    if not zoom:
        axes[0, 0].legend(handles=_legend_handles(arrays), loc="lower right", fontsize=7, framealpha=0.85)
        _save(fig, path)
        return
    box = (0, min(ZOOM_CELLS, frame.n_cell_rows), 0, min(ZOOM_CELLS, frame.n_cell_cols))
    radius = float(np.asarray(arrays["robot_radius_m"]))
    threshold = float(np.asarray(arrays["safe_threshold"]))
    cx, cy = frame.cell_center(0, 0)
    start = (frame.k // 2, frame.k // 2)  # the centre point of cell 1
    for col, (data, what) in enumerate(((arrays, "fuzzy map"), (occ_arrays, "binary grid"))):
        ax = axes[1, col]
        _draw_s(ax, data, frame)
        reach = reachable_from(np.asarray(data["S"], dtype=float), frame.res, threshold, radius, start)
        _draw_reach(ax, reach, frame)
        _draw_cells(ax, frame, labels="all", fontsize=8.0, box=box)
        _draw_truth(ax, arrays, frame, lw=1.5)
        if col == 0:
            _draw_safe_contour(ax, arrays, lw=1.1)
        ax.add_patch(Circle((cx, cy), radius, fill=False, ec="tab:green", lw=1.2, zorder=7))
        ax.plot([cx], [cy], marker="+", color="darkgreen", ms=7, zorder=7)
        _finish_axes(ax, frame, f"{what}, top-left {box[1]} x {box[3]} cells: the robot {_verdict(reach, frame)}",
                     box=box)
    axes[1, 0].legend(handles=_legend_handles(arrays, robot=True), loc="lower right", fontsize=7,
                      framealpha=0.85)
    _save(fig, path)


def plot_trajectories(arrays: Mapping[str, np.ndarray], runs: Sequence[Mapping], path: Path, title: str,
                      *, goal_xy: tuple[float, float] | None = None, crop: bool = True) -> None:
    """Robot runs drawn over the final fuzzy map, as a PNG.

    Parameters
    ----------
    arrays : mapping of str to np.ndarray
        A map file (see :func:`plot_static_map`); S is the background, truth the obstacles.
    runs : sequence of mappings
        One per run (a robot client's trace): ``trajectory`` rows ``[t, x, y, cell]`` (s, m, m,
        cell ID), ``plans`` rows ``[t, plan_id, reason, n_waypoints, x, y, cell]`` (where the robot
        was when it received a new plan), and optionally ``mode`` or ``robot_id`` (the label) and
        ``arrived`` (bool).
    path : Path
        Output PNG file (its folder is created).
    title : str
        Figure title.
    goal_xy : (float, float), optional
        The goal, metres; drawn as a star when given.
    crop : bool
        Show only the cells around the runs, the goal and the obstacles (``CROP_MARGIN_CELLS``
        more on each side) instead of the whole area.
    """
    frame = _Frame(arrays)
    tracks = [np.asarray(run.get("trajectory", []), dtype=float).reshape(-1, 4) for run in runs]
    marks = [np.array([[float(p[4]), float(p[5])] for p in run.get("plans", [])]).reshape(-1, 2)
             for run in runs]
    box = None
    if crop:
        ti = np.argwhere(np.asarray(arrays["truth"]).astype(bool))
        pts = [t[:, 1:3] for t in tracks] + marks
        pts.append(np.stack([(ti[:, 1] + 0.5) * frame.res, frame.height - (ti[:, 0] + 0.5) * frame.res], 1))
        if goal_xy is not None:
            pts.append(np.asarray(goal_xy, dtype=float).reshape(1, 2))
        box = _crop_box(frame, np.concatenate(pts, axis=0), CROP_MARGIN_CELLS)
    r0, r1, c0, c1 = box if box is not None else (0, frame.n_cell_rows, 0, frame.n_cell_cols)
    n_view = (r1 - r0) * (c1 - c0)
    aspect = (r1 - r0) / max(c1 - c0, 1)  # height / width of the view
    if aspect >= 1.0:
        fig_h = 9.0
        fig_w = float(np.clip(fig_h / aspect + 1.8, 6.0, 11.0))
    else:
        fig_w = 9.0
        fig_h = float(np.clip(fig_w * aspect + 1.8, 4.5, 11.0))
    fig = _new_figure(fig_w, fig_h)
    ax = fig.subplots(1, 1)
    im = _draw_s(ax, arrays, frame)
    _draw_cells(ax, frame, labels="all" if n_view <= CROP_LABEL_ALL_MAX else "corner",
                fontsize=6.0, box=box)
    _draw_truth(ax, arrays, frame, lw=1.0)
    _draw_safe_contour(ax, arrays, lw=0.6)
    handles = _legend_handles(arrays)
    for i, (run, traj, pxy) in enumerate(zip(runs, tracks, marks)):
        color = RUN_COLORS[i % len(RUN_COLORS)]
        label = str(run.get("mode") or run.get("robot_id") or f"run {i + 1}")
        if traj.shape[0]:
            ax.plot(traj[:, 1], traj[:, 2], color=color, lw=1.8, zorder=8)
            ax.plot(traj[0, 1], traj[0, 2], marker="o", ms=8, mfc="white", mec=color, mew=1.6, zorder=9)
            arrived = bool(run.get("arrived", False))
            ax.plot(traj[-1, 1], traj[-1, 2], marker="s" if arrived else "X", ms=8, color=color,
                    mec="black", mew=0.6, zorder=9)
        if pxy.shape[0]:
            ax.scatter(pxy[:, 0], pxy[:, 1], marker="^", s=36, c=color, edgecolors="black",
                       linewidths=0.5, zorder=10)
        n = pxy.shape[0]
        status = "" if "arrived" not in run else (", arrived" if run["arrived"] else ", did not arrive")
        handles.append(Line2D([], [], color=color, lw=1.8,
                              label=f"{label} ({n} plan{'' if n == 1 else 's'}{status})"))
    handles += [
        Line2D([], [], ls="none", marker="o", mfc="white", mec="black", label="start"),
        Line2D([], [], ls="none", marker="s", color="grey", mec="black", label="end (arrived)"),
        Line2D([], [], ls="none", marker="X", color="grey", mec="black", label="end (not arrived)"),
        Line2D([], [], ls="none", marker="^", color="grey", mec="black", label="new plan received"),
    ]
    if goal_xy is not None:
        ax.plot(goal_xy[0], goal_xy[1], marker="*", ms=15, color="gold", mec="black", zorder=11)
        handles.append(Line2D([], [], ls="none", marker="*", ms=10, color="gold", mec="black", label="goal"))
    _finish_axes(ax, frame, title, box=box)
    cb = fig.colorbar(im, ax=ax, shrink=0.7, pad=0.02)
    cb.set_label("S (light = safe)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    fig.legend(handles=handles, loc="outside lower center", ncols=3 if fig_w >= 7.5 else 2, fontsize=7,
               framealpha=0.9)
    _save(fig, path)


__all__ = ["plot_static_map", "plot_trajectories", "reachable_from"]


def plot_calibration(doc: Mapping, path: Path) -> None:
    """The calibration's trade-off (``ccd-server calibrate``), as a PNG.

    Left: per sensor setting (one line through its thresholds), the share of layouts with a
    false-safe placement (symlog axis) against the share of layouts the robot escapes cell 1 from
    (of those a perfect map lets it escape from): an honest setting sits on the left edge, a
    useful one high up. Right: the same escape share against the threshold; filled markers where
    no layout had a false-safe placement, hollow where some had. The chosen setting is starred.
    """
    table = doc["table"]
    chosen = doc.get("chosen")
    robot = float(doc["robot_radius_m"])
    n = max(int(doc["layouts"]), 1)
    fig = _new_figure(12.0, 5.4)
    left, right = fig.subplots(1, 2)
    fig.suptitle(f"safe-threshold calibration: {doc['layouts']} random layouts, cells "
                 f"{', '.join(str(c) for c in doc['covered_cells'])} covered "
                 f"{100 * doc['area_coverage']['min']:.0f}-{100 * doc['area_coverage']['max']:.0f} %; "
                 f"robot r = {robot:g} m", fontsize=11)
    cmap = matplotlib.colormaps["tab20"]
    for k, (key, rows) in enumerate(table.items()):
        color = cmap(k % 20)
        style = "-" if "dombi" in key else "--"
        t = np.array([r["threshold"] for r in rows])
        fs = 100 * np.array([r["layouts_with_false_safe"] for r in rows]) / n
        esc = 100 * np.array([r["escape_share_robot"] for r in rows])
        left.plot(fs, esc, style, color=color, lw=1.0, marker="o", ms=3, label=key)
        right.plot(t, esc, style, color=color, lw=1.0)
        clean = fs == 0
        right.scatter(t[clean], esc[clean], color=color, s=14, zorder=3)
        right.scatter(t[~clean], esc[~clean], facecolors="none", edgecolors=color, s=14, zorder=3)
    if chosen is not None:
        star = dict(marker="*", ms=14, color="gold", mec="k", zorder=5, ls="none")
        left.plot([100 * chosen["layouts_with_false_safe"] / n], [100 * chosen["escape_share_robot"]],
                  label=f"chosen: {chosen['setting']}, T = {chosen['threshold']:g}", **star)
        right.plot([chosen["threshold"]], [100 * chosen["escape_share_robot"]], **star)
    lin = 100.0 / n  # one layout, in %: the symlog axis is linear below it
    left.set_xscale("symlog", linthresh=lin)
    left.axvspan(-lin / 2, lin / 2, color=REACH_COLOR, alpha=0.25, lw=0, label="no false-safe placement")
    left.set_xlim(-lin / 2, 100)
    left.set_xlabel("layouts with a false-safe robot placement (%, symlog)")
    left.set_ylabel("layouts the robot escapes cell 1 from (%)")
    left.set_title("false-safe vs passage: one line per setting, through its thresholds", fontsize=9)
    left.legend(fontsize=6, loc="upper left", framealpha=0.85, ncol=2)
    right.set_xlabel("safe threshold T")
    right.set_ylabel("layouts the robot escapes cell 1 from (%)")
    right.set_title("filled: no false-safe placement in any layout; hollow: some", fontsize=9)
    for ax in (left, right):
        ax.set_ylim(-3, 103)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3, lw=0.5)
    _save(fig, path)


LETHAL_COLOR = (0.85, 0.2, 0.2)  # c-space: centres where the robot's footprint meets S < T
LETHAL_ALPHA = 0.3


def plot_cspace(arrays: Mapping[str, np.ndarray], path: Path, title: str, *, radius_m: float,
                thresholds: Sequence[float], notes: Mapping[float, str] | None = None) -> None:
    """Fig. 9 with a real robot: its configuration space on the fuzzy map, one panel per threshold.

    Each panel shows the top-left ``ZOOM_CELLS`` x ``ZOOM_CELLS`` cells: S in grey, the obstacles
    in red outline, the dashed ``S = T`` contour, the centres the robot (planned as a disc of
    ``radius_m``) cannot take tinted red (its footprint meets a point with S < T, or the wall),
    and those it can reach from the centre of cell 1 tinted green. ``notes`` adds a line under a
    threshold's panel title (e.g. what the calibration measured there).
    """
    frame = _Frame(arrays)
    n = len(thresholds)
    if n == 0:
        raise ValueError("plot_cspace needs at least one threshold")
    fig = _new_figure(4.6 * n, 5.2)
    axes = np.atleast_1d(fig.subplots(1, n))
    fig.suptitle(title, fontsize=11)
    box = (0, min(ZOOM_CELLS, frame.n_cell_rows), 0, min(ZOOM_CELLS, frame.n_cell_cols))
    s = np.asarray(arrays["S"], dtype=float)
    start = (frame.k // 2, frame.k // 2)
    cx, cy = frame.cell_center(0, 0)
    for ax, t in zip(axes, thresholds):
        field = CostField(s.shape, frame.res, PlannerConfig(safe_threshold=float(t)), radius_m)
        field.update(s, 1.0 - np.nan_to_num(s, nan=0.0), None)
        lethal = np.asarray(field.lethal)
        rgba = np.zeros(lethal.shape + (4,))
        rgba[..., :3] = LETHAL_COLOR
        rgba[..., 3] = np.where(lethal, LETHAL_ALPHA, 0.0)
        _draw_s(ax, arrays, frame)
        ax.imshow(rgba, extent=frame.extent, origin="upper", interpolation="nearest", zorder=2)
        reach = reachable_from(s, frame.res, float(t), radius_m, start)
        _draw_reach(ax, reach, frame)
        _draw_cells(ax, frame, labels="all", fontsize=7.0, box=box)
        _draw_truth(ax, arrays, frame, lw=1.4)
        _draw_safe_contour(ax, {**arrays, "safe_threshold": np.asarray(float(t))}, lw=1.0)
        ax.add_patch(Circle((cx, cy), radius_m, fill=False, ec="tab:green", lw=1.2, zorder=7))
        head = f"T = {t:g}: the robot {_verdict(reach, frame)}"
        note = (notes or {}).get(float(t))
        _finish_axes(ax, frame, head if note is None else f"{head}\n{note}", box=box)
        ax.title.set_fontsize(8)
    handles = [Line2D([], [], color=TRUTH_COLOR, lw=1.2, label="obstacle (ground truth)"),
               Line2D([], [], color=CONTOUR_COLOR, lw=0.9, ls="--", label="S = T"),
               Line2D([], [], color="tab:green", lw=1.0, label=f"robot footprint (r = {radius_m:g} m)"),
               Line2D([], [], ls="none", marker="s", ms=8, color=LETHAL_COLOR, alpha=LETHAL_ALPHA + 0.2,
                      label="c-space obstacle (centre not allowed)"),
               Line2D([], [], ls="none", marker="s", ms=8, color=REACH_COLOR, alpha=REACH_ALPHA + 0.2,
                      label="reachable from cell 1")]
    axes[0].legend(handles=handles, loc="lower right", fontsize=6, framealpha=0.85)
    _save(fig, path)
