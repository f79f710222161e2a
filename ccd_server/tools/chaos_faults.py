"""The chaos soak's fault schedule: which fault, on what, when, for how long. Pure and seeded.

Why a schedule computed up front: a soak that fails must be re-runnable fault for fault, so
the whole list comes from ``random.Random(seed)`` before any process starts, and the shell
(``ccd_server.tools.chaos``) only executes it. Faults come one at a time, each given a gap of
``min_gap_s..max_gap_s`` after the previous one's end (the pause or the restart delay), so the
recovery of one fault is measured before the next begins, and none comes in the last
``quiet_tail_s`` of the run: every robot then has that long to arrive after the last fault.

Where an added obstacle goes depends on where the robots are at that moment, so the schedule
only says "add one" and ``pick_obstacle`` (also pure) places it when the shell executes it.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from enum import StrEnum


class FaultKind(StrEnum):
    KILL_NODE = "kill_node"  # SIGKILL a sensor-node process, restart it after restart_delay_s
    PAUSE_NODE = "pause_node"  # SIGSTOP it for pause_s, then SIGCONT
    KILL_CCD = "kill_ccd"  # SIGKILL the CCD, restart it on the same endpoint
    PAUSE_CCD = "pause_ccd"
    KILL_WORKER = "kill_worker"  # SIGKILL one tile worker (the tiled CCD restarts it itself)
    KILL_ROBOT = "kill_robot"  # SIGKILL a robot client, restart it where it stood, same goal
    ADD_OBSTACLE = "add_obstacle"
    REMOVE_OBSTACLE = "remove_obstacle"


#: relative weights of the kinds (those without a target in a run are left out)
DEFAULT_WEIGHTS: dict[FaultKind, float] = {
    FaultKind.KILL_NODE: 2.0, FaultKind.PAUSE_NODE: 1.5, FaultKind.KILL_CCD: 1.0,
    FaultKind.PAUSE_CCD: 1.0, FaultKind.KILL_WORKER: 1.0, FaultKind.KILL_ROBOT: 1.0,
    FaultKind.ADD_OBSTACLE: 1.5, FaultKind.REMOVE_OBSTACLE: 1.0,
}


@dataclass(frozen=True)
class Fault:
    """One fault: at ``t_s`` (seconds after the soak's warm-up), on ``target`` (a node or robot
    index, a worker's index among the live ones, an obstacle id; 0 for the CCD), lasting
    ``hold_s`` (the pause, or the delay before a killed process is restarted)."""

    t_s: float
    kind: FaultKind
    target: str
    hold_s: float = 0.0


@dataclass(frozen=True)
class ScheduleSpec:
    duration_s: float
    n_nodes: int
    n_robots: int
    tiled: bool = False
    start_s: float = 5.0  # the first fault comes this long after the warm-up
    min_gap_s: float = 6.0
    max_gap_s: float = 12.0
    quiet_tail_s: float = 45.0
    pause_s: tuple[float, float] = (1.5, 3.5)
    restart_delay_s: tuple[float, float] = (0.5, 2.0)
    weights: dict[FaultKind, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))


def _held(kind: FaultKind) -> bool:
    return kind in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE, FaultKind.KILL_CCD, FaultKind.PAUSE_CCD,
                    FaultKind.KILL_ROBOT)


def schedule(spec: ScheduleSpec, seed: int) -> list[Fault]:
    """The faults of one soak, in time order; the same ``spec`` and ``seed`` give the same list.

    A ``remove_obstacle`` names an obstacle an earlier ``add_obstacle`` of the list added (ids
    ``chaos1``, ``chaos2``, ...) and that no other remove has taken away yet.
    """
    rng = random.Random(seed)
    kinds = [k for k, w in spec.weights.items() if w > 0]
    if spec.n_nodes < 1:
        kinds = [k for k in kinds if k not in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE)]
    if spec.n_robots < 1:
        kinds = [k for k in kinds if k != FaultKind.KILL_ROBOT]
    if not spec.tiled:
        kinds = [k for k in kinds if k != FaultKind.KILL_WORKER]
    end_s = spec.duration_s - spec.quiet_tail_s
    out: list[Fault] = []
    present: list[str] = []
    n_added = 0
    t = spec.start_s
    while t < end_s and kinds:
        choice = [k for k in kinds if k != FaultKind.REMOVE_OBSTACLE or present]
        kind = rng.choices(choice, weights=[spec.weights[k] for k in choice])[0]
        hold = 0.0
        if kind in (FaultKind.PAUSE_NODE, FaultKind.PAUSE_CCD):
            hold = rng.uniform(*spec.pause_s)
        elif _held(kind):
            hold = rng.uniform(*spec.restart_delay_s)
        if kind in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE):
            target = str(rng.randrange(spec.n_nodes))
        elif kind == FaultKind.KILL_ROBOT:
            target = str(rng.randrange(spec.n_robots))
        elif kind == FaultKind.KILL_WORKER:
            target = str(rng.randrange(1 << 16))  # taken modulo the live workers when executed
        elif kind == FaultKind.ADD_OBSTACLE:
            n_added += 1
            target = f"chaos{n_added}"
            present.append(target)
        elif kind == FaultKind.REMOVE_OBSTACLE:
            target = present.pop(rng.randrange(len(present)))
        else:
            target = "0"
        out.append(Fault(round(t, 3), kind, target, round(hold, 3)))
        t += hold + rng.uniform(spec.min_gap_s, spec.max_gap_s)
    return out


def last_fault_end_s(faults: list[Fault]) -> float | None:
    """When the last fault is over (its hold included), None without faults."""
    return max((f.t_s + f.hold_s for f in faults), default=None)


def pick_obstacle(rng: random.Random, *, width_m: float, height_m: float, keep_clear: list[tuple[float, float]],
                  clear_m: float, size_m: tuple[float, float] = (0.2, 0.45),
                  tries: int = 200) -> tuple[float, float, float, float] | None:
    """A rectangle ``(x0, y0, x1, y1)`` inside the area whose every point is at least
    ``clear_m`` from each point of ``keep_clear`` (robots and their goals), None if ``tries``
    random draws found none. Why the clearance: a robot must be able to see and avoid an
    obstacle that appears; one dropped onto it would be a fault of the harness, not the system."""
    for _ in range(tries):
        w = rng.uniform(*size_m)
        h = rng.uniform(*size_m)
        x0 = rng.uniform(0.0, width_m - w)
        y0 = rng.uniform(0.0, height_m - h)
        ok = True
        for px, py in keep_clear:
            dx = max(x0 - px, 0.0, px - (x0 + w))
            dy = max(y0 - py, 0.0, py - (y0 + h))
            if math.hypot(dx, dy) < clear_m:
                ok = False
                break
        if ok:
            return (round(x0, 3), round(y0, 3), round(x0 + w, 3), round(y0 + h, 3))
    return None


__all__ = ["DEFAULT_WEIGHTS", "Fault", "FaultKind", "ScheduleSpec", "last_fault_end_s", "pick_obstacle",
           "schedule"]
