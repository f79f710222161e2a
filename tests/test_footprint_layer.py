"""A cost field that follows a shared ``FootprintLayer`` equals one that refreshes itself.

``Navigator`` computes the map's part of the cost fields once per robot radius and lets each
robot's field take the changed points (``CostField.follow``). Here two fields of one robot, with
the same overlays (its own disc and body, other robots' discs), see the same random map changes:
one by ``update`` (its own window refresh), one by ``follow``. Their lethal flags and weights must
stay identical, and ``follow`` must report every point whose flag or weight changed.
"""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.planning.costmap import CostField
from ccd_server.planning.footprint_layer import FootprintLayer
from ccd_server.planning.navigation import Navigator
from wsn_common.config import PlannerConfig
from wsn_common.regions import DirtyRegion

SHAPE = (60, 70)
RES = 0.025


def _random_change(rng, S, U):
    """A blob of new S and U in a random rectangle; the region it touched."""
    r0, c0 = int(rng.integers(0, SHAPE[0] - 5)), int(rng.integers(0, SHAPE[1] - 5))
    r1, c1 = min(SHAPE[0], r0 + int(rng.integers(2, 15))), min(SHAPE[1], c0 + int(rng.integers(2, 15)))
    S[r0:r1, c0:c1] = rng.choice([0.0, 0.3, 0.49, 0.51, 0.8, 1.0, np.nan], size=(r1 - r0, c1 - c0))
    U[r0:r1, c0:c1] = rng.uniform(0, 1, size=(r1 - r0, c1 - c0))
    return DirtyRegion(r0, r1, c0, c1)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("radius_m", [0.0, 0.05, 0.1])
def test_a_field_following_the_layer_equals_one_refreshing_itself(seed, radius_m):
    rng = np.random.default_rng(seed)
    pc = PlannerConfig()
    S = rng.choice([0.2, 0.6, 0.9], size=SHAPE)
    U = rng.uniform(0, 1, size=SHAPE)
    own = CostField(SHAPE, RES, pc, radius_m)
    follower = CostField(SHAPE, RES, pc, radius_m)
    layer = FootprintLayer(SHAPE, RES, pc, radius_m)
    for f in (own, follower):
        f.update(S, U, None)
    layer.update(S, U, None)
    for step in range(40):
        # the overlays move now and then, on both alike
        if step % 5 == 0:
            centre = (float(rng.uniform(0, SHAPE[0])), float(rng.uniform(0, SHAPE[1])))
            others = rng.uniform(0, SHAPE, size=(2, 2))
            for f in (own, follower):
                f.set_cleared_disc(centre)
                f.set_own_body(centre, radius_m + 0.03, S)
                f.set_lethal_discs(others, [0.04, 0.06])
        before_l, before_w = own.lethal.copy(), own.weight.copy()
        region = _random_change(rng, S, U)
        direct = own.update(S, U, region)
        changed = layer.update(S, U, region)
        followed = follower.follow(layer.base, layer.weight, changed, S, region)
        np.testing.assert_array_equal(follower.lethal, own.lethal)
        np.testing.assert_array_equal(follower.weight, own.weight)
        truly = np.flatnonzero((before_l != own.lethal) | (before_w != own.weight))
        assert set(truly) <= set(direct.tolist())
        assert set(truly) <= set(followed.tolist()), "follow() must report every change"


def test_the_layer_is_the_base_a_field_computes():
    rng = np.random.default_rng(7)
    pc = PlannerConfig()
    S = rng.choice([0.2, 0.6, 0.9, np.nan], size=SHAPE)
    U = rng.uniform(0, 1, size=SHAPE)
    field = CostField(SHAPE, RES, pc, 0.075)
    layer = FootprintLayer(SHAPE, RES, pc, 0.075)
    field.update(S, U, None)
    layer.update(S, U, None)
    np.testing.assert_array_equal(layer.base, field.lethal)  # no overlays: lethal is the base
    np.testing.assert_array_equal(layer.weight, field.weight)


def test_follow_needs_a_filled_field():
    pc = PlannerConfig()
    field = CostField(SHAPE, RES, pc, 0.05)
    layer = FootprintLayer(SHAPE, RES, pc, 0.05)
    with pytest.raises(Exception, match="filled"):
        field.follow(layer.base, layer.weight, np.array([1, 2]), np.zeros(SHAPE), DirtyRegion.full(SHAPE))


def test_the_navigator_keeps_one_layer_per_robot_radius():
    from wsn_common.config import config_from_dict
    from wsn_common.geometry import Grid
    from wsn_common.protocol import Goal, Pose

    cfg = config_from_dict({})
    grid = Grid.from_config(cfg.area)
    nav = Navigator(cfg, grid)
    S = np.full(grid.shape, 0.9)
    U = np.zeros(grid.shape)
    nav.map_changed(DirtyRegion.full(grid.shape), S, U)
    for rid, radius in (("a", 0.08), ("b", 0.08), ("c", 0.05)):
        nav.set_goal(rid, Goal(x=grid.width_m - 0.3, y=grid.height_m - 0.3, radius_m=radius), now=0.0)
        nav.set_pose(rid, Pose(x=0.3, y=0.3, theta=0.0, stamp=0.0), now=0.0)
    S2 = S.copy()
    S2[50:60, 50:60] = 0.0
    region = DirtyRegion(50, 60, 50, 60)
    nav.map_changed(region, S2[region.slices], U[region.slices])
    assert sorted(nav._layers) == [0.05, 0.08]
    # each robot's field is what a field of its own would be on this map, overlays and all
    for rid in ("a", "b", "c"):
        tr = nav.robots[rid]
        twin = CostField(grid.shape, grid.resolution_m, cfg.planner, tr.radius_m)
        twin.update(nav.S, nav.U, None)
        lethal = (twin.map_free == tr.cost.map_free)
        assert lethal.all() or tr.cost.body_mask.any()  # the body overlay may differ in its window only
        far = np.ones(grid.shape, dtype=bool)
        box = np.argwhere(tr.cost.body_mask)
        if len(box):
            (r0, c0), (r1, c1) = box.min(0) - 10, box.max(0) + 10
            far[max(r0, 0):r1, max(c0, 0):c1] = False
        assert np.array_equal(twin.map_free[far], tr.cost.map_free[far])
    nav.leave("c")
    nav.map_changed(region, S[region.slices], U[region.slices])
    assert sorted(nav._layers) == [0.08]
