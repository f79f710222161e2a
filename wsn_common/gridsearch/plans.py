"""What a planner answers: a :class:`Plan` (a path found) or a :class:`NoPath` (why not)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsn_common.protocol import NoPathDetail


@dataclass(frozen=True)
class Plan:
    """A path found.

    ``path_rc``: (k, 2) int64 raster (row, col) from start to goal, 8-connected.
    ``cost``: summed edge costs along ``path_rc`` (metres x weight).
    ``waypoints_rc``: (m, 2) int64, a subset of ``path_rc`` with the start and the goal.
    ``expanded``: points expanded by the search for this answer (benchmarks).
    """

    path_rc: np.ndarray
    cost: float
    waypoints_rc: np.ndarray
    expanded: int


@dataclass(frozen=True)
class NoPath:
    """No path: ``reason`` is a :class:`~wsn_common.protocol.NoPathDetail` ('start_lethal',
    'goal_lethal', 'unreachable' or 'outside'; a plain string of one of these is converted)."""

    reason: NoPathDetail
    expanded: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "reason", NoPathDetail(self.reason))
