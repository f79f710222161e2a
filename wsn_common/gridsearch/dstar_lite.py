"""D* Lite towards one fixed goal, with a moving start and changing costs (the Python layer).

Theory of operation
-------------------
:class:`IncrementalPlanner` is D* Lite (Koenig & Likhachev 2002, the optimised version of its
Fig. 4) on the graph of :mod:`wsn_common.gridsearch.edges`: it searches backwards from the goal,
so ``g(s)`` is the cost from s to the goal, and the robot's moving start only enters through the
heuristic and the key modifier ``km``. Invariants kept between calls:

- ``rhs(s) = min over neighbours s' of c(s, s') + g(s')`` for every s except the goal
  (``rhs(goal) = 0``), with the **current** costs;
- the priority queue holds exactly the locally inconsistent points (``g != rhs``), each with a
  key ``[min(g, rhs) + h(start, s) + km, min(g, rhs)]`` that is a lower bound of its current key.

:meth:`IncrementalPlanner.update` copies the new costs at the changed points, recomputes
``rhs`` of every point whose edges changed (the point and its 8 neighbours: the diagonals a
point guards against corner cutting join two of its orthogonal neighbours) and queues the ones
that became inconsistent; :meth:`IncrementalPlanner.plan` adds ``h(previous start, start)`` to
``km`` and runs ComputeShortestPath, which stops as soon as the start is consistent and no
queued key is smaller than the start's. The path is then read greedily: from the start, always
step to the neighbour minimising ``c + g``, preferring to keep the previous direction on ties.

Heuristic: octile distance times ``res * h_weight * (1 - 1e-9)``, with ``h_weight`` the
smallest weight ever seen (admissible and consistent). The tiny shrink matters: on plateaus of
equal weight the heuristic is exact, so a stale point and the start can have keys that tie in
real arithmetic, and rounding (a few ulp) would decide whether the stale point is processed
before the search stops; an unprocessed stale point on such a tie can trap the greedy path
read-out in a loop. Shrinking h turns every such tie into a strict inequality with a margin far
above rounding, which is exactly the order exact-arithmetic D* Lite uses. When an update brings
a smaller weight, ``h_weight`` is lowered and every queued key is recomputed (``km`` restarts
at 0); the same re-keying runs when ``km`` grows large, to keep rounding small.

The priority queue is an indexed binary heap: each queued point has exactly one slot, holding
its key, and the planner knows every point's slot, so a key changes in place (sift up or down)
and a point that turns consistent leaves at once; the heap never holds more slots than points.
The state (:class:`~wsn_common.gridsearch.dstar_kernel.DslState`) lives on the raster padded by
one never-passable point on each side, in flat numpy arrays owned by the planner; a lethal point
stores weight inf, so neighbour loops need neither bounds checks nor a separate lethal lookup. A
point that turns lethal has no edges, so no rhs depends on its g: :meth:`IncrementalPlanner.update`
sets its g and rhs to inf at once (it is consistent, and the search does not have to expand it).
All hot loops are the numba kernels of :mod:`wsn_common.gridsearch.dstar_kernel`; this layer only
validates, holds the scalars (start, km, heuristic scale) and packages results.
"""

from __future__ import annotations

import numpy as np

from wsn_common.errors import PlanningError
from wsn_common.gridsearch.dstar_kernel import (OP_COMPUTE, OP_INIT, OP_REKEY, OP_TOUCH, TOUCH_BAD_INDEX,
                                                TOUCH_BAD_WEIGHT, DslParams, DslState, dsl_run,
                                                extract_path)
from wsn_common.gridsearch.edges import octile
from wsn_common.gridsearch.plans import NoPath, Plan
from wsn_common.gridsearch.raster import as_flat_costs, inside, read_only, writable
from wsn_common.gridsearch.waypoints import DEFAULT_COST_TOLERANCE, make_plan
from wsn_common.protocol import NoPathDetail

_H_SHRINK = 1.0 - 1e-9  # heuristic safety factor (module docstring, "Heuristic")
_KM_REKEY_STEPS = 1e6  # re-key when km exceeds this many minimal raster steps

# placeholders for the arguments only OP_TOUCH reads (one compiled signature: read-only arrays)
_NO_INDEX = np.empty(0, dtype=np.int64)
_NO_WEIGHT = read_only(np.empty(0))
_NO_FLAG = read_only(np.empty(0, dtype=bool))


def _dsl_touch(state: DslState, params: DslParams, changed: np.ndarray, weight: np.ndarray,
               lethal: np.ndarray, repair: bool) -> tuple[int, float]:
    """``dsl_run(OP_TOUCH)``: returns (status, lowest new weight)."""
    status, lowest, _ = dsl_run(OP_TOUCH, state, params, changed, weight, lethal, repair)
    return status, lowest


def _dsl_compute(state: DslState, params: DslParams) -> int:
    """``dsl_run(OP_COMPUTE)``: returns the number of points expanded."""
    return dsl_run(OP_COMPUTE, state, params, _NO_INDEX, _NO_WEIGHT, _NO_FLAG, True)[2]


class IncrementalPlanner:
    """D* Lite towards one fixed goal, with a moving start and changing costs.

    Parameters
    ----------
    weight : np.ndarray
        (rows, cols) float64 node weights, finite and > 0 (copied).
    lethal : np.ndarray
        (rows, cols) bool (copied).
    goal_rc : (int, int)
        Raster (row, col) of the goal, row 0 = top. A new goal needs a new planner.
    resolution_m : float
        Raster spacing, metres: costs are metres x weight.
    cost_tolerance : float
        Waypoint shortcut tolerance (:func:`~wsn_common.gridsearch.waypoints.waypoints`;
        ``cfg.planner.waypoint_cost_tolerance``).

    Raises
    ------
    PlanningError
        Bad cost arrays, or a raster too large for the queue's int32 slots.
    """

    def __init__(self, weight: np.ndarray, lethal: np.ndarray, goal_rc: tuple[int, int], *,
                 resolution_m: float = 1.0, cost_tolerance: float = DEFAULT_COST_TOLERANCE) -> None:
        w, leth, shape = as_flat_costs(weight, lethal)
        rows, cols = shape
        self.shape = shape
        self.resolution_m = float(resolution_m)
        self.cost_tolerance = float(cost_tolerance)
        self.goal_rc = (int(goal_rc[0]), int(goal_rc[1]))
        self._h_weight = float(w.min())
        cp = cols + 2
        n = (rows + 2) * cp
        if n >= 2**31:
            raise PlanningError(f"raster {shape} too large for the planner's int32 queue slots")
        self._state = DslState.allocate(n)
        # padded costs (dstar_kernel's docstring): border points are lethal
        leth_padded = self._state.lethal.reshape(rows + 2, cp)
        leth_padded[:] = True
        leth_padded[1:-1, 1:-1] = leth.reshape(shape)
        w_padded = self._state.weight.reshape(rows + 2, cp)
        w_padded[:] = np.inf
        w_padded[1:-1, 1:-1] = np.where(leth, np.inf, w).reshape(shape)
        self._goal = self._pad(self.goal_rc) if inside(self.goal_rc, shape) else -1
        self._start = -1
        self._km = 0.0
        self._initialised = False
        self.resets = 0
        """How many times the search was restarted from scratch (a safety net; expected 0)."""

    def _pad(self, rc: tuple[int, int]) -> int:
        """Padded flat index of an in-raster (row, col)."""
        return (rc[0] + 1) * (self.shape[1] + 2) + rc[1] + 1

    def _inner(self, a: np.ndarray) -> np.ndarray:
        """View of a padded per-point array as (rows, cols), the border dropped (diagnostics)."""
        rows, cols = self.shape
        return a.reshape(rows + 2, cols + 2)[1:-1, 1:-1]

    def _h_scale(self) -> float:
        return self.resolution_m * self._h_weight * _H_SHRINK

    def _params(self) -> DslParams:
        """The scalars of the next kernel call."""
        rows, cols = self.shape
        cp = cols + 2
        start = self._start
        return DslParams(rows=rows, cols=cols, padded_cols=cp, goal=self._goal, start=start,
                         start_row=start // cp, start_col=start % cp, km=self._km,
                         h_scale=self._h_scale(), resolution_m=self.resolution_m)

    def _rekey(self) -> None:
        self._km = 0.0
        dsl_run(OP_REKEY, self._state, self._params(), _NO_INDEX, _NO_WEIGHT, _NO_FLAG, True)

    @property
    def h_weight(self) -> float:
        """The heuristic's weight (smallest weight seen so far)."""
        return self._h_weight

    def update(self, changed_flat_indices: np.ndarray, weight: np.ndarray, lethal: np.ndarray) -> None:
        """Costs changed at these flat (row-major) points: take their new values, repair lazily.

        Parameters
        ----------
        changed_flat_indices : array_like
            (k,) int flat indices (e.g. from :meth:`ccd_server.planning.costmap.CostField.update`);
            repeats are allowed. Points not listed are assumed unchanged.
        weight, lethal : np.ndarray
            The new full cost arrays, shape (rows, cols); only the listed points are read.

        Raises
        ------
        PlanningError
            Wrong array sizes, an index outside the raster or a listed weight not finite and
            > 0 (nothing is changed then).
        """
        idx = writable(changed_flat_indices, np.int64).reshape(-1)
        if idx.size == 0:
            return
        n = self.shape[0] * self.shape[1]
        w = read_only(np.asarray(weight, dtype=np.float64).reshape(-1))  # one compiled signature
        leth = read_only(np.asarray(lethal, dtype=bool).reshape(-1))
        if w.size != n or leth.size != n:
            raise PlanningError(f"weight and lethal must have {n} points")
        status, lowest = _dsl_touch(self._state, self._params(), idx, w, leth, self._initialised)
        if status == TOUCH_BAD_INDEX:
            raise PlanningError("changed index outside the raster")
        if status == TOUCH_BAD_WEIGHT:
            raise PlanningError("weights must be finite and > 0")
        if lowest < self._h_weight:
            self._h_weight = lowest
            if self._initialised:
                self._rekey()

    def _reset(self, start: int) -> None:
        self._start = start
        self._km = 0.0
        dsl_run(OP_INIT, self._state, self._params(), _NO_INDEX, _NO_WEIGHT, _NO_FLAG, True)
        self._initialised = True

    def plan(self, start_rc: tuple[int, int]) -> Plan | NoPath:
        """Best path from ``start_rc`` (raster row, col) to the goal with the current costs."""
        start_rc = (int(start_rc[0]), int(start_rc[1]))
        goal = self._goal
        if not (inside(start_rc, self.shape) and goal >= 0):
            return NoPath(NoPathDetail.OUTSIDE)
        cp = self.shape[1] + 2
        start = self._pad(start_rc)
        if not self._initialised:
            self._reset(start)
        elif start != self._start:
            prev = self._start
            self._km += octile(prev // cp - start // cp, prev % cp - start % cp, self._h_scale())
            self._start = start
            if self._km > _KM_REKEY_STEPS * self._h_scale():
                self._rekey()
        state = self._state
        if state.lethal[start]:
            return NoPath(NoPathDetail.START_LETHAL)
        if state.lethal[goal]:
            return NoPath(NoPathDetail.GOAL_LETHAL)
        expanded = 0
        for attempt in range(2):
            expanded += int(_dsl_compute(state, self._params()))
            if start == goal:
                rc, cost, ok = np.array([start_rc], dtype=np.int64), 0.0, True
            elif min(state.g[start], state.rhs[start]) == np.inf:
                return NoPath(NoPathDetail.UNREACHABLE, expanded)
            else:
                rc, cost, ok = extract_path(state.g, state.weight, start, goal, self.shape[0],
                                            self.shape[1], self.resolution_m)
            if ok:
                return make_plan(rc, cost, expanded, state.weight, state.lethal, cp, 1, self.resolution_m,
                                 self.cost_tolerance)
            self.resets += 1  # numerically stuck descent: restart the search from scratch
            self._reset(start)
        raise PlanningError("D* Lite path extraction failed twice")

    def cost_to_goal(self, rc: tuple[int, int]) -> float:
        """Current g value of a point (inf where unknown or unreachable); for diagnostics."""
        if not self._initialised:
            return float("inf")
        return float(self._state.g[self._pad((int(rc[0]), int(rc[1])))])

