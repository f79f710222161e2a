"""Planner: edge costs, no corner cutting, NoPath reasons, waypoints, errors, and D* Lite == fresh A*.

Grids are written as the raster reads: row 0 is the TOP, column 0 the left; ``#`` is lethal.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from ccd_server.planning.costmap import CostField
from wsn_common.config import PlannerConfig
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid
from wsn_common.gridsearch import dstar_lite
from wsn_common.gridsearch import (DEFAULT_COST_TOLERANCE, IncrementalPlanner, NoPath, Plan, astar, edge_cost,
                                   octile, path_cost, polyline_supercover, rc_to_xy, waypoints, xy_to_rc)
from wsn_common.protocol import NoPathDetail
from wsn_common.regions import DirtyRegion


def grid(text: str) -> np.ndarray:
    """Lethal mask from rows of '.' and '#' (first line = row 0 = top)."""
    return np.array([[ch == "#" for ch in line.strip()] for line in text.strip().splitlines()])


def step_cost(a, b, w, res):
    length = res * (math.sqrt(2.0) if a[0] != b[0] and a[1] != b[1] else 1.0)
    return length * (w[a] + w[b]) / 2


def touched_exactly(a, b):
    """Raster points whose closed unit square the segment a-b meets, in exact arithmetic
    (Liang-Barsky clipping on fractions: corner crossings count both side points)."""
    (r0, c0), (r1, c1) = a, b
    out = set()
    for r in range(min(r0, r1) - 1, max(r0, r1) + 2):
        for c in range(min(c0, c1) - 1, max(c0, c1) + 2):
            lo, hi = Fraction(0), Fraction(1)
            for p0, d, q in ((r0, r1 - r0, r), (c0, c1 - c0, c)):
                a_, b_ = Fraction(2 * q - 1, 2) - p0, Fraction(2 * q + 1, 2) - p0  # t d within the square's side
                if d == 0:
                    if not a_ <= 0 <= b_:
                        lo, hi = Fraction(1), Fraction(0)
                    continue
                t0, t1 = sorted((a_ / d, b_ / d))
                lo, hi = max(lo, t0), min(hi, t1)
            if lo <= hi:
                out.add((r, c))
    return out


def check_plan(plan: Plan, w, lethal, start, goal, res):
    """Path is 8-connected, lethal-free, corner-cut-free, and its edge costs sum to plan.cost."""
    p = [tuple(x) for x in plan.path_rc.tolist()]
    assert p[0] == tuple(start) and p[-1] == tuple(goal)
    total = 0.0
    for a, b in zip(p[:-1], p[1:]):
        assert max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1, (a, b)
        assert not lethal[a] and not lethal[b]
        if a[0] != b[0] and a[1] != b[1]:
            assert not lethal[a[0], b[1]] and not lethal[b[0], a[1]], "corner cut"
        total += step_cost(a, b, w, res)
    assert total == pytest.approx(plan.cost, rel=1e-9, abs=1e-12)
    wp = [tuple(x) for x in plan.waypoints_rc.tolist()]
    assert wp[0] == p[0] and wp[-1] == p[-1]
    assert all(x in p for x in wp)
    for a, b in zip(wp[:-1], wp[1:]):  # straight legs between waypoints never touch lethal
        assert not any(lethal[q] for q in touched_exactly(a, b))


# ---- hand-made grids -------------------------------------------------------------------------


def test_straight_and_diagonal_costs():
    w = np.ones((5, 5))
    leth = np.zeros((5, 5), dtype=bool)
    p = astar(w, leth, (0, 0), (0, 4), resolution_m=0.1)
    assert p.cost == pytest.approx(0.4) and len(p.path_rc) == 5
    p = astar(w, leth, (0, 0), (4, 4), resolution_m=0.1)
    assert p.cost == pytest.approx(0.4 * math.sqrt(2))
    np.testing.assert_array_equal(p.waypoints_rc, [[0, 0], [4, 4]])


def test_edge_cost_is_mean_of_node_weights():
    w = np.array([[1.0, 3.0]])
    p = astar(w, np.zeros((1, 2), dtype=bool), (0, 0), (0, 1), resolution_m=0.5)
    assert p.cost == pytest.approx(0.5 * 2.0)


def test_no_corner_cutting():
    leth = grid("""
        .#
        ..
    """)
    w = np.ones(leth.shape)
    p = astar(w, leth, (0, 0), (1, 1))
    # the diagonal (0,0)-(1,1) would cut the lethal corner (0,1): go down, then right
    assert p.path_rc.tolist() == [[0, 0], [1, 0], [1, 1]] and p.cost == pytest.approx(2.0)
    d = IncrementalPlanner(w, leth, (1, 1)).plan((0, 0))
    assert d.path_rc.tolist() == [[0, 0], [1, 0], [1, 1]]
    both = grid("""
        .#
        #.
    """)
    assert astar(w, both, (0, 0), (1, 1)) == NoPath("unreachable", 1)
    assert IncrementalPlanner(w, both, (1, 1)).plan((0, 0)).reason == "unreachable"


def test_no_path_reasons():
    leth = grid("""
        ..#..
        ..#..
        ..#.#
    """)
    w = np.ones(leth.shape)
    for planner in (lambda s, g: astar(w, leth, s, g),
                    lambda s, g: IncrementalPlanner(w, leth, g).plan(s)):
        assert planner((0, 0), (0, 4)).reason == "unreachable"
        assert planner((0, 2), (0, 0)).reason == "start_lethal"
        assert planner((0, 0), (2, 4)).reason == "goal_lethal"
        assert planner((0, 5), (0, 0)).reason == "outside"
        assert planner((0, 0), (-1, 0)).reason == "outside"
        assert isinstance(planner((0, 0), (0, 0)), Plan)


def test_detour_around_wall_keeps_corner_waypoints():
    leth = grid("""
        .........
        .........
        ....#....
        ....#....
        ....#....
        .........
    """)
    w = np.ones(leth.shape)
    p = astar(w, leth, (3, 0), (3, 8))
    check_plan(p, w, leth, (3, 0), (3, 8), 1.0)
    assert 2 < len(p.waypoints_rc) < len(p.path_rc)


def test_waypoints_keep_turn_when_shortcut_crosses_high_risk():
    # An L-shaped path; the straight shortcut crosses a band of weight 10 (rows 1-2, cols 1-3).
    w = np.ones((5, 5))
    w[1:3, 1:4] = 10.0
    leth = np.zeros((5, 5), dtype=bool)
    path = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0], [4, 1], [4, 2], [4, 3], [4, 4]])
    wp = waypoints(path, w, leth)
    assert wp.tolist() == [[0, 0], [4, 0], [4, 4]]
    # same path on uniform weights: the shortcut is cheaper, the corner goes
    assert waypoints(path, np.ones((5, 5)), leth).tolist() == [[0, 0], [4, 4]]
    # a single lethal point on the shortcut line keeps the corner too
    leth[2, 2] = True
    assert waypoints(path, np.ones((5, 5)), leth).tolist() == [[0, 0], [4, 0], [4, 4]]


def test_supercover_blocks_exact_corner_crossing():
    leth = grid("""
        .#.
        ...
        ...
    """)
    path = np.array([[0, 0], [1, 0], [2, 1], [2, 2]])  # down, diagonal, right
    # (0,0)->(2,1) is clear; (0,0)->(2,2) passes exactly through the corner shared with the
    # lethal (0,1): the supercover counts it, so the turning point (2,1) stays.
    assert waypoints(path, np.ones((3, 3)), leth).tolist() == [[0, 0], [2, 1], [2, 2]]
    assert waypoints(path, np.ones((3, 3)), np.zeros((3, 3), bool)).tolist() == [[0, 0], [2, 2]]


def test_dstar_repairs_when_an_obstacle_appears_and_goes():
    w = np.ones((15, 15))
    leth = np.zeros((15, 15), dtype=bool)
    dsl = IncrementalPlanner(w, leth, (7, 14), resolution_m=0.1)
    first = dsl.plan((7, 0))
    assert first.cost == pytest.approx(1.4)
    leth[4:11, 7] = True  # a wall across the straight path
    idx = np.flatnonzero(leth)
    dsl.update(idx, w, leth)
    second = dsl.plan((7, 1))
    ref = astar(w, leth, (7, 1), (7, 14), resolution_m=0.1)
    assert second.cost == pytest.approx(ref.cost, rel=1e-9) and second.cost > 1.3
    check_plan(second, w, leth, (7, 1), (7, 14), 0.1)
    leth[:] = False
    dsl.update(idx, w, leth)
    third = dsl.plan((7, 2))
    assert third.cost == pytest.approx(1.2)
    assert third.expanded < 15 * 15


def test_change_outside_the_search_focus_costs_no_expansion():
    # 40x40 field, path along row 20 to the goal (20, 39). Weights go up at queued frontier
    # points off the path (rhs known, never expanded): their keys stay above the start's, so the
    # next plan expands nothing and the answer does not change.
    w = np.full((40, 40), 1.5)
    w[0, 0] = 1.0  # weak heuristic: the first search spreads
    leth = np.zeros((40, 40), dtype=bool)
    dsl = IncrementalPlanner(w, leth, (20, 39))
    before = dsl.plan((20, 10))
    rows = np.arange(40 * 40) // 40
    state = dsl._state
    queued = (dsl._inner(state.slot) >= 0).ravel()
    front = np.flatnonzero(queued & np.isfinite(dsl._inner(state.rhs)).ravel() & (np.abs(rows - 20) > 3))
    assert front.size > 0
    w.flat[front] = 3.0
    dsl.update(front, w, leth)
    after = dsl.plan((20, 10))
    assert after.expanded == 0 and after.cost == before.cost


# ---- property tests: D* Lite == fresh A* ------------------------------------------------------


def random_field(rng, shape):
    w = rng.uniform(0.5, 4.0, shape)
    if rng.random() < 0.5:  # quantised weights: many exact ties
        w = np.round(w * 2) / 2
    leth = rng.random(shape) < rng.uniform(0.0, 0.35)
    return w, leth


def free_point(rng, leth):
    free = np.argwhere(~leth)
    if len(free) == 0:
        return (0, 0)
    return tuple(int(v) for v in free[rng.integers(len(free))])


def same_answer(got, ref, w, leth, start, goal, res):
    if isinstance(ref, NoPath):
        assert isinstance(got, NoPath) and got.reason == ref.reason, (got, ref)
        return
    assert isinstance(got, Plan), (got, ref)
    assert got.cost == pytest.approx(ref.cost, rel=1e-9)
    check_plan(got, w, leth, start, goal, res)


def check_queue(dsl: IncrementalPlanner) -> None:
    """D* Lite's queue invariants: the heap is ordered, every slot and position agree, and the
    queued points are exactly the locally inconsistent ones (g != rhs)."""
    state = dsl._state
    size = int(state.heap_size[0])
    k1, k2, hn, pos = state.heap_key1[:size], state.heap_key2[:size], state.heap_point[:size], state.slot
    for i in range(1, size):
        p = (i - 1) // 2
        assert (k1[p], k2[p]) <= (k1[i], k2[i]), "heap order"
    np.testing.assert_array_equal(pos[hn], np.arange(size))
    queued = np.zeros(pos.size, dtype=bool)
    queued[hn] = True
    assert queued.sum() == (pos >= 0).sum() == size
    np.testing.assert_array_equal(queued, state.g != state.rhs)


@pytest.mark.parametrize("seed", range(16))
def test_property_incremental_equals_fresh_astar(seed, monkeypatch):
    rng = np.random.default_rng(1000 + seed)
    shape = (int(rng.integers(5, 26)), int(rng.integers(5, 26)))
    res = float(rng.choice([1.0, 0.025]))
    w, leth = random_field(rng, shape)
    goal = free_point(rng, leth)
    start = free_point(rng, leth)
    dsl = IncrementalPlanner(w, leth, goal, resolution_m=res)
    if seed % 2:  # exercise the km re-keying on every other seed
        monkeypatch.setattr(dstar_lite, "_KM_REKEY_STEPS", 3.0)
    for _ in range(30):
        got = dsl.plan(start)
        check_queue(dsl)
        ref = astar(w, leth, start, goal, resolution_m=res)
        same_answer(got, ref, w, leth, start, goal, res)
        if isinstance(ref, Plan):
            check_plan(ref, w, leth, start, goal, res)
        # random change: weights up / down (sometimes below every weight seen: re-keying),
        # points becoming lethal / free, a block appearing ahead on the path
        kind = rng.integers(4)
        n = shape[0] * shape[1]
        if kind == 0:
            idx = rng.choice(n, size=int(rng.integers(1, 10)), replace=False)
            w.flat[idx] = rng.uniform(0.3, 5.0, len(idx))
        elif kind == 1:
            idx = rng.choice(n, size=int(rng.integers(1, 10)), replace=False)
            leth.flat[idx] = ~leth.flat[idx]
        elif kind == 2 and isinstance(got, Plan) and len(got.path_rc) > 3:
            r, c = got.path_rc[len(got.path_rc) // 2]
            r0, c0 = max(r - 1, 0), max(c - 1, 0)
            block = np.zeros(shape, dtype=bool)
            block[r0:r + 2, c0:c + 2] = True
            idx = np.flatnonzero(block)
            leth.flat[idx] = True
        else:
            idx = np.empty(0, dtype=np.int64)
        if leth[goal] and rng.random() < 0.5:  # let a lethal goal come back now and then
            leth[goal] = False
            idx = np.append(idx, goal[0] * shape[1] + goal[1])
        dsl.update(idx, w, leth)
        check_queue(dsl)
        # the start moves along the path (or jumps somewhere else now and then)
        if isinstance(got, Plan) and len(got.path_rc) > 1 and rng.random() < 0.8:
            start = tuple(int(v) for v in got.path_rc[min(int(rng.integers(1, 4)), len(got.path_rc) - 1)])
        elif rng.random() < 0.5:
            start = free_point(rng, leth)
    assert dsl.resets == 0


@pytest.mark.parametrize("uniform", [True, False])
def test_walk_with_obstacles_appearing_ahead(uniform):
    # The benchmark scenario in small: the robot walks its path; each step a 3x3 block appears a
    # few points ahead of it on the path. Every repair must equal a fresh A*. Uniform weights make
    # the heuristic exact, hence many key ties decided by rounding: the search must still stop
    # only when the greedy read-out is safe (no restart from scratch).
    rng = np.random.default_rng(11)
    shape = (60, 60)
    w = np.ones(shape) if uniform else np.round(rng.uniform(1.0, 2.0, shape), 1)
    leth = np.zeros(shape, dtype=bool)
    start, goal = (5, 5), (54, 54)
    dsl = IncrementalPlanner(w, leth, goal, resolution_m=0.025)
    got = dsl.plan(start)
    for _ in range(25):
        if not isinstance(got, Plan) or len(got.path_rc) < 8:
            break
        r, c = got.path_rc[6]
        block = np.zeros(shape, dtype=bool)
        block[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True
        block[goal] = False
        leth |= block
        start = tuple(int(v) for v in got.path_rc[1])
        dsl.update(np.flatnonzero(block), w, leth)
        got = dsl.plan(start)
        same_answer(got, astar(w, leth, start, goal, resolution_m=0.025), w, leth, start, goal, 0.025)
    assert dsl.resets == 0


def test_property_costfield_to_planner_pipeline():
    # S/U map changes -> CostField changed indices -> planner repair == fresh A* on the field.
    rng = np.random.default_rng(5)
    shape, res = (24, 30), 0.05
    cfg = PlannerConfig()
    s = rng.uniform(0.55, 1.0, shape)
    u = 1 - s
    field = CostField(shape, res, cfg, 0.06)
    field.update(s, u, None)
    goal, start = (12, 26), (12, 3)
    field.set_cleared_disc(start)
    dsl = IncrementalPlanner(field.weight, field.lethal, goal, resolution_m=res)
    for step in range(20):
        got = dsl.plan(start)
        ref = astar(field.weight, field.lethal, start, goal, resolution_m=res)
        same_answer(got, ref, field.weight, field.lethal, start, goal, res)
        r0, c0 = int(rng.integers(0, shape[0] - 3)), int(rng.integers(0, shape[1] - 3))
        reg = DirtyRegion(r0, r0 + 3, c0, c0 + 3)
        s[reg.slices] = rng.uniform(0.0, 1.0, (3, 3))
        u[reg.slices] = 1 - s[reg.slices]
        changed = field.update(s, u, reg)
        if isinstance(got, Plan) and len(got.path_rc) > 2:
            start = tuple(int(v) for v in got.path_rc[1])
        changed = np.union1d(changed, field.set_cleared_disc(start))
        changed = np.union1d(changed, field.set_lethal_discs([(step % shape[0], 15.0)], [0.05]))
        dsl.update(changed, field.weight, field.lethal)


def test_world_conversions():
    g = Grid(1.0, 0.5, 0.25, 0.05)
    xy = rc_to_xy(g, np.array([[0, 0], [9, 19]]))
    np.testing.assert_allclose(xy, [[0.025, 0.475], [0.975, 0.025]])
    assert xy_to_rc(g, 0.975, 0.025) == (9, 19)


# ---- one edge rule, one heuristic, errors, tolerance -------------------------------------------


def test_edge_cost_is_the_one_rule():
    inf = np.inf
    assert edge_cost(1.0, 3.0, 1.0, 3.0, False, 0.5) == pytest.approx(0.5 * (1 + 3) / 2)
    assert edge_cost(1.0, 3.0, 2.0, 2.0, True, 0.5) == pytest.approx(0.5 * math.sqrt(2) * (1 + 3) / 2)
    assert edge_cost(inf, 1.0, inf, 1.0, False, 1.0) == inf  # a lethal end
    assert edge_cost(1.0, 1.0, inf, 1.0, True, 1.0) == inf  # a diagonal cutting a lethal corner
    assert edge_cost(1.0, 1.0, 1.0, inf, True, 1.0) == inf


def test_octile():
    assert octile(3, -1, 2.0) == pytest.approx(2.0 * (3 + (math.sqrt(2) - 1)))
    assert octile(-1, 3, 2.0) == octile(3, 1, 2.0)
    assert octile(0, 0, 5.0) == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_path_cost_of_a_plan_is_its_cost(seed):
    rng = np.random.default_rng(300 + seed)
    w, leth = random_field(rng, (20, 20))
    goal, start = free_point(rng, leth), free_point(rng, leth)
    for got in (astar(w, leth, start, goal, resolution_m=0.025),
                IncrementalPlanner(w, leth, goal, resolution_m=0.025).plan(start)):
        if isinstance(got, Plan):
            assert path_cost(got.path_rc, w, leth, 0.025) == pytest.approx(got.cost, rel=1e-12)


def test_no_path_reasons_are_the_contract_enum():
    leth = grid("""
        .#.
    """)
    w = np.ones(leth.shape)
    for got in (astar(w, leth, (0, 0), (0, 2)), IncrementalPlanner(w, leth, (0, 2)).plan((0, 0))):
        assert isinstance(got.reason, NoPathDetail) and got.reason == NoPathDetail.UNREACHABLE
    assert NoPath("outside").reason is NoPathDetail.OUTSIDE


def test_bad_inputs_raise_planning_error_and_change_nothing():
    w = np.ones((6, 6))
    leth = np.zeros((6, 6), dtype=bool)
    with pytest.raises(PlanningError):
        astar(w, np.zeros((6, 5), dtype=bool), (0, 0), (5, 5))
    with pytest.raises(PlanningError):
        IncrementalPlanner(np.where(np.eye(6, dtype=bool), 0.0, 1.0), leth, (5, 5))
    dsl = IncrementalPlanner(w, leth, (5, 5))
    before = dsl.plan((0, 0))
    w2, leth2 = w.copy(), leth.copy()
    leth2[2:4, 2:4] = True
    with pytest.raises(PlanningError):
        dsl.update(np.array([14, 36]), w2, leth2)  # 36 is outside the 6 x 6 raster
    w2[0, 1] = np.nan
    with pytest.raises(PlanningError):
        dsl.update(np.array([14, 1]), w2, leth2)
    with pytest.raises(PlanningError):
        dsl.update(np.array([14]), w2[:5], leth2[:5])
    again = dsl.plan((0, 0))  # nothing was taken: same answer, nothing to repair
    assert again.expanded == 0 and again.cost == before.cost


def test_waypoint_tolerance_is_a_parameter():
    assert DEFAULT_COST_TOLERANCE == PlannerConfig().waypoint_cost_tolerance
    rng = np.random.default_rng(7)
    w = np.round(rng.uniform(1.0, 4.0, (30, 30)), 1)
    leth = rng.random((30, 30)) < 0.15
    start, goal = free_point(rng, leth), free_point(rng, leth)
    answers = set()
    for tol in (0.0, 0.05, 10.0):
        for got in (astar(w, leth, start, goal, cost_tolerance=tol),
                    IncrementalPlanner(w, leth, goal, cost_tolerance=tol).plan(start)):
            np.testing.assert_array_equal(got.waypoints_rc, waypoints(got.path_rc, w, leth, 1.0, tol))
            answers.add(len(got.waypoints_rc))
    assert len(answers) > 1  # the tolerance made a difference on this field


@pytest.mark.parametrize("seed", range(5))
def test_polyline_supercover_is_every_point_the_segments_touch_in_order(seed):
    rng = np.random.default_rng(seed)
    wps = rng.integers(0, 30, size=(int(rng.integers(2, 6)), 2))
    wps[1] = wps[0] + 7  # one exact 45-degree segment: corner crossings at every step
    pts = polyline_supercover(wps)
    expected = set().union(*(touched_exactly(tuple(a), tuple(b)) for a, b in zip(wps[:-1], wps[1:])))
    assert {tuple(p) for p in pts.tolist()} == expected
    assert tuple(pts[0]) == tuple(wps[0]) and tuple(pts[-1]) == tuple(wps[-1])
    assert np.abs(np.diff(pts, axis=0)).max() <= 1  # a walk: each point next to the one before
