"""Geometry conventions, fixed for the whole project (README, "Conventions").

- World frame in metres: origin at the **bottom-left** corner of the area, x right, y up.
- Cells carry the paper's IDs: 1..N row-major from the **top-left** cell (20 x 20 paper area:
  1 top-left, 20 top-right, 381 bottom-left, 400 bottom-right).
- The fine raster is a 2-D array ``[row, col]`` whose **row 0 is the top** of the area, so an
  image of it reads like the paper's figures and cell IDs grow row-major through it. The centre
  of raster point (i, j) is ``x = (j + 0.5) * res``, ``y = height - (i + 0.5) * res``.
- Headings are radians, counter-clockwise from +x.
- Sensors of the ``cell_corners`` layout: cell c gets ids ``4*(c-1) + k`` with k = 0 top-left,
  1 top-right, 2 bottom-left, 3 bottom-right corner, each heading diagonally into the cell.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from wsn_common.config import AreaConfig, ScenarioConfig, SensorLayoutConfig, SensorModelConfig
from wsn_common.errors import ConfigError, PlanningError


@dataclass(frozen=True)
class Grid:
    """Cells and fine raster of an area. All lengths in metres."""

    width_m: float
    height_m: float
    cell_m: float
    resolution_m: float

    @classmethod
    def from_config(cls, area: AreaConfig) -> "Grid":
        return cls(area.width_m, area.height_m, area.cell_m, area.resolution_m)

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def n_cell_cols(self) -> int:
        return int(round(self.width_m / self.cell_m))

    @property
    def n_cell_rows(self) -> int:
        return int(round(self.height_m / self.cell_m))

    @property
    def n_cells(self) -> int:
        return self.n_cell_cols * self.n_cell_rows

    @property
    def points_per_cell(self) -> int:
        """Fine raster points along one cell side."""
        return int(round(self.cell_m / self.resolution_m))

    @property
    def shape(self) -> tuple[int, int]:
        """Fine raster shape ``(rows, cols)``."""
        k = self.points_per_cell
        return (self.n_cell_rows * k, self.n_cell_cols * k)

    @property
    def x_m(self) -> np.ndarray:
        """Centre x of each raster column, shape (cols,), float64, metres (ascending)."""
        return (np.arange(self.shape[1]) + 0.5) * self.resolution_m

    @property
    def y_m(self) -> np.ndarray:
        """Centre y of each raster row, shape (rows,), float64, metres (descending: row 0 top)."""
        return self.height_m - (np.arange(self.shape[0]) + 0.5) * self.resolution_m

    # ---- cells ------------------------------------------------------------------------------
    def _check_cell(self, cell_id) -> np.ndarray:
        c = np.asarray(cell_id, dtype=np.int64)
        if np.any((c < 1) | (c > self.n_cells)):
            raise PlanningError(f"cell id out of range 1..{self.n_cells}: {cell_id}")
        return c

    def cell_row_col(self, cell_id):
        """Cell row (0 = top) and column (0 = left) of a cell ID (scalar or array); an ID outside
        1..N is an impossible query (``PlanningError``)."""
        c = self._check_cell(cell_id) - 1
        return c // self.n_cell_cols, c % self.n_cell_cols

    def cell_from_row_col(self, row, col):
        return np.asarray(row) * self.n_cell_cols + np.asarray(col) + 1

    def cell_center(self, cell_id) -> tuple:
        """World (x, y) of a cell's centre, metres."""
        r, c = self.cell_row_col(cell_id)
        x = (c + 0.5) * self.cell_m
        y = self.height_m - (r + 0.5) * self.cell_m
        if np.ndim(x) == 0:
            return float(x), float(y)
        return x, y

    def cell_bounds(self, cell_id) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of one cell, metres."""
        r, c = self.cell_row_col(int(cell_id))
        x0 = float(c) * self.cell_m
        y1 = self.height_m - float(r) * self.cell_m
        return x0, y1 - self.cell_m, x0 + self.cell_m, y1

    def cell_at(self, x, y):
        """Cell ID containing world point(s) (x, y); points on the far edges belong inside, points
        outside the area raise ``PlanningError``."""
        if np.ndim(x) == 0 and np.ndim(y) == 0:  # one point: plain floats (a node places 400 poses a second)
            xf, yf = float(x), float(y)
            if not (0.0 <= xf <= self.width_m and 0.0 <= yf <= self.height_m):
                raise PlanningError("point outside the area")
            col = min(int(xf / self.cell_m), self.n_cell_cols - 1)
            row = min(int((self.height_m - yf) / self.cell_m), self.n_cell_rows - 1)
            return row * self.n_cell_cols + col + 1
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if np.any((x < 0) | (x > self.width_m) | (y < 0) | (y > self.height_m)):
            raise PlanningError("point outside the area")
        col = np.minimum((x / self.cell_m).astype(np.int64), self.n_cell_cols - 1)
        row = np.minimum(((self.height_m - y) / self.cell_m).astype(np.int64), self.n_cell_rows - 1)
        out = self.cell_from_row_col(row, col)
        return int(out) if out.ndim == 0 else out

    def contains(self, x: float, y: float) -> bool:
        return 0.0 <= x <= self.width_m and 0.0 <= y <= self.height_m

    # ---- fine raster ------------------------------------------------------------------------
    def point_index(self, x, y):
        """Raster (row, col) of the point(s) nearest world (x, y), clipped into the raster."""
        if np.ndim(x) == 0 and np.ndim(y) == 0:  # one point: plain floats (every pose, every plan)
            rows, cols = self.shape
            j0 = math.floor(float(x) / self.resolution_m)
            i0 = math.floor((self.height_m - float(y)) / self.resolution_m)
            return min(max(i0, 0), rows - 1), min(max(j0, 0), cols - 1)
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        rows, cols = self.shape
        j = np.clip(np.floor(x / self.resolution_m).astype(np.int64), 0, cols - 1)
        i = np.clip(np.floor((self.height_m - y) / self.resolution_m).astype(np.int64), 0, rows - 1)
        if i.ndim == 0:
            return int(i), int(j)
        return i, j

    def point_xy(self, row, col):
        """World (x, y) of raster point centre(s)."""
        x = (np.asarray(col) + 0.5) * self.resolution_m
        y = self.height_m - (np.asarray(row) + 0.5) * self.resolution_m
        if np.ndim(x) == 0:
            return float(x), float(y)
        return x, y

    def cell_id_raster(self) -> np.ndarray:
        """The paper's cell ID of every raster point, shape ``self.shape``, int32."""
        k = self.points_per_cell
        rows, cols = self.shape
        r = np.arange(rows) // k
        c = np.arange(cols) // k
        return (r[:, None] * self.n_cell_cols + c[None, :] + 1).astype(np.int32)

    def cell_slice(self, cell_id) -> tuple[slice, slice]:
        """Raster slices covering one cell."""
        r, c = self.cell_row_col(int(cell_id))
        k = self.points_per_cell
        return slice(int(r) * k, int(r + 1) * k), slice(int(c) * k, int(c + 1) * k)

    def world_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Meshgrid (X, Y) of raster point centres, each shape ``self.shape``."""
        return np.meshgrid(self.x_m, self.y_m)


@dataclass(frozen=True)
class SensorArray:
    """Static sensor placements as parallel arrays, shape (n,) each.

    ``ids`` int64 (unique, the wire id), ``x_m``/``y_m`` position, ``heading_rad``,
    ``aperture_rad`` (full cone angle), ``max_range_m``.
    """

    ids: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    aperture_rad: np.ndarray
    max_range_m: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, index) -> "SensorArray":
        idx = np.asarray(index)
        return SensorArray(self.ids[idx], self.x_m[idx], self.y_m[idx], self.heading_rad[idx],
                           self.aperture_rad[idx], self.max_range_m[idx])

    @functools.cached_property
    def _sorted(self) -> tuple[np.ndarray, np.ndarray]:
        order = np.argsort(self.ids, kind="stable")
        return order, self.ids[order]

    def index_of(self, ids) -> np.ndarray:
        """Position of each id in this array, -1 where unknown. Vectorised (searchsorted)."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(self.ids) == 0:
            return np.full(ids.shape, -1, dtype=np.int64)
        order, sorted_ids = self._sorted
        pos = np.minimum(np.searchsorted(sorted_ids, ids), len(sorted_ids) - 1)
        return np.where(sorted_ids[pos] == ids, order[pos], -1).astype(np.int64)


_CORNERS = (  # (dx cells, dy from top in cells, heading) for k = 0..3
    (0, 0, -np.pi / 4),        # top-left corner, heading down-right
    (1, 0, -3 * np.pi / 4),    # top-right, heading down-left
    (0, 1, np.pi / 4),         # bottom-left, heading up-right
    (1, 1, 3 * np.pi / 4),     # bottom-right, heading up-left
)


def build_sensor_array(grid: Grid, layout: SensorLayoutConfig, model: SensorModelConfig) -> SensorArray:
    """Sensor placements of a layout, with the model's aperture and range where not overridden."""
    aperture = np.deg2rad(model.aperture_deg)
    if layout.kind == "explicit":
        s = sorted(layout.sensors, key=lambda p: p.id)
        for p in s:
            if not grid.contains(p.x_m, p.y_m):
                raise ConfigError(f"sensors.sensors: sensor {p.id} at ({p.x_m}, {p.y_m}) is outside the area")
        return SensorArray(
            ids=np.array([p.id for p in s], dtype=np.int64),
            x_m=np.array([p.x_m for p in s], dtype=float),
            y_m=np.array([p.y_m for p in s], dtype=float),
            heading_rad=np.array([p.heading_rad for p in s], dtype=float),
            aperture_rad=np.array([np.deg2rad(p.aperture_deg) if p.aperture_deg else aperture for p in s]),
            max_range_m=np.array([p.max_range_m or model.max_range_m for p in s], dtype=float),
        )
    stride = layout.vertex_stride
    cells = np.arange(1, grid.n_cells + 1)
    rows, cols = grid.cell_row_col(cells)
    ids, xs, ys, hs = [], [], [], []
    for k, (dx, dy, heading) in enumerate(_CORNERS):
        vcol = cols + dx
        vrow = rows + dy
        keep = (vcol % stride == 0) & (vrow % stride == 0)
        ids.append(4 * (cells[keep] - 1) + k)
        xs.append(vcol[keep] * grid.cell_m)
        ys.append(grid.height_m - vrow[keep] * grid.cell_m)
        hs.append(np.full(int(keep.sum()), heading))
    ids_a = np.concatenate(ids).astype(np.int64)
    order = np.argsort(ids_a)
    n = len(ids_a)
    return SensorArray(
        ids=ids_a[order],
        x_m=np.concatenate(xs).astype(float)[order],
        y_m=np.concatenate(ys).astype(float)[order],
        heading_rad=np.concatenate(hs)[order],
        aperture_rad=np.full(n, aperture),
        max_range_m=np.full(n, model.max_range_m),
    )


def scenario_sensors(cfg: ScenarioConfig) -> SensorArray:
    return build_sensor_array(Grid.from_config(cfg.area), cfg.sensors, cfg.sensor_model)
