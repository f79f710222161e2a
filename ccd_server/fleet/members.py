"""What the fleet coordinator takes (one :class:`FleetMember` per robot) and gives back (one
:class:`Clearance` per robot), plus its counters (:class:`FleetStats`)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from wsn_common.errors import PlanningError


class Instruction(StrEnum):
    """What a robot is told to do this round."""

    GO = "go"          # drive the path (to the goal, or to a hold point if final is False)
    WAIT = "wait"      # stay (path is just [xy]) or drive to a hold point and stop there
    YIELD = "yield"    # leave the path of a higher-priority robot: drive to a retreat point
    PARKED = "parked"  # no goal: a stationary obstacle for the others


@dataclass(frozen=True)
class FleetMember:
    """One robot as the coordinator sees it in one round.

    ``path_xy`` is the robot's own spatial plan, a (k, 2) polyline in metres from (about) ``xy``
    to its goal; None for a parked robot. ``priority_key``: smaller is planned first (the caller
    passes the goal's time: first come, first served).
    """

    robot_id: str
    xy: tuple[float, float]
    radius_m: float
    max_speed_mps: float
    path_xy: np.ndarray | None
    priority_key: float

    def __post_init__(self) -> None:
        if not self.robot_id:
            raise PlanningError("fleet member without a robot id")
        if not (np.isfinite(self.xy[0]) and np.isfinite(self.xy[1])):
            raise PlanningError(f"fleet member {self.robot_id}: position is not finite")
        if not self.radius_m > 0 or not self.max_speed_mps > 0:
            raise PlanningError(f"fleet member {self.robot_id}: radius and speed must be > 0")
        if self.path_xy is not None:
            p = np.asarray(self.path_xy)
            if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0 or not np.all(np.isfinite(p)):
                raise PlanningError(f"fleet member {self.robot_id}: path_xy must be a finite (k, 2) array, k >= 1")

    @property
    def parked(self) -> bool:
        return self.path_xy is None


@dataclass(frozen=True)
class Clearance:
    """What one robot may do now.

    ``path_xy`` (m, 2) starts at the robot's xy. ``final``: the path ends at the goal.
    ``blocked_by``: the robots it waits or yields for (empty for GO to the goal).
    ``schedule_xy`` (H+1, 2): its reserved positions at t = 0, step_s, ..., horizon_s.
    """

    robot_id: str
    instruction: Instruction
    path_xy: np.ndarray
    final: bool
    blocked_by: tuple[str, ...]
    schedule_xy: np.ndarray


@dataclass
class FleetStats:
    """Counters since the coordinator started (``yields`` and ``waits`` count clearances sent
    with that instruction, one per robot per round)."""

    rounds: int = 0
    reorders: int = 0
    yields: int = 0
    waits: int = 0
    deadlocks_detected: int = 0
    deadlocks_resolved: int = 0
    infeasible: int = 0
    vetted: int = 0  # reroutes let go between rounds (FleetCoordinator.vet)
    last_round_ms: float = 0.0


__all__ = ["Clearance", "FleetMember", "FleetStats", "Instruction"]
