"""The paper's first experiment (configs/paper_static*.toml), built offline as ``build-map`` does.

What is asserted is what the model really gives (docs/MODEL.md; the scenario files explain). The
scenarios use the setting ``ccd-server calibrate`` chose (docs/figures/calibration/): angular
modulation on, safe_threshold 0.2, and a 0.04 m robot planned as a disc of 0.0525 m.

- both configs: the binary occupancy grid (Fig. 8) marks cells 2, 21 and 22 occupied and cell 1
  free, so cell 1 has no free neighbour; no obstacle point is ever classed safe, and no
  footprint-safe placement of the scenario's robot overlaps an obstacle;
- realistic delta_r (the calibrated 0.04 m): the fuzzy map (Fig. 9) keeps about half of the
  free part of every partly covered cell safe; the 0.04 m robot enters all three (the binary
  grid lets it into none) but cannot leave cell 1 through them: the passage takes a robot
  planned at 0.025 m (a 0.0125 m robot), not at 0.0525 m;
- the paper's literal delta_r (0.15 m): little safe area in cells 2, 21, 22; only a single
  raster point gets out, and the 0.04 m robot cannot even enter a partly covered cell.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ccd_server.cli import main
from wsn_common.config import load_config
from ccd_server.planning.costmap import CostField
from wsn_common.discs import disc_half_widths
from wsn_common.geometry import Grid
from ccd_server.tools.calibration import distance_to_rects
from ccd_server.tools.figures import reachable_from
from ccd_server.tools.offline import build_map
from wsn_common.gridsearch import NoPath, Plan, astar

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
CALIBRATION = Path(__file__).resolve().parents[1] / "docs" / "figures" / "calibration" / "calibration.json"
ROUNDS = 20
PARTLY_COVERED = (2, 21, 22)
BEYOND = (3, 23, 41, 42, 43)  # cells that touch none of cell 1's sides
DEMO_ROBOT_RADIUS_M = 0.08
ROBOT_RADIUS_M = 0.04  # the physical robot of the scenarios
FOOTPRINT_PAD_M = 0.0125  # half a raster spacing (ccd-server calibrate --footprint-pad)
RASTER_KEYS = ("E", "O", "A", "I", "S", "U", "cell_id", "occupancy", "logodds", "truth", "occupancy_grid")
SCALAR_KEYS = ("resolution_m", "safe_threshold", "robot_radius_m", "frame_id")


def _build(name: str):
    cfg = load_config(CONFIGS / f"{name}.toml")
    arrays, _ = build_map(cfg, ROUNDS)
    return cfg, Grid.from_config(cfg.area), arrays


@pytest.fixture(scope="module")
def realistic():
    return _build("paper_static")


@pytest.fixture(scope="module")
def literal():
    return _build("paper_static_literal")


@pytest.fixture(scope="module", params=["paper_static", "paper_static_literal"])
def either(request, realistic, literal):
    return realistic if request.param == "paper_static" else literal


def _plans(cfg, grid: Grid, arrays, radius_m: float) -> dict[int, Plan | NoPath]:
    """A* from the centre of cell 1 to the centre of each cell in BEYOND, footprint-lethal test."""
    field = CostField(grid.shape, grid.resolution_m, cfg.planner, radius_m)
    field.update(arrays["S"], arrays["U"], None)
    start = grid.point_index(*grid.cell_center(1))
    return {c: astar(field.weight, field.lethal, start, grid.point_index(*grid.cell_center(c)),
                     grid.resolution_m) for c in BEYOND}


def _footprint_min_s(s: np.ndarray, rc: np.ndarray, radius_pts: float) -> np.ndarray:
    """Smallest S within the disc footprint around each raster point (outside the raster: 0)."""
    half = disc_half_widths(radius_pts)
    r = (len(half) - 1) // 2
    out = np.full(len(rc), np.inf)
    for k, hw in enumerate(half):
        for dj in range(-hw, hw + 1):
            i, j = rc[:, 0] + k - r, rc[:, 1] + dj
            inside = (i >= 0) & (i < s.shape[0]) & (j >= 0) & (j < s.shape[1])
            v = np.where(inside, s[np.clip(i, 0, s.shape[0] - 1), np.clip(j, 0, s.shape[1] - 1)], 0.0)
            out = np.minimum(out, np.nan_to_num(v, nan=0.0))
    return out


def _occupied(grid: Grid, arrays, cell: int) -> bool:
    return bool(arrays["occupancy"][grid.cell_slice(cell)].any())


# ---- the scenario files -----------------------------------------------------------------------


def test_scenarios_are_the_papers_setup_and_differ_only_in_delta_r(realistic, literal):
    cfg, lit = realistic[0], literal[0]
    a, m = cfg.area, cfg.sensor_model
    assert (a.width_m, a.height_m, a.cell_m, a.resolution_m) == (5.0, 5.0, 0.25, 0.025)
    assert cfg.sensors.kind == "cell_corners" and cfg.sensors.vertex_stride == 1
    assert (m.k_e, m.k_o, m.max_range_m, m.d_v_m, m.aperture_deg, m.noise_std_m) == (
        0.15, 0.25, 0.3, 1.2, 90.0, 0.01)
    assert cfg.aggregation.union == "dombi"
    assert (m.delta_r_m, lit.sensor_model.delta_r_m) == (0.04, 0.15)
    assert m.angular_modulation and cfg.planner.safe_threshold == 0.2
    assert cfg.robot.radius_m == pytest.approx(ROBOT_RADIUS_M + FOOTPRINT_PAD_M)
    a_dump, b_dump = cfg.model_dump(), lit.model_dump()
    for d in (a_dump, b_dump):
        d.pop("name")
        d["sensor_model"].pop("delta_r_m")
    assert a_dump == b_dump


def test_the_scenario_uses_the_published_calibrations_choice(realistic):
    cfg = realistic[0]
    doc = json.loads(CALIBRATION.read_text())
    chosen = doc["chosen"]
    m = cfg.sensor_model
    assert chosen["setting"] == f"dr={m.delta_r_m:g} mod={'on' if m.angular_modulation else 'off'} dombi"
    assert chosen["threshold"] == cfg.planner.safe_threshold
    assert chosen["false_safe_placements"] == 0 and chosen["false_safe_points"] == 0
    assert doc["layouts"] >= 200 and doc["robot_radius_m"] == ROBOT_RADIUS_M
    assert doc["footprint_pad_m"] == FOOTPRINT_PAD_M and doc["margin"] == cfg.planner.block_hysteresis
    rows = {r["threshold"]: r for r in doc["table"][chosen["setting"]]}
    lower = [r for t, r in rows.items() if t >= chosen["threshold"] - doc["margin"] - 1e-9]
    assert all(r["false_safe_placements"] == 0 for r in lower)  # the margin, measured


def test_obstacles_cover_at_most_a_quarter_of_cells_2_21_22(realistic):
    cfg, grid, arrays = realistic
    truth = arrays["truth"].astype(bool)
    cell_of_truth = set(np.unique(arrays["cell_id"][truth]).tolist())
    assert cell_of_truth == set(PARTLY_COVERED)
    for c in PARTLY_COVERED:
        covered = truth[grid.cell_slice(c)].mean()
        assert 0.0 < covered <= 0.25, (c, covered)
    for ob in cfg.world.obstacles:
        (x0, y0), (x1, y1) = ob.shape.min, ob.shape.max
        assert (x1 - x0) * (y1 - y0) <= 0.25 * cfg.area.cell_m**2 + 1e-12, ob.id
        assert {grid.cell_at(x0, y0), grid.cell_at(x1 - 1e-9, y1 - 1e-9)} <= set(PARTLY_COVERED)


# ---- (a) the binary grid traps cell 1, (c) obstacles are never safe (both configs) -----------------


def test_binary_grid_marks_2_21_22_occupied_and_cell_1_free(either):
    _, grid, arrays = either
    assert not _occupied(grid, arrays, 1)
    assert all(_occupied(grid, arrays, c) for c in PARTLY_COVERED)  # cell 1's only neighbours


def test_no_obstacle_point_is_classed_safe(either):
    cfg, _, arrays = either
    truth = arrays["truth"].astype(bool)
    assert truth.sum() > 0
    s = np.nan_to_num(arrays["S"][truth], nan=0.0)
    assert np.all(s < cfg.planner.safe_threshold)


def test_no_footprint_safe_placement_of_the_robot_overlaps_an_obstacle(either):
    cfg, grid, arrays = either
    field = CostField(grid.shape, grid.resolution_m, cfg.planner, cfg.robot.radius_m)
    field.update(arrays["S"], arrays["U"], None)
    dist = distance_to_rects(grid, [(*o.shape.min, *o.shape.max) for o in cfg.world.obstacles])
    allowed = ~np.asarray(field.lethal)
    assert allowed.sum() > 0.8 * allowed.size
    assert not np.any(allowed & (dist < ROBOT_RADIUS_M))  # the real 0.04 m disc, exact geometry


# ---- (b) realistic delta_r: a way out of cell 1 on the fuzzy map ------------------------------


def _reach_cells(cfg, grid: Grid, arrays, radius_m: float) -> set[int]:
    """Cells the robot's centre reaches from the centre of cell 1 with its footprint safe."""
    reach = reachable_from(arrays["S"], grid.resolution_m, cfg.planner.safe_threshold, radius_m,
                           grid.point_index(*grid.cell_center(1)))
    return set(np.unique(arrays["cell_id"][reach]).tolist())


def test_realistic_map_keeps_safe_area_in_partly_covered_cells(realistic):
    cfg, grid, arrays = realistic
    s, truth, t = arrays["S"], arrays["truth"].astype(bool), cfg.planner.safe_threshold
    for c in PARTLY_COVERED:
        free = s[grid.cell_slice(c)][~truth[grid.cell_slice(c)]]
        assert np.nanmax(free) >= 0.6, c  # Fig. 9: light area inside the occupied cell
        assert np.mean(free >= t) >= 0.4, c  # about half of the free part is safe
    assert np.nanmin(s[grid.cell_slice(1)]) >= 0.6
    far = s[100:, 100:]  # the bottom-right quarter, metres from any obstacle
    assert np.nanmin(far) >= 0.6


def test_the_robot_enters_every_partly_covered_cell_but_cannot_leave_cell_1(realistic):
    cfg, grid, arrays = realistic
    assert cfg.robot.radius_m >= ROBOT_RADIUS_M
    reached = _reach_cells(cfg, grid, arrays, cfg.robot.radius_m)
    assert reached == {1, *PARTLY_COVERED}  # the binary grid allows none of 2, 21, 22
    plans = _plans(cfg, grid, arrays, cfg.robot.radius_m)
    assert all(isinstance(p, NoPath) for p in plans.values()), plans


def test_a_robot_planned_at_0_025_m_has_a_passage_out_of_cell_1(realistic):
    cfg, grid, arrays = realistic
    radius = grid.resolution_m  # a 0.0125 m robot with the footprint pad
    plans = _plans(cfg, grid, arrays, radius)
    assert all(isinstance(p, Plan) for p in plans.values()), plans
    for c in (3, 43):
        path = plans[c].path_rc
        assert arrays["cell_id"][tuple(path[0])] == 1 and arrays["cell_id"][tuple(path[-1])] == c
        steps = np.abs(np.diff(path, axis=0))
        assert steps.max() == 1  # 8-connected
        ok = _footprint_min_s(arrays["S"], path, radius / grid.resolution_m)
        assert np.all(ok >= cfg.planner.safe_threshold)  # footprint-eroded S along the way
        cells = set(arrays["cell_id"][path[:, 0], path[:, 1]].tolist())
        assert cells & set(PARTLY_COVERED)  # it goes through a partly covered cell
    for r in (cfg.robot.radius_m, DEMO_ROBOT_RADIUS_M):
        assert all(isinstance(p, NoPath) for p in _plans(cfg, grid, arrays, r).values()), r


# ---- the paper's literal delta_r ------------------------------------------------------------


def test_literal_delta_r_leaves_little_safe_area_and_no_passage_for_the_robot(literal):
    cfg, grid, arrays = literal
    s, truth, t = arrays["S"], arrays["truth"].astype(bool), cfg.planner.safe_threshold
    for c in PARTLY_COVERED:
        free = s[grid.cell_slice(c)][~truth[grid.cell_slice(c)]]
        assert np.nanmax(free) < 0.45, c  # the echo band is wider than half a cell
        assert np.mean(free >= t) <= 0.25, c
    assert _reach_cells(cfg, grid, arrays, cfg.robot.radius_m) == {1}  # not even into 2, 21, 22
    for radius in (grid.resolution_m, cfg.robot.radius_m, DEMO_ROBOT_RADIUS_M):
        plans = _plans(cfg, grid, arrays, radius)
        assert all(isinstance(p, NoPath) for p in plans.values()), (radius, plans)


# ---- the CLI --------------------------------------------------------------------------------


@pytest.mark.parametrize("body, field", [
    ("[sensor_model]\nk_e = 1.5\n", "sensor_model.k_e"),
    ("[robot]\nradius = 0.1\n", "robot.radius"),
])
def test_bad_config_is_one_line_naming_the_field_and_exit_code_2(tmp_path, capsys, body, field):
    bad = tmp_path / "bad.toml"
    bad.write_text(body)
    out = tmp_path / "x.npz"
    with pytest.raises(SystemExit) as exc:
        main(["build-map", "--config", str(bad), "--rounds", "2", "--out", str(out)])
    assert exc.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and field in err[0], err
    assert not out.exists()


def test_build_map_writes_the_map_file(tmp_path, capsys):
    small = tmp_path / "small.toml"  # 2 x 2 cells around one obstacle: quick
    small.write_text(
        'name = "small"\n[area]\nwidth_m = 0.5\nheight_m = 0.5\n'
        '[[world.obstacles]]\nid = "box"\nshape = { type = "rect", min = [0.3, 0.3], max = [0.4, 0.4] }\n')
    assert tomllib.loads(small.read_text())["area"]["width_m"] == 0.5
    out, png = tmp_path / "m.npz", tmp_path / "m.png"
    assert main(["build-map", "--config", str(small), "--rounds", "3", "--out", str(out), "--png", str(png)]) == 0
    assert png.stat().st_size > 0
    with np.load(out) as z:
        data = {k: z[k] for k in z.files}
    assert set(data) == set(RASTER_KEYS) | {"x_m", "y_m", "origin_m"} | set(SCALAR_KEYS)  # docs/PROTOCOL.md
    assert data["origin_m"].shape == (3,)
    shape = data["S"].shape
    assert shape == (20, 20)
    for k in RASTER_KEYS:
        assert data[k].ndim == 2 and data[k].shape == shape, k
    assert data["x_m"].shape == (shape[1],) and data["y_m"].shape == (shape[0],)
    assert data["y_m"][0] > data["y_m"][-1]  # row 0 is the top
    for k in SCALAR_KEYS:
        assert data[k].ndim == 0, k
    assert data["truth"].sum() > 0 and int(data["cell_id"].max()) == 4
