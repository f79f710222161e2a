"""Raster <-> world conversions, and the checks that turn cost arrays into kernel inputs."""

from __future__ import annotations

import numpy as np

from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid


def rc_to_xy(grid: Grid, rc: np.ndarray) -> np.ndarray:
    """World (x, y) metres of raster points: (k, 2) int (row, col) -> (k, 2) float64."""
    rc = np.asarray(rc).reshape(-1, 2)
    x, y = grid.point_xy(rc[:, 0], rc[:, 1])
    return np.stack([np.asarray(x, dtype=float), np.asarray(y, dtype=float)], axis=1)


def xy_to_rc(grid: Grid, x_m: float, y_m: float) -> tuple[int, int]:
    """Raster (row, col) of the point nearest world (x, y), clipped into the raster."""
    r, c = grid.point_index(x_m, y_m)
    return int(r), int(c)


def inside(rc: tuple[int, int], shape: tuple[int, int]) -> bool:
    """Whether raster (row, col) lies in a raster of this shape."""
    return 0 <= rc[0] < shape[0] and 0 <= rc[1] < shape[1]


def writable(a: np.ndarray, dtype) -> np.ndarray:
    """C-contiguous, writable array (numba compiles read-only arrays as a separate type)."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return a if a.flags.writeable else a.copy()


def read_only(a: np.ndarray) -> np.ndarray:
    """Read-only view (numba compiles read-only arrays as a separate type: keep one signature)."""
    v = a.view()
    v.flags.writeable = False
    return v


def as_flat_costs(weight: np.ndarray, lethal: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Validated flat copies of a cost raster.

    Parameters
    ----------
    weight : np.ndarray
        (rows, cols) node weights, finite and > 0.
    lethal : np.ndarray
        (rows, cols) bool.

    Returns
    -------
    (np.ndarray, np.ndarray, (int, int))
        Flat float64 weights, flat bool lethal flags (both C-contiguous, writable) and the shape.

    Raises
    ------
    PlanningError
        Shapes differ or are not 2-D, or a weight is not finite and > 0.
    """
    weight = writable(weight, np.float64)
    lethal = writable(lethal, bool)
    if weight.ndim != 2 or weight.shape != lethal.shape:
        raise PlanningError(f"weight and lethal must be 2-D of one shape, got {weight.shape}, {lethal.shape}")
    if not np.all(np.isfinite(weight)) or np.any(weight <= 0):
        raise PlanningError("weights must be finite and > 0")
    return weight.ravel(), lethal.ravel(), (weight.shape[0], weight.shape[1])
