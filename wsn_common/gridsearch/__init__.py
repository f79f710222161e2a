"""Path planning on the 8-connected fine raster: D* Lite (incremental), plus A* as the reference.

Modules, one concept each:

- :mod:`~wsn_common.gridsearch.edges`: the graph (edge-cost rule, no corner cutting, octile
  heuristic, :func:`path_cost`); every search and check uses its one :func:`edge_cost`.
- :mod:`~wsn_common.gridsearch.plans`: the answers, :class:`Plan` and :class:`NoPath`.
- :mod:`~wsn_common.gridsearch.dstar_lite`: :class:`IncrementalPlanner` (D* Lite: theory of
  operation there), over the compiled kernel in :mod:`~wsn_common.gridsearch.dstar_kernel`.
- :mod:`~wsn_common.gridsearch.astar`: :func:`astar`, plain A* from scratch.
- :mod:`~wsn_common.gridsearch.waypoints`: :func:`waypoints`, the string-pulled turning points,
  and :func:`polyline_supercover`, the raster points a robot steering between them drives over.
- :mod:`~wsn_common.gridsearch.raster`: raster <-> world (:func:`rc_to_xy`, :func:`xy_to_rc`).
"""

from __future__ import annotations

from wsn_common.gridsearch.astar import astar
from wsn_common.gridsearch.dstar_lite import IncrementalPlanner
from wsn_common.gridsearch.edges import edge_cost, octile, path_cost
from wsn_common.gridsearch.plans import NoPath, Plan
from wsn_common.gridsearch.raster import rc_to_xy, xy_to_rc
from wsn_common.gridsearch.waypoints import DEFAULT_COST_TOLERANCE, polyline_supercover, waypoints

__all__ = ["DEFAULT_COST_TOLERANCE", "IncrementalPlanner", "NoPath", "Plan", "astar", "edge_cost", "octile",
           "path_cost", "polyline_supercover", "rc_to_xy", "waypoints", "xy_to_rc"]
