"""ccd_server.tools.figures: the plots write real PNGs; obstacle outlines follow the raster."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from ccd_server.tools.figures import (
    _crop_box,
    _Frame,
    _mask_edges,
    plot_calibration,
    plot_cspace,
    plot_static_map,
    plot_trajectories,
    reachable_from,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    return struct.unpack(">II", data[16:24])


def _arrays(cells: int = 3, k: int = 4, res: float = 0.05) -> dict[str, np.ndarray]:
    """A small map file: ``cells`` x ``cells`` cells of ``k`` x ``k`` points, row 0 = top."""
    n = cells * k
    r = np.arange(n) // k
    cell_id = (r[:, None] * cells + r[None, :] + 1).astype(np.int32)
    s = np.tile(np.linspace(0.0, 1.0, n), (n, 1))  # S grows to the right (x)
    s[0, 0] = np.nan  # one unknown point, top-left
    truth = np.zeros((n, n), dtype=np.uint8)
    truth[k:k + 2, k + 1:k + 3] = 1  # a 2 x 2 obstacle inside cell 5 (the centre cell)
    occupancy = np.zeros((n, n), dtype=np.uint8)
    occupancy[k:2 * k, k:2 * k] = 1  # the whole centre cell
    zeros = np.zeros((n, n))
    return {
        "E": zeros, "O": zeros, "A": zeros, "I": zeros, "S": s, "U": 1.0 - s,
        "cell_id": cell_id, "occupancy": occupancy, "logodds": zeros, "truth": truth,
        "x_m": (np.arange(n) + 0.5) * res, "y_m": n * res - (np.arange(n) + 0.5) * res,
        "resolution_m": np.asarray(res), "safe_threshold": np.asarray(0.5),
        "robot_radius_m": np.asarray(0.05),
    }


def test_frame_reads_cells_from_cell_ids():
    f = _Frame(_arrays(cells=3, k=4, res=0.05))
    assert (f.k, f.n_cell_rows, f.n_cell_cols) == (4, 3, 3)
    assert f.cell_m == pytest.approx(0.2)
    assert f.extent == pytest.approx((0.0, 0.6, 0.0, 0.6))
    assert f.cell_label(0, 0) == 1 and f.cell_label(0, 2) == 3 and f.cell_label(2, 0) == 7
    assert f.cell_center(0, 0) == pytest.approx((0.1, 0.5))  # top-left cell: high y


def test_mask_edges_outline_one_point_and_a_wall_point():
    arrays = _arrays(cells=1, k=3, res=1.0)  # a 3 x 3 raster, 1 m points, height 3 m
    frame = _Frame(arrays)
    mask = np.zeros((3, 3), dtype=bool)
    mask[1, 2] = True  # row 1 (middle), col 2 (right wall): x in [2, 3], y in [1, 2]
    segs = {tuple(map(tuple, np.round(s, 9))) for s in _mask_edges(mask, frame)}
    assert segs == {
        ((2.0, 2.0), (3.0, 2.0)),  # top edge
        ((2.0, 1.0), (3.0, 1.0)),  # bottom edge
        ((2.0, 2.0), (2.0, 1.0)),  # left edge
        ((3.0, 2.0), (3.0, 1.0)),  # right edge, on the raster border: closed
    }


def test_plot_static_map_writes_a_png(tmp_path):
    out = tmp_path / "sub" / "static.png"  # the folder is created
    plot_static_map(_arrays(), out, title="tiny")
    w, h = _png_size(out)
    assert out.stat().st_size > 10_000
    assert 0.8 * w < h < 1.2 * w  # 2 x 2 panels: full maps on top, zooms below
    flat = tmp_path / "static2.png"
    plot_static_map(_arrays(), flat, title="tiny", zoom=False)
    w2, h2 = _png_size(flat)
    assert w2 == w and w2 > 1.5 * h2  # one row only


def test_reachable_from_stops_at_unsafe_points_and_at_the_footprint():
    # 1 m points, row 0 = top. A wall of unsafe points in column 2 with one gap in row 4.
    s = np.ones((5, 5))
    s[:4, 2] = 0.0
    r = reachable_from(s, 1.0, 0.5, 0.0, (0, 0))  # a point robot goes through the gap
    assert r[0, 4] and r[4, 2] and not r[0, 2]
    s[4, 2] = 0.0
    r = reachable_from(s, 1.0, 0.5, 0.0, (0, 0))  # gap closed: the left two columns only
    assert r[:, :2].all() and not r[:, 2:].any()
    s[4, 2] = 1.0
    r = reachable_from(s, 1.0, 0.5, 1.0, (1, 0))  # a disc of radius 1 point does not fit the gap
    assert not r.any()  # (nor the border: the footprint would stick out of the raster)
    r = reachable_from(np.ones((7, 7)), 1.0, 0.5, 1.0, (3, 3))
    assert r[1:6, 1:6].all() and not r[0].any() and not r[-1].any() and not r[:, 0].any()
    r = reachable_from(np.full((5, 5), np.nan), 1.0, 0.5, 0.0, (2, 2))  # unknown is never safe
    assert not r.any()


def test_plot_static_map_without_obstacles_or_contour(tmp_path):
    a = _arrays()
    a["truth"][:] = 0
    a["S"] = np.full_like(a["S"], 0.8)  # no S = threshold crossing: no contour to draw
    out = tmp_path / "empty.png"
    plot_static_map(a, out, title="nothing to outline")
    assert out.stat().st_size > 5_000


def test_plot_trajectories_writes_a_png(tmp_path):
    runs = [
        {"mode": "global", "arrived": True,
         "trajectory": [[0.0, 0.1, 0.5, 1], [1.0, 0.3, 0.3, 5], [2.0, 0.5, 0.1, 9]],
         "plans": [[0.0, 1, "new_goal", 3, 0.1, 0.5, 1], [1.0, 2, "map_changed", 2, 0.3, 0.3, 5]]},
        {"mode": "local_only", "arrived": False,
         "trajectory": [[0.0, 0.1, 0.5, 1], [1.5, 0.1, 0.2, 7]], "plans": []},
        {"trajectory": [], "plans": []},  # an empty run is drawn as nothing, not an error
    ]
    out = tmp_path / "traj.png"
    plot_trajectories(_arrays(), runs, out, title="two runs", goal_xy=(0.5, 0.1))
    w, h = _png_size(out)
    assert out.stat().st_size > 10_000 and w > 500 and h > 500


def test_no_pyplot_figures_left_open(tmp_path):
    plot_static_map(_arrays(), tmp_path / "a.png", title="a")
    plot_trajectories(_arrays(), [], tmp_path / "b.png", title="b")
    if "matplotlib.pyplot" in sys.modules:  # some other test may use pyplot: ours must add nothing
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []


def test_crop_box_keeps_the_cells_around_the_points_plus_a_margin():
    frame = _Frame(_arrays(cells=10, k=2, res=0.1))  # 10 x 10 cells of 0.2 m, height 2 m
    pts = np.array([[0.05, 1.95], [0.3, 1.7]])  # cells (row 0, col 0) and (row 1, col 1)
    assert _crop_box(frame, pts, 2) == (0, 4, 0, 4)
    assert _crop_box(frame, np.array([[1.9, 0.1]]), 1) == (8, 10, 8, 10)  # clipped to the area
    assert _crop_box(frame, np.zeros((0, 2)), 2) == (0, 10, 0, 10)


def test_plot_cspace_writes_one_panel_per_threshold(tmp_path):
    one, three = tmp_path / "c1.png", tmp_path / "c3.png"
    plot_cspace(_arrays(), one, title="c-space", radius_m=0.05, thresholds=[0.5])
    plot_cspace(_arrays(), three, title="c-space", radius_m=0.05, thresholds=[0.2, 0.5, 0.8],
                notes={0.5: "a note"})
    (w1, h1), (w3, h3) = _png_size(one), _png_size(three)
    assert h1 == h3 and 2.5 * w1 < w3 < 3.5 * w1
    with pytest.raises(ValueError):
        plot_cspace(_arrays(), tmp_path / "none.png", title="x", radius_m=0.05, thresholds=[])


def _calibration_doc(chosen: bool) -> dict:
    def row(t, fs, esc):
        q = {"p10": 0.0, "median": esc / 10, "p90": esc / 5, "mean": esc / 10}
        return {"threshold": t, "layouts_with_false_safe": fs, "escape_share_robot": esc,
                "escape_radius_m": q, "ideal_escape_radius_m": {"median": 0.08}}
    table = {"dr=0.05 mod=off dombi": [row(0.1, 5, 0.8), row(0.3, 0, 0.2)],
             "dr=0.05 mod=on algebraic_sum": [row(0.1, 1, 0.5), row(0.3, 0, 0.0)]}
    return {"table": table, "layouts": 10, "robot_radius_m": 0.04, "covered_cells": [2, 5, 6],
            "area_coverage": {"min": 0.02, "max": 0.25},
            "chosen": {"setting": "dr=0.05 mod=off dombi", **table["dr=0.05 mod=off dombi"][1]}
            if chosen else None}


@pytest.mark.parametrize("chosen", [True, False])
def test_plot_calibration_writes_a_png(tmp_path, chosen):
    out = tmp_path / "cal.png"
    plot_calibration(_calibration_doc(chosen), out)
    w, h = _png_size(out)
    assert out.stat().st_size > 10_000 and w > 1.8 * h
