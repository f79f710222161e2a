"""sensor_nodes.routing: a node's share, the routes a CCD announcement asks for, and batching.

Plain arrays only: no transport, no node.
"""

from __future__ import annotations

import numpy as np
import pytest

from sensor_nodes.routing import (
    UNTILED,
    RouteStatus,
    TilingFollower,
    batches,
    node_id_for,
    node_share,
    routing_for,
)
from wsn_common.errors import ConfigError
from wsn_common.protocol import Keys, TileInfo, Tiling, decode_readings

KEYS = Keys("wsn")
SHAPE = (40, 80)  # raster rows, cols


def tiling(tiles: list[tuple[str, list[int]]], spec: str = "2x1", shape=SHAPE) -> Tiling:
    return Tiling(spec=spec, raster_shape=list(shape), tiles=[TileInfo(id=t, region=r) for t, r in tiles],
                  stamp=1.0)


TWO = [("r0c0", [0, 40, 0, 40]), ("r0c1", [0, 40, 40, 80])]
FOUR = [("r0c0", [0, 20, 0, 40]), ("r0c1", [0, 20, 40, 80]),
        ("r1c0", [20, 40, 0, 40]), ("r1c1", [20, 40, 40, 80])]


def random_bboxes(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 4)`` ``[row0, row1, col0, col1)`` boxes inside the raster, one in ten empty (all
    zeros, as ``ConeFootprints`` leaves a cone that covers no point)."""
    rng = np.random.default_rng(seed)
    r0 = rng.integers(0, SHAPE[0], size=n)
    c0 = rng.integers(0, SHAPE[1], size=n)
    r1 = r0 + 1 + rng.integers(0, SHAPE[0] - r0)
    c1 = c0 + 1 + rng.integers(0, SHAPE[1] - c0)
    out = np.column_stack([r0, r1, c0, c1]).astype(np.int64)
    out[rng.random(n) < 0.1] = 0
    return out


def meets_by_points(box, region) -> bool:
    """Brute force: does any raster point lie in both the box and the region?"""
    a = np.zeros(SHAPE, dtype=bool)
    b = np.zeros(SHAPE, dtype=bool)
    a[box[0]:box[1], box[2]:box[3]] = True
    b[region[0]:region[1], region[2]:region[3]] = True
    return bool((a & b).any())


# ---- the node's share ----------------------------------------------------------------------------

def test_node_shares_partition_the_sensors_in_contiguous_blocks():
    shares = [node_share(1600, 3, i) for i in range(3)]
    np.testing.assert_array_equal(np.concatenate(shares), np.arange(1600))
    assert all(s.dtype == np.int64 and np.all(np.diff(s) == 1) for s in shares)
    assert max(map(len, shares)) - min(map(len, shares)) <= 1
    np.testing.assert_array_equal(node_share(5, 1, 0), np.arange(5))
    assert node_id_for(3) == "node3"


@pytest.mark.parametrize("index", [-1, 3])
def test_a_node_index_outside_the_nodes_is_a_config_error(index):
    with pytest.raises(ConfigError, match="node index"):
        node_share(100, 3, index)


# ---- routes --------------------------------------------------------------------------------------

@pytest.mark.parametrize("tiles", [TWO, FOUR], ids=["2x1", "2x2"])
def test_every_sensor_whose_cone_meets_a_tile_is_routed_there_and_no_other(tiles):
    bbox = random_bboxes(300)
    routing = routing_for(tiling(tiles, "2x2" if len(tiles) == 4 else "2x1"), keys=KEYS,
                          node_id="node0", raster_shape=SHAPE, cone_bbox=bbox)
    assert routing.status == RouteStatus.TILED and routing.tiled
    assert [r.name for r in routing.routes] == [t for t, _ in tiles]
    assert routing.keys == [KEYS.tile_readings(t, "node0") for t, _ in tiles]
    for route, (_tid, region) in zip(routing.routes, tiles):
        want = np.array([meets_by_points(b, region) for b in bbox])
        np.testing.assert_array_equal(route.member, want)
        np.testing.assert_array_equal(route.sensors(len(bbox)), np.flatnonzero(want))
    # a sensor that sees anything reaches at least one tile; an empty cone reaches none
    reached = np.any([r.member for r in routing.routes], axis=0)
    seen = (bbox[:, 1] > bbox[:, 0]) & (bbox[:, 3] > bbox[:, 2])
    np.testing.assert_array_equal(reached, seen)
    per_sensor = np.sum([r.member for r in routing.routes], axis=0)
    assert routing.duplication == pytest.approx(per_sensor[seen].mean())


def test_a_cone_across_the_border_reaches_both_tiles():
    bbox = np.array([[0, 10, 0, 10], [0, 10, 35, 45], [5, 6, 70, 80], [3, 3, 0, 80]], dtype=np.int64)
    routing = routing_for(tiling(TWO), keys=KEYS, node_id="node0", raster_shape=SHAPE, cone_bbox=bbox)
    left, right = routing.routes
    np.testing.assert_array_equal(left.member, [True, True, False, False])
    np.testing.assert_array_equal(right.member, [False, True, True, False])
    assert routing.duplication == pytest.approx(4 / 3)


def test_route_members_are_read_only():
    routing = routing_for(tiling(TWO), keys=KEYS, node_id="node0", raster_shape=SHAPE,
                          cone_bbox=random_bboxes(10))
    with pytest.raises(ValueError):
        routing.routes[0].member[0] = True


def test_an_untiled_ccd_gets_every_sensor_on_one_key():
    calls = []
    routing = routing_for(tiling([], "1x1"), keys=KEYS, node_id="node7", raster_shape=SHAPE,
                          cone_bbox=lambda: calls.append(1) or random_bboxes(5))
    assert routing.status == RouteStatus.UNTILED and not routing.tiled
    assert routing.keys == [KEYS.readings("node7")]
    assert routing.routes[0].name == UNTILED and routing.routes[0].member is None
    np.testing.assert_array_equal(routing.routes[0].sensors(5), np.arange(5))
    assert calls == []  # no cone scan for one process


def test_another_scenarios_raster_keeps_the_untiled_key_and_says_why():
    routing = routing_for(tiling(TWO, shape=(41, 80)), keys=KEYS, node_id="node0",
                          raster_shape=SHAPE, cone_bbox=random_bboxes(5))
    assert routing.status == RouteStatus.RASTER_MISMATCH and not routing.tiled
    assert routing.keys == [KEYS.readings("node0")]
    assert "[41, 80]" in routing.reason and "[40, 80]" in routing.reason


def test_a_malformed_spec_is_a_config_error():
    with pytest.raises(ConfigError):
        routing_for(tiling(TWO, spec="two"), keys=KEYS, node_id="node0", raster_shape=SHAPE,
                    cone_bbox=random_bboxes(5))


def test_the_follower_ignores_repeats_and_scans_the_cones_once():
    scans = []

    def bbox():
        scans.append(1)
        return random_bboxes(20)

    f = TilingFollower(KEYS, "node0", SHAPE, bbox)
    assert f.routing.status == RouteStatus.UNTILED and f.routing.keys == [KEYS.readings("node0")]
    first = f.follow(tiling(TWO))
    assert first is not None and first.tiled and f.routing is first
    again = tiling(TWO).model_copy(update={"stamp": 99.0})
    assert f.follow(again) is None and f.routing is first  # the CCD repeats its announcement
    assert f.follow(tiling(FOUR, "2x2")).tiled
    assert f.follow(tiling([], "1x1")).status == RouteStatus.UNTILED
    assert f.follow(tiling(TWO)).tiled
    assert scans == [1]


# ---- batches -------------------------------------------------------------------------------------

def round_of(sent: np.ndarray, base_id: int = 100):
    ids = base_id + sent.astype(np.int64)
    seqs = np.arange(sent.size, dtype=np.int64)
    stamps = np.full(sent.size, 12.5)
    ranges = np.linspace(0.1, 1.0, sent.size)
    return ids, seqs, stamps, ranges


def decoded(batch_list):
    return np.concatenate([decode_readings(b.payload) for b in batch_list]) if batch_list else []


@pytest.mark.parametrize("batch_size,sizes", [(3, [3, 3, 3, 1]), (10, [10]), (100, [10]), (1, [1] * 10)])
def test_untiled_batches_respect_batch_size_and_keep_every_reading_in_order(batch_size, sizes):
    routing = routing_for(tiling([], "1x1"), keys=KEYS, node_id="node0", raster_shape=SHAPE,
                          cone_bbox=random_bboxes(20))
    sent = np.array([0, 2, 3, 5, 8, 9, 11, 12, 17, 19])
    ids, seqs, stamps, ranges = round_of(sent)
    out = list(batches(routing, ids, seqs, stamps, ranges, sent, batch_size))
    assert [b.n_readings for b in out] == sizes
    assert {b.key for b in out} == {KEYS.readings("node0")} and {b.route for b in out} == {UNTILED}
    recs = decoded(out)
    np.testing.assert_array_equal(recs["sensor_id"], ids)
    np.testing.assert_array_equal(recs["seq"], seqs)
    np.testing.assert_allclose(recs["range_m"], ranges, rtol=1e-6)


def test_tiled_batches_carry_each_sensor_to_each_of_its_tiles():
    bbox = random_bboxes(40, seed=3)
    routing = routing_for(tiling(FOUR, "2x2"), keys=KEYS, node_id="node0", raster_shape=SHAPE, cone_bbox=bbox)
    sent = np.flatnonzero(np.random.default_rng(1).random(40) < 0.7)
    ids, seqs, stamps, ranges = round_of(sent)
    out = list(batches(routing, ids, seqs, stamps, ranges, sent, 4))
    assert all(b.n_readings <= 4 for b in out)
    for route in routing.routes:
        mine = [b for b in out if b.route == route.name]
        assert all(b.key == route.key for b in mine)
        got = decoded(mine)
        want = ids[route.member[sent]]
        np.testing.assert_array_equal(got["sensor_id"] if len(got) else [], want)


def test_an_empty_round_makes_no_batch_and_batch_size_must_be_positive():
    routing = routing_for(tiling([], "1x1"), keys=KEYS, node_id="node0", raster_shape=SHAPE,
                          cone_bbox=random_bboxes(5))
    empty = np.zeros(0, dtype=np.int64)
    assert list(batches(routing, *round_of(empty), empty, 8)) == []
    with pytest.raises(ConfigError, match="batch_size"):
        list(batches(routing, *round_of(empty), empty, 0))


def test_the_nodes_seeing_a_box_host_a_sensor_within_reach_of_it():
    from pathlib import Path

    from sensor_nodes.routing import nodes_seeing_box
    from wsn_common.config import load_config
    from wsn_common.geometry import scenario_sensors

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "paper_static.toml")
    lo, hi = np.array([1.0, 1.0]), np.array([1.2, 1.2])
    some = nodes_seeing_box(cfg, lo, hi, 16)
    assert 0 < len(some) < 16  # a small box: a few nodes' sensors see it, not all
    sensors = scenario_sensors(cfg)
    reach = cfg.sensor_model.max_range_m + cfg.sensor_model.delta_r_m
    gap = np.hypot(np.maximum(0, np.maximum(lo[0] - sensors.x_m, sensors.x_m - hi[0])),
                   np.maximum(0, np.maximum(lo[1] - sensors.y_m, sensors.y_m - hi[1])))
    for node in some:
        share = node_share(len(sensors), 16, int(node.removeprefix("node")))
        assert (gap[share] <= reach).any(), node
    assert nodes_seeing_box(cfg, lo, hi, 1) == ["node0"]
    assert nodes_seeing_box(cfg, [20.0, 20.0], [20.2, 20.2], 4) == []  # off the floor: no cone reaches it
