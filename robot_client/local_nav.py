"""The paper's baseline robot: it plans only from what its own short-range sensing has seen.

Pure logic. The robot starts knowing nothing and assumes unknown space is free (the usual
optimistic planner). Each step it senses the true obstacles within ``local_sensing_range_m``
of its centre (an idealised onboard ranger: every obstacle point in range is seen), adds them
to what it knows (inflated by its radius plus ``local_inflation_m``), and replans with the same D* Lite planner the CCD uses when its knowledge
changed. So a blockage far ahead is found only when the robot is near it, and the robot has to
turn back: the late discovery the paper's Fig. 11 describes.
"""

from __future__ import annotations

import numpy as np

from wsn_common.config import ScenarioConfig
from wsn_common.discs import dilate_disc
from wsn_common.geometry import Grid
from wsn_common.gridsearch import IncrementalPlanner, NoPath, Plan, rc_to_xy, xy_to_rc


class LocalNavigator:
    def __init__(self, cfg: ScenarioConfig, grid: Grid, goal_xy: tuple[float, float]) -> None:
        self.cfg = cfg
        self.grid = grid
        self.goal_xy = goal_xy
        self.known = np.zeros(grid.shape, dtype=bool)  # obstacle points seen so far
        # seen obstacles are inflated by the radius plus a clearance, as any onboard planner
        # does (a Nav2-style inflation), so it keeps a berth comparable to the fuzzy map's
        self.radius_pts = (cfg.robot.radius_m + cfg.robot.local_inflation_m) / grid.resolution_m
        self.edge_pts = cfg.robot.radius_m / grid.resolution_m
        self.sense_pts = cfg.robot.local_sensing_range_m / grid.resolution_m
        self.weight = np.ones(grid.shape)
        rows, cols = grid.shape
        self._ii, self._jj = np.mgrid[0:rows, 0:cols]
        self.lethal = self._lethal()
        self.planner = IncrementalPlanner(self.weight, self.lethal, xy_to_rc(grid, *goal_xy),
                                          resolution_m=grid.resolution_m,
                                          cost_tolerance=cfg.planner.waypoint_cost_tolerance)
        self.plan: Plan | NoPath | None = None
        self.replans = 0

    def _lethal(self, start_rc: tuple[int, int] | None = None) -> np.ndarray:
        """Inflated knowledge; near ``start_rc`` (within the clearance) only the robot's own
        radius counts, so a robot that finds itself inside the clearance band can back out."""
        lethal = dilate_disc(self.known, self.radius_pts)
        if start_rc is not None:
            tight = dilate_disc(self.known, self.edge_pts)
            near = ((self._ii - start_rc[0]) ** 2 + (self._jj - start_rc[1]) ** 2) <= self.radius_pts ** 2
            lethal[near] = tight[near]
        edge = int(np.ceil(self.edge_pts))  # the footprint must stay inside the area
        if edge:
            lethal[:edge, :] = lethal[-edge:, :] = True
            lethal[:, :edge] = lethal[:, -edge:] = True
        return lethal

    def _set_lethal(self, new_lethal: np.ndarray) -> None:
        changed = np.flatnonzero((new_lethal != self.lethal).reshape(-1))
        self.lethal = new_lethal
        if changed.size:
            self.planner.update(changed, self.weight, self.lethal)

    def sense(self, x: float, y: float, truth: np.ndarray) -> bool:
        """See the obstacles of ``truth`` (uint8 raster) near (x, y); True if knowledge grew."""
        r, c = self.grid.point_index(x, y)
        k = int(np.ceil(self.sense_pts))
        r0, r1 = max(0, r - k), min(self.grid.shape[0], r + k + 1)
        c0, c1 = max(0, c - k), min(self.grid.shape[1], c + k + 1)
        near = ((self._ii[r0:r1, c0:c1] - r) ** 2 + (self._jj[r0:r1, c0:c1] - c) ** 2) <= self.sense_pts ** 2
        seen = near & (truth[r0:r1, c0:c1] > 0) & ~self.known[r0:r1, c0:c1]
        if not seen.any():
            return False
        self.known[r0:r1, c0:c1] |= seen
        self._set_lethal(self._lethal())
        return True

    def replan(self, x: float, y: float) -> list[tuple[float, float]]:
        """A fresh plan from (x, y); [] when the robot knows no way to its goal."""
        start = xy_to_rc(self.grid, x, y)
        self._set_lethal(self._lethal(start))
        self.plan = self.planner.plan(start)
        self.replans += 1
        if not isinstance(self.plan, Plan):
            return []
        wps = [(float(p[0]), float(p[1])) for p in rc_to_xy(self.grid, self.plan.waypoints_rc)]
        wps[0] = (float(x), float(y))
        wps[-1] = self.goal_xy
        return wps
