"""The coverage check (ccd_server/tools/coverage.py): free raster points inside no cone."""

from __future__ import annotations

import math

import pytest

from ccd_server.tools.coverage import main, permanent_obstacles, scenario_coverage
from wsn_common.config import ScenarioConfig
from wsn_common.geometry import Grid


def _cfg(max_range_m: float, obstacles=(), sensors=None, width_m: float = 4.0) -> ScenarioConfig:
    data = {"area": {"width_m": width_m, "height_m": 4.0, "cell_m": 1.0, "resolution_m": 0.1},
            "sensor_model": {"max_range_m": max_range_m},
            "world": {"obstacles": list(obstacles)}}
    if sensors is not None:
        data["sensors"] = {"kind": "explicit", "sensors": sensors}
    return ScenarioConfig.model_validate(data)


def test_corner_sonars_cover_cells_when_range_exceeds_half_the_diagonal():
    # a point of a 1 m cell is at most 0.707 m from its nearest corner, and every corner sonar
    # of the cell looks into all of it
    full = scenario_coverage(_cfg(0.75))
    assert full.free_points == 40 * 40
    assert full.uncovered_points == 0 and full.complete
    assert full.cones_per_free_point_min >= 1
    short = scenario_coverage(_cfg(0.6))
    assert short.uncovered_points > 0 and not short.complete
    # the holes are the cell centres' neighbourhoods: 16 cells, each a disc-ish patch
    assert 0.0 < short.uncovered_share < 0.2


def test_permanent_obstacle_points_are_not_floor_and_timed_ones_are():
    rack = {"id": "rack", "shape": {"type": "rect", "min": [1.0, 1.0], "max": [2.0, 2.0]}}
    pallet = {"id": "pallet", "shape": {"type": "rect", "min": [3.0, 3.0], "max": [4.0, 4.0]}, "appear_s": 5.0}
    cfg = _cfg(1.0, [rack, pallet])
    blocked = permanent_obstacles(cfg, Grid.from_config(cfg.area))
    assert int(blocked.sum()) == 100  # the rack's 10 x 10 points, not the pallet's
    assert scenario_coverage(cfg).free_points == 1600 - 100


def test_a_wall_shadows_what_is_behind_it():
    # one sonar at the west edge looking east with 1.5 m range; a wall at x 1.0-1.2 in front of it
    sonar = [{"id": 0, "x_m": 0.05, "y_m": 2.0, "heading_rad": 0.0, "aperture_deg": 30.0}]
    wall = {"id": "wall", "shape": {"type": "rect", "min": [1.0, 1.5], "max": [1.2, 2.5]}}
    open_floor = scenario_coverage(_cfg(1.5, [], sonar, width_m=4.0))
    walled = scenario_coverage(_cfg(1.5, [wall], sonar, width_m=4.0))
    assert open_floor.unseen_points == open_floor.uncovered_points  # nothing in the way
    # in a cone but behind the wall: more unseen than uncovered (the shadow is x 1.2-1.55)
    assert walled.unseen_points > walled.uncovered_points
    shadow = walled.unseen_points - walled.uncovered_points
    cone_pts = open_floor.free_points - open_floor.uncovered_points
    assert 0 < shadow < cone_pts
    assert math.isclose(walled.unseen_share, walled.unseen_points / walled.free_points)


def test_cli_exit_status(tmp_path, capsys):
    ok = tmp_path / "ok.toml"
    ok.write_text('[area]\nwidth_m = 4.0\nheight_m = 4.0\ncell_m = 1.0\nresolution_m = 0.1\n'
                  '[sensor_model]\nmax_range_m = 1.0\n')
    assert main(["--config", str(ok)]) == 0
    assert '"complete": true' in capsys.readouterr().out
    assert main(["--config", str(ok), "--set", "sensor_model.max_range_m=0.5"]) == 1
    assert main(["--config", str(tmp_path / "missing.toml")]) == 2
    assert capsys.readouterr().err.startswith("error:")


@pytest.mark.parametrize("name", ["warehouse"])
def test_shipped_warehouse_sees_every_free_point(name):
    from wsn_common.config import load_config
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml")
    cov = scenario_coverage(cfg)
    assert cov.uncovered_points == 0 and cov.unseen_points == 0
    assert cov.cones_per_free_point_min >= 1
    assert cov.cones_per_free_point_median >= 2  # most of the floor is seen twice
