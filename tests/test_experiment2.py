"""``ccd-server experiment2``: a tiny variant (one layout, two seeds) run in-process, its metrics
recomputed from the trajectories, its statistics and its CLI errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ccd_server.cli import main
from ccd_server.tools.experiment2 import RunSettings, run_scenario, simulate
from ccd_server.tools.experiment2_layouts import LAYOUTS, draw
from ccd_server.tools.experiment2_report import markdown_table, publish, run_experiment, write_outputs
from ccd_server.tools.experiment2_stats import bootstrap_mean_interval, summarise, wilson_interval
from wsn_common.config import load_config
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(ROOT / "configs" / "paper_dynamic.toml")
SETTINGS = RunSettings(duration_s=25.0, trajectory_every=1)


@pytest.fixture(scope="module")
def tiny() -> dict:
    return run_experiment(CFG, ["paper_pocket"], seeds=2, modes=["global_fuzzy", "local_only"],
                          settings=SETTINGS, workers=1)


def _pocket_distance(run: dict) -> float:
    """Distance driven with the step's midpoint in the pocket, after the walls appeared."""
    inst = draw(run["layout"], run["seed"])
    x0, y0, x1, y1 = inst.pocket
    t0 = min(run["appeared_s"])
    tr = np.asarray(run["trajectory"])
    total = 0.0
    dt = 1.0 / CFG.nodes.rate_hz
    for a, b in zip(tr[:-1], tr[1:]):
        mx, my = (a[1] + b[1]) / 2, (a[2] + b[2]) / 2
        if b[0] - dt >= t0 - 1e-6 and x0 <= mx <= x1 and y0 <= my <= y1:
            total += math.hypot(b[1] - a[1], b[2] - a[2])
    return total


def test_global_fuzzy_arrives_clear_of_the_walls_and_avoids_the_pocket(tiny):
    runs = tiny["runs"]
    fuzzy = [r for r in runs if r["mode"] == "global_fuzzy"]
    local = [r for r in runs if r["mode"] == "local_only"]
    assert len(fuzzy) == len(local) == 2
    res = CFG.area.resolution_m
    for r in fuzzy:
        assert r["arrived"] and not r["entered_obstacle"]
        assert r["min_clearance_m"] > -res
        assert len(r["appeared_s"]) == 2  # both walls appeared during the trip
    for r in local:
        assert r["arrived"]
    # the robot with the whole map turns before the pocket; the local-only robot walks into it
    assert np.mean([r["pocket_distance_m"] for r in local]) > np.mean([r["pocket_distance_m"] for r in fuzzy]) + 0.3


def test_the_metrics_are_those_of_the_trajectories(tiny):
    grid = Grid.from_config(CFG.area)
    goal = grid.cell_center(CFG.robot.goal_cell)
    start = grid.cell_center(CFG.robot.start_cell)
    for r in tiny["runs"]:
        tr = np.asarray(r["trajectory"])
        np.testing.assert_allclose(tr[0, 1:], start, atol=1e-4)
        length = float(np.hypot(*np.diff(tr[:, 1:], axis=0).T).sum())
        assert r["path_length_m"] == pytest.approx(length, abs=2e-3)
        assert r["time_to_goal_s"] == pytest.approx(tr[-1, 0], abs=1e-6)
        assert math.hypot(tr[-1, 1] - goal[0], tr[-1, 2] - goal[1]) <= CFG.robot.waypoint_tolerance_m + 1e-3
        assert r["pocket_distance_m"] == pytest.approx(_pocket_distance(r), abs=2e-3)
        assert r["path_length_m"] >= math.dist(start, goal)


def test_summaries_table_and_files(tiny, tmp_path):
    s = tiny["summary"]["paper_pocket"]["global_fuzzy"]
    assert s["runs"] == 2 and s["arrived"] == 2 and s["success_rate"] == 1.0
    lo, hi = s["path_length_m"]["ci95"]
    assert lo <= s["path_length_m"]["mean"] <= hi
    table = markdown_table(tiny)
    assert "| paper_pocket | local_only | 2/2 |" in table and "| all | global_fuzzy |" in table
    paths = write_outputs(tiny, tmp_path)
    assert all(p.exists() and p.stat().st_size > 0 for p in paths)
    assert json.loads(paths[0].read_text())["summary"]["all"]["local_only"]["runs"] == 2
    pub = json.loads(publish(tiny, tmp_path / "pub")[0].read_text())
    assert pub["summary"] == json.loads(paths[0].read_text())["summary"]
    assert all(bool(r["trajectory"]) == (r["seed"] == 0) for r in pub["runs"])


def test_the_modes_see_the_same_walls_and_plan_on_their_own_map():
    inst = draw("door_closing", 3)
    assert inst == draw("door_closing", 3) and inst != draw("door_closing", 4)
    binary = run_scenario(CFG, inst, "global_binary")
    assert binary.planner.map.kind == "binary" and run_scenario(CFG, inst, "local_only").planner.map.kind == "fuzzy"
    assert [o.id for o in binary.world.obstacles] == ["wall_left", "wall_right"]
    with pytest.raises(ConfigError):
        run_scenario(CFG, inst, "teleport")
    with pytest.raises(ConfigError):
        draw("maze", 0)
    assert len(LAYOUTS) >= 4


def test_an_obstacle_never_appears_on_the_robot():
    # the pocket appears while the robot is inside it (cell 61), yet never on it nor closer
    # than the robot can stop
    r = simulate(CFG, draw("pocket_inside", 0), "local_only", RunSettings(duration_s=25.0))
    assert r.arrived and len(r.appeared_s) == 2
    assert r.min_clearance_m > -CFG.area.resolution_m and not r.entered_obstacle


def test_wilson_and_bootstrap():
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(0.8389, abs=1e-3)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-3)
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(0.299, abs=1e-3) and hi == pytest.approx(0.701, abs=1e-3)
    x = [1.0, 2.0, 3.0, 10.0]
    a = bootstrap_mean_interval(x, seed=5)
    assert a == bootstrap_mean_interval(x, seed=5) and a[0] < np.mean(x) < a[1]
    assert bootstrap_mean_interval([], seed=0) is None
    empty = summarise([{"arrived": False, "entered_obstacle": True, "path_length_m": 1.0,
                        "time_to_goal_s": None, "pocket_distance_m": 0.5}])
    assert empty["success_rate"] == 0.0 and empty["path_length_m"]["mean"] is None and empty["entered_obstacle"] == 1


@pytest.mark.parametrize("argv, text", [
    (["experiment2", "--layouts", "maze"], "unknown layout"),
    (["experiment2", "--seeds", "0"], "--seeds"),
    (["experiment2", "--modes", "teleport"], "unknown mode"),
])
def test_cli_errors_are_one_line(argv, text, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(tmp_path / "x"), "--workers", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and text in err[0]
