"""The fleet demo (ccd_server.tools.fleet_demo): its measurements on synthetic tracks and traces,
its trips, and one bounded run of the real processes."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ccd_server.tools.fleet_demo import (
    CrossingRules,
    Trip,
    crossing_trips,
    fleet_row,
    format_table,
    hold_episodes,
    robot_row,
    separation,
    track_from_samples,
    unsafe_ends,
)
from wsn_common.config import load_config
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.shapes import rasterize_shapes

ROOT = Path(__file__).resolve().parent.parent
FLEET = ROOT / "configs" / "fleet.toml"
R = 0.15


def line(t0: float, t1: float, dt: float, p0, p1) -> list[list[float]]:
    """Samples ``[t, x, y]`` of straight motion from p0 at t0 to p1 at t1, every dt."""
    ts = np.arange(t0, t1 + dt / 2, dt)
    f = (ts - t0) / (t1 - t0)
    return [[t, p0[0] + (p1[0] - p0[0]) * a, p0[1] + (p1[1] - p0[1]) * a] for t, a in zip(ts, f)]


# ---- separation ----------------------------------------------------------------------------------
def test_passing_robots_sampled_on_different_clocks() -> None:
    # a from (0, 0) to (10, 0), b from (10, 0.5) to (0, 0.5), both over 0..10 s: closest at t = 5,
    # 0.5 apart; b is sampled half a step after a, so the minimum lies between b's samples
    a = track_from_samples("a", R, line(0.0, 10.0, 0.1, (0, 0), (10, 0)))
    b = track_from_samples("b", R, line(0.05, 10.05, 0.1, (10 - 0.05, 0.5), (-0.05, 0.5)))
    sep = separation([a, b], 0.05)
    assert sep.min_m == pytest.approx(0.5 - 2 * R, abs=1e-9)
    assert sep.min_by_robot_m == {"a": pytest.approx(0.2, abs=1e-9), "b": pytest.approx(0.2, abs=1e-9)}
    assert sep.closest == ("a", "b")
    assert sep.closest_t_s == pytest.approx(5.0, abs=0.05)
    assert sep.contact_pairs == []


def test_robots_count_only_while_they_run() -> None:
    # b stands where a stood, but only after a's track ended: never beside each other
    a = track_from_samples("a", R, line(0.0, 10.0, 0.1, (1, 1), (1, 1)))
    b = track_from_samples("b", R, line(20.0, 30.0, 0.1, (1, 1), (1, 1)))
    sep = separation([a, b], 0.05)
    assert sep.min_m is None and sep.closest is None
    assert sep.min_by_robot_m == {"a": None, "b": None}
    # b joins at t = 5, 1 m away, while a still runs: compared from then on
    b2 = track_from_samples("b", R, line(5.0, 30.0, 0.1, (2, 1), (2, 1)))
    assert separation([a, b2], 0.05).min_m == pytest.approx(1.0 - 2 * R)


def test_contacts_name_the_pairs_that_overlapped() -> None:
    a = track_from_samples("a", R, line(0.0, 4.0, 0.1, (0, 0), (4, 0)))
    b = track_from_samples("b", R, line(0.0, 4.0, 0.1, (4, 0.2), (0, 0.2)))  # 0.2 apart < 0.3 when passing
    c = track_from_samples("c", 0.25, line(0.0, 4.0, 0.1, (2, 3), (2, 3)))
    sep = separation([a, b, c], 0.05)
    assert sep.contact_pairs == [("a", "b")]
    assert sep.min_m == pytest.approx(0.2 - 2 * R, abs=1e-9)
    # c's nearest approach: a or b passing under it at x = 2 (b at y = 0.2 is nearer)
    assert sep.min_by_robot_m["c"] == pytest.approx(3.0 - 0.2 - (0.25 + R), abs=1e-9)
    assert sorted(sep.closest or ()) == ["a", "b"]
    assert len(sep.closest_xy) == 2


def test_tracks_are_sorted_and_a_repeated_stamp_kept_once() -> None:
    tr = track_from_samples("a", R, [[2.0, 2.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 9.0, 9.0]])
    np.testing.assert_array_equal(tr.t_s, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(tr.xy, [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    assert len(track_from_samples("a", R, []).t_s) == 0
    with pytest.raises(ConfigError):
        separation([tr], 0.0)


# ---- the table -------------------------------------------------------------------------------------
def plan(t: float, reason: str) -> list:
    return [t, int(t * 10), reason, 3, 0.0, 0.0, 1]


def trace(start_t: float, arrived: bool, ttg: float | None, reasons: list[str], distance: float = 5.0) -> dict:
    return {"arrived": arrived, "time_to_goal_s": ttg, "distance_m": distance, "start_t": start_t,
            "status": "arrived" if arrived else "holding", "ended": "stopped", "keep_clear_stops": 2,
            "plans": [plan(i, r) for i, r in enumerate(reasons)], "trajectory": []}


def test_waits_count_wait_and_yield_plans_and_holds_their_runs() -> None:
    reasons = ["new_goal", "wait", "wait", "wait", "map_changed", "yield", "wait", "cheaper_path", "wait"]
    assert hold_episodes(reasons) == 3
    assert hold_episodes([]) == 0 and hold_episodes(["wait"]) == 1
    row = robot_row(Trip("r1", (1.0, 1.0), (5.0, 5.0), "r2"), trace(100.0, False, None, reasons), 0.1234)
    assert (row["waits"], row["wait_plans"], row["yield_plans"], row["holds"], row["plans"]) == (6, 5, 1, 3, 9)
    assert row["arrived"] is False and row["time_s"] is None and row["end"] == "holding"
    assert row["min_separation_m"] == 0.123 and row["swap_with"] == "r2"


def test_makespan_runs_from_the_first_start_to_the_last_arrival() -> None:
    traces = {"r1": trace(100.0, True, 30.0, ["new_goal"]), "r2": trace(102.0, True, 35.0, ["new_goal", "wait"])}
    trips = [Trip("r1", (1, 1), (2, 2)), Trip("r2", (3, 3), (4, 4))]
    sep = separation([track_from_samples("r1", R, line(100, 130, 0.1, (0, 0), (5, 0))),
                      track_from_samples("r2", R, line(102, 137, 0.1, (5, 1), (0, 1)))], 0.05)
    rows = [robot_row(t, traces[t.robot_id], sep.min_by_robot_m[t.robot_id]) for t in trips]
    fleet = fleet_row(rows, traces, sep)
    assert fleet["all_arrived"] is True and fleet["arrived"] == 2
    assert fleet["makespan_s"] == pytest.approx(37.0)
    assert fleet["contacts"] == 0 and fleet["waits"] == 1 and fleet["distance_m"] == 10.0
    assert fleet["min_separation_m"] == pytest.approx(min(r["min_separation_m"] for r in rows))
    text = format_table(rows, fleet)
    assert "r1" in text and "r2" in text and "makespan 37.0 s" in text and "all: yes" in text
    # one robot short of its goal: no makespan
    traces["r2"] = trace(102.0, False, None, ["new_goal"])
    rows[1] = robot_row(trips[1], traces["r2"], None)
    fleet = fleet_row(rows, traces, sep)
    assert fleet["all_arrived"] is False and fleet["makespan_s"] is None
    assert "makespan -" in format_table(rows, fleet)


# ---- the trips -------------------------------------------------------------------------------------
def test_crossing_trips_are_seeded_free_spaced_and_cross() -> None:
    cfg = load_config(FLEET)
    rules = CrossingRules()
    trips = crossing_trips(cfg, 10, seed=0)
    assert trips == crossing_trips(cfg, 10, seed=0)
    assert trips != crossing_trips(cfg, 10, seed=1)
    assert [t.robot_id for t in trips] == [f"r{k}" for k in range(1, 11)]
    grid = Grid.from_config(cfg.area)
    occ = rasterize_shapes(grid, [o.shape for o in cfg.world.obstacles]).astype(bool)
    ox, oy = grid.point_xy(*np.nonzero(occ))
    for pts in ([t.start for t in trips], [t.goal for t in trips]):
        p = np.asarray(pts)
        d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
        assert d[np.triu_indices(len(p), 1)].min() >= rules.spacing_m
        for x, y in pts:  # clear of every obstacle (the timed ones too) and of the edge
            assert np.hypot(ox - x, oy - y).min() >= rules.clearance_m - grid.resolution_m
            assert min(x, y, grid.width_m - x, grid.height_m - y) >= rules.clearance_m - grid.resolution_m
    swaps = {t.robot_id: t for t in trips if t.swap_with}
    assert swaps, "some pairs swap places"
    by_id = {t.robot_id: t for t in trips}
    for t in swaps.values():
        partner = by_id[str(t.swap_with)]
        assert t.goal == partner.start and partner.swap_with == t.robot_id
    for t in trips:  # across the floor's centre
        assert math.dist(t.start, t.goal) > 5.0
    with pytest.raises(ConfigError):
        crossing_trips(cfg, 60, seed=0, rules=CrossingRules(attempts=3))


def test_ends_whose_footprint_touches_unsafe_points_are_named() -> None:
    cfg = load_config(FLEET)
    grid = Grid.from_config(cfg.area)
    x, y = np.meshgrid(grid.x_m, grid.y_m)
    s = np.ones(grid.shape)
    s[np.hypot(x - 5.0, y - 5.0) <= 0.3] = 0.0   # an obstacle
    s[np.hypot(x - 2.0, y - 2.0) <= 0.1] = np.nan  # no evidence: not safe either
    trips = [Trip("r1", (5.0, 5.4), (8.0, 8.0)),   # the start's disc reaches 5.25 < 5.3
             Trip("r2", (5.0, 5.5), (2.0, 2.2))]   # 0.05 m clear; the goal's disc covers the unknown
    assert unsafe_ends(trips, {"S": s}, grid, R, 0.5) == [
        {"robot": "r1", "end": "start", "xy": [5.0, 5.4]}, {"robot": "r2", "end": "goal", "xy": [2.0, 2.2]}]


# ---- the real processes ----------------------------------------------------------------------------
@pytest.mark.e2e
@pytest.mark.timeout(280)
def test_fleet_demo_runs_three_robots_end_to_end(tmp_path) -> None:
    duration = 25.0
    proc = subprocess.run([sys.executable, "-m", "ccd_server.tools.fleet_demo", "--config", str(FLEET),
                           "--robots", "3", "--seed", "0", "--duration-s", str(duration), "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=250, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    doc = json.loads((tmp_path / "fleet_demo.json").read_text())
    assert (tmp_path / "fleet_demo.png").stat().st_size > 10_000
    rows = doc["table"]
    assert [r["robot"] for r in rows] == ["r1", "r2", "r3"]
    for r in rows:
        assert r["poses_heard"] > 0, r
        assert r["distance_m"] >= 0.0
        assert r["waits"] >= r["holds"] >= 0 and (r["waits"] == 0) == (r["holds"] == 0)
        if r["arrived"]:
            assert 0.0 < r["time_s"] <= duration + 1.0
            assert r["distance_m"] >= math.dist(r["start"], r["goal"]) - 0.1
        else:
            assert r["time_s"] is None
        # every robot ran beside the others, and no disc can be inside another by more than both radii
        assert r["min_separation_m"] is not None and r["min_separation_m"] >= -2 * doc["robot_radius_m"]
        assert (tmp_path / "traces" / f"{r['robot']}.json").exists()
    fleet = doc["fleet"]
    assert fleet["robots"] == 3 and fleet["all_arrived"] == all(r["arrived"] for r in rows)
    assert (fleet["makespan_s"] is None) == (not fleet["all_arrived"])
    assert fleet["min_separation_m"] == min(r["min_separation_m"] for r in rows)
    assert (fleet["contacts"] > 0) == (fleet["min_separation_m"] < 0)
    # the poses heard and the robots' own steps tell the same story
    assert abs(fleet["min_separation_from_traces_m"] - fleet["min_separation_m"]) < 0.05
    assert "fleet:" in proc.stdout and "error:" not in proc.stderr
