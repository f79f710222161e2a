"""ccd_server.tools.calibration: the measures of ``ccd-server calibrate`` on small hand-made maps."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.tools.calibration import (
    CornerLayout,
    Setting,
    choose,
    distance_to_rects,
    evaluate_map,
    flood_fill,
    largest_radius,
    layout_config,
    random_layout,
    random_rects,
    rect_coverage,
    summarise,
)
from wsn_common.config import AreaConfig, ScenarioConfig
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid

RES = 0.025


def _grid(cells: int = 3) -> Grid:
    return Grid.from_config(AreaConfig(width_m=0.25 * cells, height_m=0.25 * cells, cell_m=0.25,
                                       resolution_m=RES))


def test_corner_layout_names_the_papers_cells():
    c = CornerLayout(20)
    assert (c.start, c.covered, c.beyond) == (1, (2, 21, 22), (3, 23, 41, 42, 43))
    assert CornerLayout(4).beyond == (3, 7, 9, 10, 11)
    with pytest.raises(ConfigError):
        CornerLayout(2)


def test_flood_fill_is_4_connected_and_empty_from_a_blocked_start():
    free = np.array([[1, 0, 0],
                     [0, 1, 0],
                     [0, 1, 1]], dtype=bool)
    assert flood_fill(free, 0, 0).tolist() == [[True, False, False], [False] * 3, [False] * 3]
    reach = flood_fill(free, 1, 1)
    assert reach.sum() == 3 and not reach[0, 0]  # the diagonal step would cut a corner
    assert not flood_fill(free, 0, 1).any()


def test_distance_to_rects_is_exact_and_zero_inside():
    g = _grid(1)  # 10 x 10 points, centres at 0.0125 + k * 0.025
    d = distance_to_rects(g, [(0.1, 0.1, 0.15, 0.15)])
    i, j = g.point_index(0.1125, 0.1375)
    assert d[i, j] == 0.0
    i, j = g.point_index(0.0125, 0.2375)  # top-left point: dx = 0.0875, dy = 0.0875
    assert d[i, j] == pytest.approx(np.hypot(0.0875, 0.0875))
    assert np.isinf(distance_to_rects(g, [])).all()


@pytest.mark.parametrize("seed", range(20))
def test_random_rects_stay_in_the_cell_and_cover_the_drawn_share(seed):
    rng = np.random.default_rng(seed)
    bounds = (0.25, 0.5, 0.5, 0.75)
    rects = random_rects(rng, bounds, (0.02, 0.25), 0.03, 2)
    assert 1 <= len(rects) <= 2
    for x0, y0, x1, y1 in rects:
        assert 0.25 <= x0 < x1 <= 0.5 and 0.5 <= y0 < y1 <= 0.75
        assert min(x1 - x0, y1 - y0) >= 0.03 - 1e-4
    assert 0.02 - 1e-3 <= rect_coverage(bounds, rects) <= 0.25 + 1e-3


def test_random_layout_is_seeded_and_covers_only_the_start_cells_neighbours():
    g = _grid(4)
    a = random_layout(np.random.default_rng(7), g, CornerLayout(4))
    b = random_layout(np.random.default_rng(7), g, CornerLayout(4))
    assert a == b
    cells = {g.cell_at((r[0] + r[2]) / 2, (r[1] + r[3]) / 2) for r in a}
    assert cells == {2, 5, 6}


def test_layout_config_replaces_area_obstacles_seed_and_setting():
    base = ScenarioConfig()
    cfg = layout_config(base, 4, [(0.3, 0.8, 0.35, 0.85)], 11, Setting(0.03, True, "algebraic_sum"))
    assert (cfg.area.width_m, cfg.area.height_m) == (1.0, 1.0)
    assert cfg.world.seed == 11 and len(cfg.world.obstacles) == 1
    assert cfg.world.obstacles[0].shape.min == (0.3, 0.8)
    assert (cfg.sensor_model.delta_r_m, cfg.sensor_model.angular_modulation, cfg.aggregation.union) == (
        0.03, True, "algebraic_sum")
    assert cfg.sensor_model.k_e == base.sensor_model.k_e  # everything else is the base's


def _toy(s_on_obstacle: float, s_free: float = 0.9):
    """A 3 x 3-cell map: S = s_free everywhere but on one 5 x 5 cm obstacle in cell 2."""
    g = _grid(3)
    rect = (0.35, 0.6, 0.4, 0.65)  # in cell 2 (x 0.25-0.5, y 0.5-0.75)
    dist = distance_to_rects(g, [rect])
    truth = dist == 0
    s = np.full(g.shape, s_free)
    s[truth] = s_on_obstacle
    return g, s, truth, dist


def _evaluate(g, s, truth, dist, thresholds=(0.5,), radii=(0.025, 0.05), pad=0.0):
    c = CornerLayout(3)
    return evaluate_map(s, truth, dist, g.cell_id_raster(), g.resolution_m, np.array(thresholds),
                        np.array(radii), g.point_index(*g.cell_center(1)), c.covered, c.beyond, pad)


def test_a_map_that_sees_the_obstacle_has_no_false_safe_and_the_robot_escapes():
    g, s, truth, dist = _toy(s_on_obstacle=0.0)
    r = _evaluate(g, s, truth, dist)
    assert r.obstacle_points == int(truth.sum()) == 4
    assert r.false_safe_points.tolist() == [0]
    assert r.escapes.tolist() == [[True, True]] and r.ideal_escapes.tolist() == [True, True]
    assert r.enters[0].all()
    # the disc of 0.05 m is only 2 raster points: a centre 0.05 m from the edge, between two
    # points, overlaps the obstacle while its raster footprint misses it; the pad catches it
    assert r.false_safe_placements[0, 1] > 0
    assert _evaluate(g, s, truth, dist, pad=RES / 2).false_safe_placements.sum() == 0


def test_a_map_blind_to_the_obstacle_is_false_safe_on_every_overlapping_placement():
    g, s, truth, dist = _toy(s_on_obstacle=0.9)
    r = _evaluate(g, s, truth, dist, thresholds=(0.5, 0.95))
    assert r.false_safe_points.tolist() == [4, 0]
    # at 0.5 every placement overlapping the obstacle is footprint-safe (it is far from the walls)
    assert r.false_safe_placements[0].tolist() == r.overlapping.tolist()
    assert r.false_safe_placements[1].tolist() == [0, 0]  # nothing is safe at 0.95
    assert not r.escapes[1].any()


def test_a_barrier_across_the_covered_cells_traps_the_robot_that_a_perfect_map_lets_out():
    g, s, truth, dist = _toy(s_on_obstacle=0.0)
    s[:, 10:12] = 0.0   # an unsafe band down the whole area at x 0.25-0.3 ...
    s[10:12, :] = 0.0   # ... and across it at y 0.45-0.5: cell 1 is closed off
    r = _evaluate(g, s, truth, dist)
    assert not r.escapes.any() and r.ideal_escapes.all()


def test_largest_radius_counts_the_unbroken_run_from_the_smallest():
    radii = np.array([0.01, 0.02, 0.04])
    flags = np.array([[True, True, False], [False, True, True], [True, True, True]])
    assert largest_radius(flags, radii).tolist() == [0.02, 0.0, 0.04]


def _row(t, fs, share):
    return {"threshold": t, "false_safe_points": 0, "false_safe_placements": fs,
            "escape_share_robot": share, "escape_radius_m": {"median": share / 10}}


def test_choose_needs_zero_false_safe_down_to_threshold_minus_margin():
    table = {
        "a": [_row(0.1, 3, 0.9), _row(0.2, 0, 0.6), _row(0.3, 0, 0.3), _row(0.4, 0, 0.1)],
        "b": [_row(0.1, 0, 0.5), _row(0.2, 0, 0.4), _row(0.3, 0, 0.2), _row(0.4, 0, 0.0)],
    }
    assert choose(table, 0.0)["setting"] == "a" and choose(table, 0.0)["threshold"] == 0.2
    pick = choose(table, 0.1)  # a@0.2 needs a@0.1 clean: no; a@0.3 (0.3) < b@0.2 (0.4)
    assert (pick["setting"], pick["threshold"]) == ("b", 0.2)
    assert choose(table, 0.5) is None  # no threshold of the grid lies 0.5 below another
    dirty = {"a": [_row(0.1, 1, 0.9), _row(0.2, 2, 0.5)]}
    assert choose(dirty, 0.0) is None


def test_summarise_shares_are_of_the_layouts_a_perfect_map_allows():
    g, s, truth, dist = _toy(s_on_obstacle=0.0)
    free = _evaluate(g, s, truth, dist, radii=(0.025, 0.04))
    s2 = s.copy()
    s2[:, 10:12] = 0.0
    s2[10:12, :] = 0.0
    trapped = _evaluate(g, s2, truth, dist, radii=(0.025, 0.04))
    rows = summarise([free, trapped], np.array([0.5]), np.array([0.025, 0.04]), 0.04)
    assert rows[0]["escape_share_robot"] == 0.5 and rows[0]["ideal_escape_share_robot"] == 1.0
    assert rows[0]["escape_radius_m"]["p10"] == 0.0
    with pytest.raises(ConfigError):
        summarise([free], np.array([0.5]), np.array([0.025, 0.04]), 0.03)
