"""The map's part of a cost field, computed once for every robot of one radius (pure).

A robot's ``CostField`` is the footprint test on S and the quantised weights of U (the map's
part) plus overlays that are the robot's own (its cleared disc and body, the other robots'
discs). The map's part depends on nothing but S, U and the radius, so robots of one size share
it: on a map change a ``FootprintLayer`` runs the footprint test and the weights once, over the
change's window, and hands back the points whose footprint flag or weight changed; each robot's
field then takes just those points (``CostField.follow``) and redoes the footprint test only
around its own body. Twenty warehouse robots of 0.3 m on a 500 x 500 raster paid twenty window
refreshes for every map change before; now they pay one and twenty small copies.

The layer runs ``costmap._window_refresh`` with empty overlays, so its flags are exactly the
``base`` a ``CostField`` of that radius computes (same arithmetic, same kernel).
"""

from __future__ import annotations

import numpy as np

from ccd_server.planning.costmap import _window_refresh, update_window
from wsn_common.config import PlannerConfig
from wsn_common.discs import DISC_TOLERANCE, disc_half_widths
from wsn_common.regions import DirtyRegion


class FootprintLayer:
    """Footprint flags (``base``) and weights of one robot radius on the fine raster.

    Parameters
    ----------
    shape : tuple of int
        Raster shape ``(rows, cols)``.
    resolution_m : float
        Raster spacing, metres.
    planner : PlannerConfig
        ``safe_threshold``, ``risk_weight`` and ``cost_step``.
    robot_radius_m : float
        The radius of the robots that share it, metres.
    """

    def __init__(self, shape: tuple[int, int], resolution_m: float, planner: PlannerConfig,
                 robot_radius_m: float) -> None:
        self.shape = (int(shape[0]), int(shape[1]))
        self.resolution_m = float(resolution_m)
        self.config = planner
        self.robot_radius_m = float(robot_radius_m)
        radius_pts = self.robot_radius_m / self.resolution_m
        self.margin = int(np.floor(radius_pts + DISC_TOLERANCE))
        self._half = disc_half_widths(radius_pts)
        self.base = np.ones(self.shape, dtype=bool)  # the footprint test on S alone
        self.weight = np.full(self.shape, 1.0 + planner.risk_weight, dtype=np.float64)
        self._flags = np.ones(self.shape, dtype=bool)  # the kernel's "effective" output: == base here
        self._none = np.zeros(self.shape, dtype=bool)  # no body, no other robots, nothing cleared
        self._filled = False

    def update(self, s: np.ndarray, u: np.ndarray, region: DirtyRegion | None) -> np.ndarray:
        """Take the map's change inside ``region`` (None, and the first call: everywhere); return
        the sorted flat indices whose footprint flag or weight changed."""
        s, u, window = update_window(self.shape, self.margin, self._filled, s, u, region)
        self._filled = True
        if window.is_empty:
            return np.empty(0, dtype=np.int64)
        pc = self.config
        return _window_refresh(s, u, self._none, self.base, self._none, self._none, self._flags, self.weight,
                               window.row0, window.row1, window.col0, window.col1, self._half,
                               float(pc.safe_threshold), float(pc.risk_weight), float(pc.cost_step), True)


__all__ = ["FootprintLayer"]
