"""The fleet coordinator (ccd_server.fleet.coordinator), driven by a tiny kinematic simulation.

Each simulated robot drives its clearance's ``path_xy`` at top speed for one ``step_s`` per round
(no guard, no lag: what is tested is the coordination alone). Its own path is a straight line to
its goal, or an A* path on the static free raster (minus parked robots) when the line is blocked.
Every round checks the coordinator's invariants: clearances start at the robot, schedules keep
the separation rule pairwise, and each robot's next position is its schedule's next position.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from ccd_server.fleet import Clearance, FleetCoordinator, FleetMember, Instruction
from ccd_server.fleet.coordinator import moved_on
from ccd_server.fleet.schedule import arc_lengths, points_at
from wsn_common.config import FleetConfig
from wsn_common.discs import dilate_disc
from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid
from wsn_common.gridsearch import Plan, astar, rc_to_xy

R = 0.08
SPEED = 0.5
CFG = FleetConfig()
KEPT_M = CFG.separation_margin_m / 2  # no contact, and most of the margin kept between steps
PARKED_CLEAR_M = 2 * R + CFG.separation_margin_m + 0.01  # own paths keep this far from parked robots


@dataclass
class Bot:
    rid: str
    xy: np.ndarray
    goal: np.ndarray
    key: float
    parks: bool = True  # arrived: parked (path None), as the CCD does
    path: np.ndarray | None = None
    path_key: tuple[str, ...] | None = None  # the parked robots its A* path went around

    @property
    def arrived(self) -> bool:
        return bool(np.hypot(*(self.xy - self.goal)) < 1e-6)


@dataclass
class World:
    grid: Grid
    free: np.ndarray  # configuration space of a robot: True where its centre may be


@dataclass
class Run:
    coordinator: FleetCoordinator
    min_sep_m: float = float("inf")
    makespan_s: float | None = None
    round_ms: list[float] = field(default_factory=list)
    seen: set[Instruction] = field(default_factory=set)
    trail: dict[str, list[np.ndarray]] = field(default_factory=dict)
    targets: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # retreat targets while yielding


def _free(grid: Grid, boxes: list[tuple[float, float, float, float]]) -> np.ndarray:
    X, Y = grid.world_points()
    room = np.zeros(grid.shape, dtype=bool)
    for x0, y0, x1, y1 in boxes:
        room |= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    return ~dilate_disc(~room, R / grid.resolution_m, outside=True)


def _segment_free(world: World, a: np.ndarray, b: np.ndarray, parked: list[np.ndarray]) -> bool:
    n = max(int(np.hypot(*(b - a)) / (0.5 * world.grid.resolution_m)), 1) + 1
    pts = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
    r, c = world.grid.point_index(pts[:, 0], pts[:, 1])
    if not world.free[r, c][1:].all():
        return False
    return all(np.hypot(*(pts - p).T).min() >= PARKED_CLEAR_M for p in parked)


def _own_path(bot: Bot, bots: list[Bot], world: World) -> np.ndarray:
    """Straight to the goal when that line is free, else A* around walls and parked robots."""
    parked = [b.xy for b in bots if b is not bot and b.arrived and b.parks]
    if _segment_free(world, bot.xy, bot.goal, parked):
        return np.array([bot.xy, bot.goal])
    key = tuple(b.rid for b in bots if b is not bot and b.arrived and b.parks)
    if bot.path is not None and len(bot.path) >= 2 and bot.path_key == key:  # still on its A* path
        a, b = bot.path[0], bot.path[1]
        ab = b - a
        u = float(np.clip(np.dot(bot.xy - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0))
        if np.hypot(*(a + u * ab - bot.xy)) < 1e-6:
            return np.vstack([bot.xy, bot.path[1:]])
    bot.path_key = key
    lethal = ~world.free
    res = world.grid.resolution_m
    for p in parked:  # a robot already nearer than PARKED_CLEAR_M may still leave
        near = np.zeros(world.grid.shape, dtype=bool)
        near[world.grid.point_index(*p)] = True
        lethal = lethal | dilate_disc(near, min(PARKED_CLEAR_M, float(np.hypot(*(bot.xy - p))) - 2 * res) / res)
    start = world.grid.point_index(*bot.xy)
    goal = world.grid.point_index(*bot.goal)
    lethal[start] = False
    plan = astar(np.ones(world.grid.shape), lethal, start, goal, world.grid.resolution_m)
    if not isinstance(plan, Plan):
        return np.array([bot.xy])
    pts = rc_to_xy(world.grid, plan.waypoints_rc)
    pts[0], pts[-1] = bot.xy, bot.goal
    return pts


def _advance(xy: np.ndarray, path: np.ndarray, dist_m: float) -> np.ndarray:
    cum = arc_lengths(path)
    return points_at(path, cum, np.array([min(dist_m, cum[-1])]))[0]


def _check_round(out: dict[str, Clearance], bots: list[Bot], coord: FleetCoordinator) -> None:
    H = coord.n_steps
    assert set(out) == {b.rid for b in bots}
    for b in bots:
        c = out[b.rid]
        assert c.schedule_xy.shape == (H + 1, 2)
        np.testing.assert_allclose(c.path_xy[0], b.xy, atol=1e-9)
        np.testing.assert_allclose(c.schedule_xy[0], b.xy, atol=1e-9)
        assert (c.instruction == Instruction.PARKED) == (b.arrived and b.parks)
        if c.instruction == Instruction.GO and c.final:
            assert c.blocked_by == ()
    ids = [b.rid for b in bots]
    for i, a in enumerate(ids):
        for o in ids[i + 1:]:
            x, y = out[a].schedule_xy, out[o].schedule_xy
            d = np.concatenate([np.hypot(*(x - y).T), np.hypot(*(0.5 * (x[1:] + x[:-1] - y[1:] - y[:-1])).T)])
            need = min(2 * R + CFG.separation_margin_m, float(d[0]))
            assert d.min() >= need - 1e-6, f"schedules of {a} and {o} conflict"


def simulate(bots: list[Bot], world: World | None, max_s: float, cfg: FleetConfig = CFG,
             coord: FleetCoordinator | None = None) -> Run:
    coord = coord or FleetCoordinator(cfg)
    run = Run(coord)
    dt = cfg.step_s
    free_mask = None if world is None else (lambda rid: (world.free, world.grid))
    for k in range(int(round(max_s / dt))):
        now = k * dt
        if all(b.arrived for b in bots):
            run.makespan_s = now
            break
        members = []
        for b in bots:
            if b.arrived and b.parks:
                b.path = None
            elif world is None:
                b.path = np.array([b.xy, b.goal])
            else:
                b.path = _own_path(b, bots, world)
            members.append(FleetMember(b.rid, (float(b.xy[0]), float(b.xy[1])), R, SPEED, b.path, b.key))
        out = coord.coordinate(members, now, free_mask)
        run.round_ms.append(coord.stats.last_round_ms)
        run.seen |= {c.instruction for c in out.values()}
        for rid, c in out.items():
            target = coord.retreat_target(rid)
            if c.instruction == Instruction.YIELD and target is not None:
                run.targets.setdefault(rid, []).append(target)
        _check_round(out, bots, coord)
        ds = SPEED * dt
        for f in (0.25, 0.5, 0.75, 1.0):  # physical separation along the step
            pos = [_advance(b.xy, out[b.rid].path_xy, f * ds) for b in bots]
            for i in range(len(bots)):
                for j in range(i + 1, len(bots)):
                    run.min_sep_m = min(run.min_sep_m, float(np.hypot(*(pos[i] - pos[j]))) - 2 * R)
        for b in bots:
            new = _advance(b.xy, out[b.rid].path_xy, ds)
            np.testing.assert_allclose(new, out[b.rid].schedule_xy[1], atol=1e-6,
                                       err_msg=f"{b.rid} drives off its schedule")
            b.xy = new
            run.trail.setdefault(b.rid, []).append(new)
    return run


def _bot(rid: str, start: tuple[float, float], goal: tuple[float, float], key: float, parks: bool = True) -> Bot:
    return Bot(rid, np.array(start, dtype=float), np.array(goal, dtype=float), key, parks)


OPEN = Grid(width_m=6.0, height_m=6.0, cell_m=0.2, resolution_m=0.05)


def _open_world(grid: Grid = OPEN) -> World:
    return World(grid, _free(grid, [(0.0, 0.0, grid.width_m, grid.height_m)]))


# ---- scenarios -------------------------------------------------------------------------------------
def test_head_on_in_a_corridor_with_a_side_bay() -> None:
    grid = Grid(width_m=6.0, height_m=1.6, cell_m=0.2, resolution_m=0.02)
    corridor = (0.1, 0.4, 5.9, 0.88)  # 0.48 m: three robot widths, no passing on the centre line
    bay = (3.0, 0.88, 3.44, 1.5)
    world = World(grid, _free(grid, [corridor, bay]))
    bots = [_bot("a", (0.4, 0.64), (5.6, 0.64), 0.0), _bot("b", (5.6, 0.64), (0.4, 0.64), 1.0)]
    run = simulate(bots, world, 60.0)
    print(f"\ncorridor: makespan {run.makespan_s:.1f} s, min separation {run.min_sep_m * 100:.1f} cm "
          f"beyond the radii, stats {run.coordinator.stats}")
    assert run.makespan_s is not None, "both arrive"
    assert run.min_sep_m > KEPT_M
    assert Instruction.YIELD in run.seen
    assert run.coordinator.stats.yields > 0
    assert max(p[1] for p in run.trail["b"]) > corridor[3], "the lower robot waited in the bay"
    assert max(p[1] for p in run.trail["a"]) < corridor[3], "the higher one drove straight through"
    assert len(set(run.targets["b"])) == 1, "one retreat target, kept while it stays clear"
    assert run.coordinator.stats.reorders == 0, "b yields in its place in the order"


def test_swap_in_open_space() -> None:
    bots = [_bot("a", (2.0, 3.0), (4.0, 3.0), 0.0), _bot("b", (4.0, 3.0), (2.0, 3.0), 1.0)]
    run = simulate(bots, _open_world(), 40.0)
    print(f"\nswap: makespan {run.makespan_s} s, min separation {run.min_sep_m * 100:.1f} cm, "
          f"stats {run.coordinator.stats}")
    assert run.makespan_s is not None
    assert run.min_sep_m > KEPT_M
    assert Instruction.YIELD in run.seen
    assert run.coordinator.stats.reorders == 0, "b yields in its place in the order"
    assert len(set(run.targets["b"])) == 1


def test_four_way_crossing() -> None:
    c = 3.0
    bots = [_bot("w", (c - 2, c), (c + 2, c), 0.0), _bot("n", (c, c + 2), (c, c - 2), 1.0),
            _bot("e", (c + 2, c), (c - 2, c), 2.0), _bot("s", (c, c - 2), (c, c + 2), 3.0)]
    run = simulate(bots, _open_world(), 60.0)
    print(f"\nfour-way: makespan {run.makespan_s} s, min separation {run.min_sep_m * 100:.1f} cm, "
          f"stats {run.coordinator.stats}")
    assert run.makespan_s is not None
    assert run.min_sep_m > KEPT_M


def test_robot_in_a_dead_end_gets_out_first() -> None:
    """The first order is infeasible: the higher robot drives into a narrow dead end the lower
    one has to leave, and that one can get out of the way only if it goes first."""
    grid = Grid(width_m=6.0, height_m=3.0, cell_m=0.2, resolution_m=0.02)
    room = (0.1, 0.1, 3.0, 2.9)
    dead_end = (2.9, 1.34, 5.6, 1.66)  # 0.32 m wide: one lane
    world = World(grid, _free(grid, [room, dead_end]))
    bots = [_bot("a", (2.0, 0.6), (5.3, 1.5), 0.0), _bot("y", (4.6, 1.5), (1.0, 2.5), 1.0)]
    run = simulate(bots, world, 60.0)
    st = run.coordinator.stats
    print(f"\ndead end: makespan {run.makespan_s} s, min separation {run.min_sep_m * 100:.1f} cm, stats {st}")
    assert run.makespan_s is not None
    assert run.min_sep_m > KEPT_M
    assert st.reorders >= 1


def test_deadlock_on_a_robot_at_its_goal_is_resolved() -> None:
    """A higher robot stands on its goal (not parked) right on the lower one's path: the lower one
    waits, nobody progresses, the deadlock is detected and resolved by re-prioritising."""
    bots = [_bot("a", (3.0, 3.0), (3.0, 3.0), 0.0, parks=False), _bot("b", (1.0, 3.0), (5.0, 3.0), 1.0, parks=False)]
    run = simulate(bots, _open_world(), 40.0)
    st = run.coordinator.stats
    print(f"\ndeadlock: makespan {run.makespan_s} s, min separation {run.min_sep_m * 100:.1f} cm, stats {st}")
    assert run.makespan_s is not None
    assert run.min_sep_m > KEPT_M
    assert st.deadlocks_detected >= 1 and st.deadlocks_resolved >= 1
    assert run.makespan_s > CFG.deadlock_after_s  # it did wait first
    assert run.coordinator.order.index("b") < run.coordinator.order.index("a"), "the new order sticks"


ROOM = Grid(width_m=10.0, height_m=10.0, cell_m=0.2, resolution_m=0.05)


def _ten(bots: list[Bot], label: str) -> Run:
    run = simulate(bots, World(ROOM, _free(ROOM, [(0.0, 0.0, 10.0, 10.0)])), 120.0)
    ms = np.array(run.round_ms[5:])
    print(f"\n{label}: makespan {run.makespan_s} s, min separation {run.min_sep_m * 100:.1f} cm, "
          f"round mean {ms.mean():.2f} ms max {ms.max():.2f} ms, stats {run.coordinator.stats}")
    assert run.makespan_s is not None, "all arrive"
    assert run.min_sep_m > KEPT_M
    st = run.coordinator.stats
    assert st.waits > 0 and st.yields > 0, "the robots did have to coordinate"
    return run


def test_ten_robots_in_an_open_room() -> None:
    """Random starts (seeded); each goal is another robot's start, so paths meet head-on too."""
    rng = np.random.default_rng(0)
    starts: list[np.ndarray] = []
    while len(starts) < 10:
        p = rng.uniform(0.5, 9.5, 2)
        if all(np.hypot(*(p - q)) >= 0.8 for q in starts):
            starts.append(p)
    while True:
        perm = rng.permutation(10)
        if np.all(perm != np.arange(10)):
            break
    bots = [Bot(f"r{k}", starts[k].copy(), starts[perm[k]].copy(), float(k)) for k in range(10)]
    _ten(bots, "ten robots, random")


def test_ten_robots_to_the_antipodes() -> None:
    """Ten robots on a circle, each to the opposite point: every path crosses the centre."""
    ang = np.arange(10) * 2 * np.pi / 10
    ring = np.stack([5 + 4 * np.cos(ang), 5 + 4 * np.sin(ang)], axis=1)
    bots = [Bot(f"r{k}", ring[k].copy(), ring[(k + 5) % 10].copy(), float(k)) for k in range(10)]
    _ten(bots, "ten robots, antipodes")


def test_round_time_ten_robots_long_paths() -> None:
    """10 robots with ~10 m paths crossing a 14 m room: the cost of one round (printed only)."""
    rng = np.random.default_rng(3)
    members = []
    for k in range(10):
        c = np.array([7.0, 7.0]) + rng.uniform(-1.0, 1.0, 2)
        ang = k * np.pi / 5 + rng.uniform(-0.2, 0.2)
        u = np.array([np.cos(ang), np.sin(ang)])
        a, b = c - 3.0 * u, c + 7.0 * u  # they meet near the centre within the horizon
        mid = (a + b) / 2 + rng.uniform(-0.5, 0.5, 2)
        members.append(FleetMember(f"r{k}", (float(a[0]), float(a[1])), R, SPEED, np.array([a, mid, b]), float(k)))
    free = np.ones((280, 280), dtype=bool)
    grid = Grid(width_m=14.0, height_m=14.0, cell_m=0.2, resolution_m=0.05)
    coord = FleetCoordinator(CFG)
    coord.coordinate(members, 0.0, lambda rid: (free, grid))  # compile
    times = []
    for k in range(1, 21):
        out = coord.coordinate(members, 0.1 * k, lambda rid: (free, grid))
        times.append(coord.stats.last_round_ms)
        assert set(out) == {m.robot_id for m in members}
    assert any(c.instruction != Instruction.GO or not c.final for c in out.values()), "paths do conflict"
    assert min(float(arc_lengths(m.path_xy)[-1]) for m in members if m.path_xy is not None) > 9.9
    print(f"\nround of 10 robots, 10 m paths: mean {np.mean(times):.2f} ms, max {np.max(times):.2f} ms, "
          f"stats {coord.stats}")


def test_no_retreat_holds_robots_in_place() -> None:
    """Without free rasters nobody can yield: a head-on pair exhausts the reorders and is held."""
    cfg = FleetConfig(max_reorders=2)
    coord = FleetCoordinator(cfg)
    members = [FleetMember("a", (1.0, 1.0), R, SPEED, np.array([[1.0, 1.0], [3.0, 1.0]]), 0.0),
               FleetMember("b", (3.0, 1.0), R, SPEED, np.array([[3.0, 1.0], [1.0, 1.0]]), 1.0)]
    out = coord.coordinate(members, 0.0)
    assert coord.stats.reorders == 2
    held = [c for c in out.values() if c.instruction == Instruction.WAIT and len(c.path_xy) == 1]
    assert held and coord.stats.infeasible == len(held)
    for c in held:
        np.testing.assert_allclose(c.schedule_xy, np.repeat(c.path_xy, coord.n_steps + 1, axis=0))
        assert c.blocked_by
    assert min(np.hypot(*(out["a"].schedule_xy - out["b"].schedule_xy).T)) >= 2 * R + cfg.separation_margin_m


def test_parked_robot_is_an_obstacle_and_forget_drops_a_robot() -> None:
    coord = FleetCoordinator(CFG)
    path = np.array([[1.0, 1.0], [3.0, 1.0]])
    members = [FleetMember("a", (1.0, 1.0), R, SPEED, path, 0.0),
               FleetMember("p", (2.0, 1.0), R, SPEED, None, 1.0)]
    out = coord.coordinate(members, 0.0)
    assert out["p"].instruction == Instruction.PARKED
    assert out["a"].instruction == Instruction.GO and not out["a"].final and out["a"].blocked_by == ("p",)
    assert np.hypot(*(out["a"].path_xy[-1] - [2.0, 1.0])) >= 2 * R + CFG.separation_margin_m - 1e-9
    assert set(coord.reservations) == {"a", "p"}
    coord.forget("p")
    assert "p" not in coord.reservations and "p" not in coord.order
    out = coord.coordinate(members[:1], 0.1)
    assert out["a"].instruction == Instruction.GO and out["a"].final
    np.testing.assert_allclose(out["a"].path_xy, path)
    coord.forget("a")
    assert coord.order == [] and coord.reservations == {}


def test_order_follows_priority_keys_and_new_goals() -> None:
    coord = FleetCoordinator(CFG)

    def member(rid: str, y: float, key: float) -> FleetMember:
        return FleetMember(rid, (0.0, y), R, SPEED, np.array([[0.0, y], [1.0, y]]), key)

    coord.coordinate([member("b", 0.0, 2.0), member("a", 1.0, 2.0), member("c", 2.0, 1.0)], 0.0)
    assert coord.order == ["c", "a", "b"]  # key, then id
    coord.coordinate([member("b", 0.0, 2.0), member("a", 1.0, 2.0), member("c", 2.0, 5.0)], 0.1)
    assert coord.order == ["a", "b", "c"]  # c's new goal came last


def test_duplicate_members_are_refused() -> None:
    m = FleetMember("a", (0.0, 0.0), R, SPEED, None, 0.0)
    with pytest.raises(PlanningError):
        FleetCoordinator(CFG).coordinate([m, m], 0.0)
    with pytest.raises(PlanningError):
        FleetMember("a", (0.0, 0.0), R, SPEED, np.zeros((3,)), 0.0)


def test_retreat_target_is_kept_while_clear() -> None:
    """A yielding robot that drifts nearer to another clear point keeps its first target."""
    world = _open_world()
    coord = FleetCoordinator(CFG)
    a_path = np.array([[1.0, 3.0], [5.0, 3.0]])

    def members(b_xy: tuple[float, float]) -> list[FleetMember]:
        return [FleetMember("a", (1.0, 3.0), R, SPEED, a_path, 0.0),
                FleetMember("b", b_xy, R, SPEED, np.array([b_xy, (1.0, 3.0)]), 1.0)]

    out = coord.coordinate(members((3.5, 3.0)), 0.0, lambda rid: (world.free, world.grid))
    assert out["b"].instruction == Instruction.YIELD and out["b"].blocked_by == ("a",)
    first = coord.retreat_target("b")
    assert first is not None and abs(first[1] - 3.0) >= 2 * R + CFG.separation_margin_m + CFG.retreat_clearance_m
    other_side = (3.5, 3.0 - 0.06 * np.sign(first[1] - 3.0))  # now nearer the mirror point
    out = coord.coordinate(members(other_side), 0.1, lambda rid: (world.free, world.grid))
    assert out["b"].instruction == Instruction.YIELD
    assert coord.retreat_target("b") == first
    np.testing.assert_allclose(out["b"].path_xy[-1], first)


def test_first_deadlock_puts_the_waiter_ahead() -> None:
    """Nobody moves: b waits (at its hold point) on a, which stands on its goal; after
    deadlock_after_s b goes ahead of a."""
    coord = FleetCoordinator(CFG)
    members = [FleetMember("a", (3.0, 3.0), R, SPEED, np.array([[3.0, 3.0]]), 0.0),
               FleetMember("b", (2.75, 3.0), R, SPEED, np.array([[2.75, 3.0], [4.0, 3.0]]), 1.0)]
    k = 0
    while coord.stats.deadlocks_detected == 0 and k < 100:
        assert coord.order in ([], ["a", "b"])
        out = coord.coordinate(members, k * CFG.step_s)
        assert out["b"].instruction == Instruction.WAIT and out["b"].blocked_by == ("a",)
        k += 1
    assert (k - 1) * CFG.step_s == pytest.approx(CFG.deadlock_after_s, abs=CFG.step_s + 1e-9)
    assert coord.order == ["b", "a"]
    assert coord.stats.deadlocks_resolved == 0  # nobody has moved yet


def test_vet_lets_a_reroute_go_between_rounds_only_when_it_is_clear_of_every_schedule():
    """FleetCoordinator.vet: a new path timed against the last round's schedules of all the
    others (moved on to now) goes at once; a robot the round did not schedule, a round two
    intervals old or a member without a path is left to a round."""
    fc = FleetCoordinator(CFG)
    a = FleetMember("a", (1.0, 1.0), R, SPEED, np.array([[1.0, 1.0], [3.0, 1.0]]), 0.0)
    b = FleetMember("b", (2.0, 2.0), R, SPEED, np.array([[2.0, 2.0], [2.0, 3.0]]), 1.0)  # drives away north
    fc.coordinate([a, b], 10.0)
    t = 10.0 + 0.5 * CFG.step_s
    away = FleetMember("a", a.xy, R, SPEED, np.array([[1.0, 1.0], [1.0, 0.2]]), 0.0)  # south, clear of b
    out = fc.vet([away], ["a", "b"], t)
    assert out is not None and set(out) == {"a"} and fc.stats.vetted == 1
    assert out["a"].instruction == Instruction.GO and out["a"].final
    assert fc.vet([away], ["a", "b", "newcomer"], t) is None  # not in the round's schedules
    assert fc.vet([away], ["a", "b"], 10.0 + 1.5 * CFG.step_s) is not None  # moved on 1.5 steps
    assert fc.vet([away], ["a", "b"], 10.0 + 2.01 * CFG.step_s) is None  # two round intervals old
    lost = FleetMember("a", a.xy, R, SPEED, None, 0.0)
    assert fc.vet([lost], ["a", "b"], t) is None and fc.vet([], ["a", "b"], t) is None


def test_vet_holds_a_reroute_short_of_another_robot_s_schedule():
    """A new path across b's schedule is timed as the lowest priority would be: a GO to a hold
    point short of b's way (not final), waiting for b, and clear of b's schedule at every step."""
    fc = FleetCoordinator(CFG)
    a = FleetMember("a", (1.0, 1.0), R, SPEED, np.array([[1.0, 1.0], [0.2, 1.0]]), 0.0)
    b = FleetMember("b", (2.0, 0.2), R, SPEED, np.array([[2.0, 0.2], [2.0, 4.0]]), 1.0)  # north, across y = 1
    fc.coordinate([a, b], 10.0)
    t = 10.0 + 0.5 * CFG.step_s
    across = FleetMember("a", a.xy, R, SPEED, np.array([[1.0, 1.0], [3.0, 1.0]]), 0.0)
    out = fc.vet([across], ["a", "b"], t)
    assert out is not None
    c = out["a"]
    assert not c.final and c.blocked_by == ("b",) and c.path_xy[-1][0] < 2.0 - 2 * R
    b_now = fc.reservations["b"]
    gap = np.hypot(*(c.schedule_xy - b_now).T).min()
    assert gap > 2 * R  # the schedules (b's as of the round) never meet


def test_vet_times_several_reroutes_against_each_other_too():
    """Two robots rerouted in one pass onto crossing ways: vetted in the round's order, the
    second is timed against the first's new schedule, not only the last round's."""
    fc = FleetCoordinator(CFG)
    a = FleetMember("a", (1.0, 2.0), R, SPEED, np.array([[1.0, 2.0], [0.2, 2.0]]), 0.0)
    b = FleetMember("b", (2.0, 1.0), R, SPEED, np.array([[2.0, 1.0], [2.0, 0.2]]), 1.0)
    fc.coordinate([a, b], 10.0)
    t = 10.0 + 0.5 * CFG.step_s
    a_new = FleetMember("a", a.xy, R, SPEED, np.array([[1.0, 2.0], [3.0, 2.0]]), 0.0)  # east along y = 2
    b_new = FleetMember("b", b.xy, R, SPEED, np.array([[2.0, 1.0], [2.0, 3.0]]), 1.0)  # north across it
    out = fc.vet([b_new, a_new], ["a", "b"], t)
    assert out is not None and set(out) == {"a", "b"} and fc.stats.vetted == 2
    assert out["a"].instruction == Instruction.GO and out["a"].final  # first in the order
    assert not out["b"].final and out["b"].blocked_by == ("a",)  # waits for a's new way
    gap = np.hypot(*(out["a"].schedule_xy - out["b"].schedule_xy).T).min()
    assert gap > 2 * R




def test_moved_on_interpolates_a_schedule_in_time_both_ways():
    sched = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0]])
    np.testing.assert_allclose(moved_on(sched, 1.5), [[1.5, 0.0], [2.0, 0.5], [2.0, 1.0], [2.0, 1.0]])
    np.testing.assert_allclose(moved_on(sched, -1.0), [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    np.testing.assert_allclose(moved_on(sched, 0.0), sched)


def test_vet_works_up_to_two_round_intervals_and_keeps_a_vetted_schedule_on_the_round_s_clock():
    """With rounds every 0.2 s a reroute 0.25 s after the round is vetted against the others'
    schedules moved on by 2.5 steps; its own schedule is kept on the round's time base, so a
    second reroute later sees it where it will be then (not shifted by the first vet's delay)."""
    cfg = FleetConfig(round_interval_s=0.2)
    fc = FleetCoordinator(cfg)
    a = FleetMember("a", (1.0, 1.0), R, SPEED, np.array([[1.0, 1.0], [1.0, 0.2]]), 0.0)
    b = FleetMember("b", (3.0, 3.0), R, SPEED, np.array([[3.0, 3.0], [3.0, 4.0]]), 1.0)
    fc.coordinate([a, b], 10.0)
    a_new = FleetMember("a", (1.0, 1.0), R, SPEED, np.array([[1.0, 1.0], [3.0, 1.0]]), 0.0)
    out = fc.vet([a_new], ["a", "b"], 10.25)
    assert out is not None and out["a"].final
    kept = fc.reservations["a"]
    # at the round's t = 0 and up to the vet it stands at its start, then drives east at 0.5 m/s
    np.testing.assert_allclose(kept[:3], [[1.0, 1.0]] * 3, atol=1e-9)
    at_05 = moved_on(kept, 0.5 / cfg.step_s)[0]  # 0.5 s after the round, 0.25 s after the vet
    assert at_05[0] == pytest.approx(1.0 + SPEED * 0.25, abs=0.03) and at_05[1] == pytest.approx(1.0)
    assert fc.vet([a_new], ["a", "b"], 10.35) is not None  # within two intervals
    assert fc.vet([a_new], ["a", "b"], 10.41) is None  # the round is two intervals old
