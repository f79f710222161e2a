"""The tiled coordinator's ``ccd/map/updates`` from the changed points only (``map_update_at``)
is the message ``map_update`` gives over the whole raster."""

from __future__ import annotations

import numpy as np

from ccd_server.mapping.stitched_map import StitchedMap
from ccd_server.mapping.tile_update import changed_points
from wsn_common.tile_updates import TileUpdate
from ccd_server.service.map_feed import map_update, map_update_at, quantise_safe
from wsn_common.config import AggregationConfig
from wsn_common.regions import DirtyRegion


class FakeGrid:
    def __init__(self, shape):
        self.shape = shape
        self.resolution_m = 0.025


def test_point_updates_equal_whole_raster_updates_and_track_every_change():
    rng = np.random.default_rng(4)
    shape, region = (96, 80), DirtyRegion(16, 96, 8, 72)  # the tile does not start on a block edge
    grid = FakeGrid(shape)
    worker = np.zeros((region.row1 - region.row0, region.col1 - region.col0, 2), np.int64)
    sent_sums = np.zeros_like(worker)
    stitched = StitchedMap(shape, AggregationConfig())
    scale = 2.0**40
    ref_levels = quantise_safe(stitched.sets().S)
    point_levels = ref_levels.copy()
    assert stitched.take_changed_points() is None  # a new map: everything is new
    for k in range(12):
        mask = rng.random(worker.shape) < (0.5 if k == 0 else 0.03)
        worker[mask] = rng.integers(0, 2**42, size=int(mask.sum()))
        index, values = changed_points(worker, sent_sums)
        stitched.apply(TileUpdate(1, k + 1, k, scale, region, False, index, values))
        flat = stitched.take_changed_points()
        rows_cols = [np.divmod(i.astype(np.int64), region.col1 - region.col0) for i in index]
        want_flat = np.unique(np.concatenate(
            [(r + region.row0) * shape[1] + c + region.col0 for r, c in rows_cols]))
        assert np.array_equal(flat, want_flat)
        np.testing.assert_array_equal(stitched.safe_at(flat), stitched.sets().S.reshape(-1)[flat])
        ref = map_update(k + 1, k, DirtyRegion.full(shape), grid, stitched.sets().S, ref_levels, block_points=16)
        got = map_update_at(k + 1, k, flat, grid, stitched.safe_at(flat), point_levels, block_points=16)
        assert got.rects == ref.rects and got.region == ref.region and got.safe_u8_b64 == ref.safe_u8_b64
        assert np.array_equal(point_levels, ref_levels)
        assert k == 0 or ref.rects  # the test exercises changed blocks
    stitched.clear(region)
    assert stitched.take_changed_points() is None  # a clear: the whole region again


def test_each_reader_takes_its_own_changes():
    """The viewers' updates and the navigation each see every change once: one taking its
    changes does not take the other's."""
    shape, region = (40, 30), DirtyRegion(10, 40, 0, 30)
    stitched = StitchedMap(shape, AggregationConfig())
    scale = 2.0**40
    full_index = (np.arange(4, dtype=np.uint32), np.zeros(0, np.uint32))
    full_values = (np.full(4, 2**30, np.int64), np.zeros(0, np.int64))
    stitched.apply(TileUpdate(1, 1, 0, scale, region, True, full_index, full_values))
    assert stitched.take_changed_points("updates") is None  # a full update: everything
    first = (np.array([5, 31], np.uint32), np.array([31], np.uint32))
    stitched.apply(TileUpdate(1, 2, 1, scale, region, False, first, (np.array([1, 2], np.int64), np.array([3], np.int64))))
    assert stitched.take_changed_points("updates").tolist() == [305, 331]
    second = (np.array([7], np.uint32), np.zeros(0, np.uint32))
    stitched.apply(TileUpdate(1, 3, 2, scale, region, False, second, (np.array([9], np.int64), np.zeros(0, np.int64))))
    assert stitched.take_changed_points("navigation") is None  # it has not asked since the full update
    third = (np.zeros(0, np.uint32), np.array([2], np.uint32))
    stitched.apply(TileUpdate(1, 4, 3, scale, region, False, third, (np.zeros(0, np.int64), np.array([4], np.int64))))
    assert stitched.take_changed_points("updates").tolist() == [302, 307]
    assert stitched.take_changed_points("navigation").tolist() == [302]
    assert stitched.take_changed_points("navigation").tolist() == []
    sets = stitched.sets_at(np.array([302, 307]))
    whole = stitched.sets()
    for name in ("S", "U", "E", "O"):
        np.testing.assert_array_equal(getattr(sets, name), getattr(whole, name).reshape(-1)[[302, 307]])
