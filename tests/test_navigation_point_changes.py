"""The navigation fed a map's change point by point (``Navigator.map_changed_at``, the tiled
coordinator's way) ends in the same state as fed it over the dirty rectangle (``map_changed``)."""

from __future__ import annotations

import numpy as np

from ccd_server.planning.navigation import Navigator
from wsn_common.config import config_from_dict
from wsn_common.geometry import Grid
from wsn_common.protocol import Goal, Pose
from wsn_common.regions import DirtyRegion


def _twins():
    cfg = config_from_dict({})
    grid = Grid.from_config(cfg.area)
    navs = (Navigator(cfg, grid), Navigator(cfg, grid))
    S, U = np.full(grid.shape, 0.9), np.zeros(grid.shape)
    for nav in navs:
        nav.map_changed(DirtyRegion.full(grid.shape), S, U)
        for rid, (x, y) in (("a", (0.3, 0.3)), ("b", (0.3, grid.height_m - 0.3)), ("c", (grid.width_m / 2, 0.3))):
            nav.set_pose(rid, Pose(x=x, y=y, theta=0.0, stamp=0.0), now=0.0)
            nav.set_goal(rid, Goal(x=grid.width_m - 0.3, y=grid.height_m / 2), now=0.0)
        nav.due(0.0, 1)
    return grid, navs, S, U


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(a, b, equal_nan=True))


def test_point_changes_give_the_cost_fields_and_plans_of_region_changes():
    grid, (by_region, by_point), S, U = _twins()
    rng = np.random.default_rng(7)
    rows, cols = grid.shape
    replans = 0
    for k in range(12):
        S2, U2 = S.copy(), U.copy()
        # a few clusters far apart (their bounding rectangle is most of the raster), some
        # points written with the value they had (a dirty region's usual content), some unknown
        written = []
        for _ in range(int(rng.integers(1, 4))):
            r, c = int(rng.integers(0, rows - 8)), int(rng.integers(0, cols - 8))
            block = np.s_[r:r + 8, c:c + 8]
            S2[block] = rng.choice([0.0, 0.2, 0.9, np.nan], size=(8, 8))
            U2[block] = np.where(np.isnan(S2[block]), np.nan, 1.0 - S2[block])
            rr, cc = np.mgrid[r:r + 8, c:c + 8]
            written.append(rr.ravel() * cols + cc.ravel())
        unchanged = rng.choice(rows * cols, 50, replace=False)
        flat = np.unique(np.concatenate(written + [unchanged]))
        r, c = np.divmod(flat, cols)
        region = DirtyRegion(int(r.min()), int(r.max()) + 1, int(c.min()), int(c.max()) + 1)
        by_region.map_changed(region, S2[region.slices].copy(), U2[region.slices].copy())
        by_point.map_changed_at(flat, S2.reshape(-1)[flat], U2.reshape(-1)[flat])
        assert _same(by_region.S, by_point.S) and _same(by_region.U, by_point.U)
        assert _same(by_point.S, S2) and _same(by_point.U, U2)
        for rid in ("a", "b", "c"):
            fa, fb = by_region.robots[rid].cost, by_point.robots[rid].cost
            assert np.array_equal(fa.weight, fb.weight) and np.array_equal(fa.lethal, fb.lethal)
        now = 1.0 + 2.0 * k
        plans_a, plans_b = by_region.due(now, k + 2), by_point.due(now, k + 2)
        assert [(rid, m.reason, m.waypoints) for rid, m in plans_a] == \
               [(rid, m.reason, m.waypoints) for rid, m in plans_b]
        replans += sum(m.reason != "refresh" for _, m in plans_b)
        S, U = S2, U2
    assert replans > 0  # the changes reached the plans


def test_points_written_with_their_old_sets_change_nothing():
    grid, (_, nav), S, U = _twins()
    before = {rid: (tr.cost.weight.copy(), tr.dirty) for rid, tr in nav.robots.items()}
    for tr in nav.robots.values():
        tr.dirty = False
    flat = np.arange(0, grid.shape[0] * grid.shape[1], 97)
    nav.map_changed_at(flat, S.reshape(-1)[flat], U.reshape(-1)[flat])
    nav.map_changed_at(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    for rid, tr in nav.robots.items():
        assert np.array_equal(tr.cost.weight, before[rid][0]) and not tr.dirty
