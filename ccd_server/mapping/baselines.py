"""The occupancy baselines the paper argues against (docs/MODEL.md, "Standard occupancy baseline").

- ``LogOddsGrid``: Elfes' Bayesian occupancy grid on the fine raster, fed with the same readings
  and the same cone table as the fuzzy map. Each reading adds, at every point of its cone,
  ``log(p / (1 - p))`` (prior 0.5, so l0 = 0) with ``p = p_occupied`` in the echo band
  ``|rho - r| < delta_r``, ``p = p_free`` in front of it (``rho < r - delta_r``) and nothing
  behind; a "no echo" reading (NaN) adds ``p_free`` up to the maximum range. Log-odds are clamped
  to ``+-logodds_clamp`` after each reading, so readings are applied strictly in the order given.
- ``binary_occupancy``: the paper's Fig. 8 grid: a cell is fully occupied as soon as any of its
  points is probably occupied, however little of the cell the obstacle covers.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from wsn_common.config import BaselineConfig, SensorModelConfig
from wsn_common.errors import ConfigError
from ccd_server.mapping.cones import ConeTable
from wsn_common.geometry import Grid, SensorArray

OCCUPIED = 1
"""Value of an occupied cell or point in the binary grids (free or unknown is 0)."""


def logit(p):
    """log(p / (1 - p)) for probabilities in (0, 1)."""
    p = np.asarray(p, dtype=float)
    return np.log(p) - np.log1p(-p)


@njit(cache=True)
def _logodds_kernel(sensor_index, ranges, offsets, rho, points, max_range, dr, l_occ, l_free, clamp, lo):
    for i in range(sensor_index.shape[0]):
        s = sensor_index[i]
        r = ranges[i]
        echo = not math.isnan(r)
        free_only = echo and math.copysign(1.0, r) < 0.0  # -r (-0.0 too): free up to the echo, no band
        if free_only:
            r = -r
            stop = r - dr
        elif not echo:
            stop = max_range[s]
        else:
            stop = r + dr
        for k in range(offsets[s], offsets[s + 1]):
            rh = rho[k]
            if rh >= stop:
                break
            if not echo or free_only or rh < r - dr:
                step = l_free
            elif rh > r - dr:
                step = l_occ
            else:
                continue  # exactly on the band's edge: neither in front nor in the band
            p = points[k]
            lo[p] = min(clamp, max(-clamp, lo[p] + step))


class LogOddsGrid:
    """Elfes' log-odds occupancy grid on the fine raster.

    Parameters
    ----------
    grid, sensors, model : raster, sensor placements, sonar model (delta_r_m).
    baseline : BaselineConfig, p_occupied, p_free, logodds_clamp.
    cones : ConeTable, optional; the fuzzy map's table can be shared, built if None.

    Attributes
    ----------
    logodds : (rows, cols) float64, log-odds of occupancy; 0 = unknown (p = 0.5).
    """

    def __init__(self, grid: Grid, sensors: SensorArray, model: SensorModelConfig,
                 baseline: BaselineConfig, cones: ConeTable | None = None):
        self.grid, self.model, self.baseline = grid, model, baseline
        self.cones = ConeTable.build(grid, sensors, model) if cones is None else cones
        if self.cones.shape != grid.shape or self.cones.n_sensors != len(sensors):
            raise ConfigError("cone table does not match the grid or the sensor array")
        self._flat = np.zeros(self.cones.n_points, dtype=np.float64)
        self.logodds = self._flat.reshape(grid.shape)
        self._l_occ = float(logit(baseline.p_occupied))
        self._l_free = float(logit(baseline.p_free))

    def apply(self, sensor_index, ranges) -> None:
        """Apply readings in the order given.

        Parameters
        ----------
        sensor_index : (k,) int, positions into the SensorArray.
        ranges : (k,) float, metres; NaN = no echo; a negative range -r is free space in front
            of an echo at r with no occupied band (an echo the CCD knows is a robot's), as in
            ``FuzzyMap.apply``.
        """
        idx = np.ascontiguousarray(sensor_index, dtype=np.int64).ravel()
        rng = np.ascontiguousarray(ranges, dtype=np.float64).ravel()
        if rng.shape != idx.shape:
            raise ConfigError(f"{idx.size} sensor indices but {rng.size} ranges")
        if idx.size and (idx.min() < 0 or idx.max() >= self.cones.n_sensors):
            raise ConfigError(f"sensor index out of range 0..{self.cones.n_sensors - 1}")
        c = self.cones
        _logodds_kernel(idx, rng, c.offsets, c.rho, c.points, c.max_range_m, c.delta_r_m,
                        self._l_occ, self._l_free, float(self.baseline.logodds_clamp), self._flat)

    def probability(self) -> np.ndarray:
        """(rows, cols) float64 occupancy probability, 0.5 where nothing was seen."""
        return 0.5 * (1.0 + np.tanh(0.5 * self.logodds))


def _cell_blocks(grid: Grid, a: np.ndarray) -> np.ndarray:
    k = grid.points_per_cell
    if a.shape != grid.shape:
        raise ConfigError(f"expected a raster of shape {grid.shape}, got {a.shape}")
    return a.reshape(grid.n_cell_rows, k, grid.n_cell_cols, k)


def binary_occupancy_cells(grid: Grid, logodds: np.ndarray, occupied_probability: float) -> np.ndarray:
    """The paper's binary grid at cell resolution, (n_cell_rows, n_cell_cols) uint8.

    A cell is ``OCCUPIED`` when any of its points has probability > ``occupied_probability``.
    ``logodds`` is a (rows, cols) raster (``LogOddsGrid.logodds``).
    """
    occupied = np.asarray(logodds, dtype=float) > float(logit(occupied_probability))
    blocked = np.asarray(_cell_blocks(grid, occupied).any(axis=(1, 3)))
    return (blocked * OCCUPIED).astype(np.uint8)


def binary_occupancy(grid: Grid, logodds: np.ndarray, occupied_probability: float) -> np.ndarray:
    """The binary cell grid drawn on the fine raster, (rows, cols) uint8: every point of an occupied cell is 1."""
    cells = binary_occupancy_cells(grid, logodds, occupied_probability)
    k = grid.points_per_cell
    return np.repeat(np.repeat(cells, k, axis=0), k, axis=1)


__all__ = ["OCCUPIED", "logit", "LogOddsGrid", "binary_occupancy", "binary_occupancy_cells"]
