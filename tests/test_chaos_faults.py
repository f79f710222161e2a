"""The chaos soak's seeded fault schedule and obstacle placement (pure)."""

from __future__ import annotations

import math
import random
from typing import Any

from ccd_server.tools.chaos_faults import FaultKind, ScheduleSpec, last_fault_end_s, pick_obstacle, schedule


def _spec(**kw: Any) -> ScheduleSpec:
    base: dict[str, Any] = {"duration_s": 180.0, "n_nodes": 3, "n_robots": 3}
    base.update(kw)
    return ScheduleSpec(**base)


def test_same_seed_same_schedule_other_seed_other():
    assert schedule(_spec(), 1) == schedule(_spec(), 1)
    assert schedule(_spec(), 1) != schedule(_spec(), 2)


def test_faults_are_sequential_and_leave_a_quiet_tail():
    spec = _spec()
    faults = schedule(spec, 7)
    assert len(faults) >= 8
    for a, b in zip(faults, faults[1:]):
        assert b.t_s >= a.t_s + a.hold_s + spec.min_gap_s - 1e-6  # one at a time
    assert faults[0].t_s == spec.start_s
    assert all(f.t_s < spec.duration_s - spec.quiet_tail_s for f in faults)
    assert last_fault_end_s(faults) == max(f.t_s + f.hold_s for f in faults)
    assert last_fault_end_s([]) is None


def test_targets_and_holds_fit_their_kind():
    for seed in range(20):
        present: set[str] = set()
        for f in schedule(_spec(tiled=True), seed):
            if f.kind in (FaultKind.KILL_NODE, FaultKind.PAUSE_NODE):
                assert 0 <= int(f.target) < 3
            if f.kind == FaultKind.KILL_ROBOT:
                assert 0 <= int(f.target) < 3
            if f.kind in (FaultKind.PAUSE_NODE, FaultKind.PAUSE_CCD):
                assert 1.5 <= f.hold_s <= 3.5
            if f.kind in (FaultKind.ADD_OBSTACLE, FaultKind.REMOVE_OBSTACLE, FaultKind.KILL_WORKER):
                assert f.hold_s == 0
            if f.kind == FaultKind.ADD_OBSTACLE:
                assert f.target not in present
                present.add(f.target)
            if f.kind == FaultKind.REMOVE_OBSTACLE:
                assert f.target in present  # only what an earlier add put there
                present.remove(f.target)


def test_kinds_without_targets_are_left_out():
    kinds = {f.kind for seed in range(10) for f in schedule(_spec(tiled=False), seed)}
    assert FaultKind.KILL_WORKER not in kinds
    assert FaultKind.KILL_CCD in kinds and FaultKind.KILL_NODE in kinds
    tiled = {f.kind for seed in range(10) for f in schedule(_spec(tiled=True), seed)}
    assert FaultKind.KILL_WORKER in tiled
    none = {f.kind for seed in range(10) for f in schedule(_spec(n_robots=0), seed)}
    assert FaultKind.KILL_ROBOT not in none


def test_a_short_run_has_no_faults_when_the_tail_covers_it():
    assert schedule(_spec(duration_s=40.0, quiet_tail_s=40.0), 1) == []


def test_pick_obstacle_keeps_clear_of_robots_and_goals():
    rng = random.Random(3)
    keep = [(1.0, 1.0), (4.0, 4.0), (2.5, 2.5)]
    for _ in range(50):
        rect = pick_obstacle(rng, width_m=5.0, height_m=5.0, keep_clear=keep, clear_m=0.7)
        assert rect is not None
        x0, y0, x1, y1 = rect
        assert 0 <= x0 < x1 <= 5.0 and 0 <= y0 < y1 <= 5.0
        for px, py in keep:
            assert math.hypot(max(x0 - px, 0, px - x1), max(y0 - py, 0, py - y1)) >= 0.7 - 1e-3


def test_pick_obstacle_gives_up_when_nothing_fits():
    rng = random.Random(0)
    assert pick_obstacle(rng, width_m=1.0, height_m=1.0, keep_clear=[(0.5, 0.5)], clear_m=2.0) is None
