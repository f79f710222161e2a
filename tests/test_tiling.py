"""Tiles: layout, routing, windowed cone tables, and tile maps stitched == one map, bit for bit."""

import numpy as np
import pytest

from ccd_server.mapping.cones import ConeTable
from wsn_common.cone_footprints import ConeFootprints
from wsn_common.config import AggregationConfig, AreaConfig, SensorLayoutConfig, SensorModelConfig
from wsn_common.errors import ConfigError, MessageError
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, build_sensor_array
from wsn_common.regions import DirtyRegion
from ccd_server.mapping.stitched_map import StitchedMap
from ccd_server.mapping.tile_update import changed_points, nonzero_points
from wsn_common.tile_updates import TileUpdate
from wsn_common.tiling import TileLayout, TileRouting, parse_tiles

MODEL = SensorModelConfig()
GRID = Grid.from_config(AreaConfig(width_m=1.5, height_m=1.0))  # 6 x 4 cells, 40 x 60 points
SENSORS = build_sensor_array(GRID, SensorLayoutConfig(), MODEL)
FULL = ConeTable.build(GRID, SENSORS, MODEL)
UNIONS = [("dombi", 1.0), ("dombi", 2.5), ("algebraic_sum", 1.0), ("max", 1.0)]


def test_parse_tiles():
    assert parse_tiles("2x1") == (2, 1)
    assert parse_tiles(" 3x2 ") == (3, 2)
    for bad in ("2", "0x1", "2x", "axb", "2x1x1", "100x100"):
        with pytest.raises(ConfigError):
            parse_tiles(bad)


def test_layout_cuts_whole_cells_and_covers_the_raster_once():
    lay = TileLayout.of(GRID, "4x3")
    cover = np.zeros(GRID.shape, dtype=int)
    k = GRID.points_per_cell
    for t in lay.tiles:
        cover[t.region.slices] += 1
        assert all(v % k == 0 for v in t.region.as_list())
    assert (cover == 1).all()
    assert lay.ids[0] == "r0c0" and lay.ids[-1] == "r2c3"
    assert lay.tile("r1c2").region.row0 > 0
    with pytest.raises(ConfigError):
        lay.tile("r9c9")
    with pytest.raises(ConfigError):
        TileLayout.of(GRID, "7x1")  # only 6 cell columns


def test_footprints_match_the_full_table():
    fp = ConeFootprints.of(GRID, SENSORS, MODEL)
    np.testing.assert_array_equal(fp.bbox, FULL.bbox)
    assert fp.max_cover == int(np.bincount(FULL.points).max())


def test_windowed_table_is_the_full_table_restricted():
    win = DirtyRegion(10, 33, 17, 41)
    sub = ConeTable.build(GRID, SENSORS, MODEL, win)
    assert sub.shape == (23, 24)
    rows, cols = GRID.shape
    for s in range(len(SENSORS)):
        fs = FULL.sensor_slice(s)
        r, c = np.divmod(FULL.points[fs], cols)
        inside = (r >= 10) & (r < 33) & (c >= 17) & (c < 41)
        want = {(int(a - 10) * 24 + int(b - 17)): (x, w) for a, b, x, w, keep in
                zip(r, c, FULL.rho[fs], FULL.weight[fs], inside) if keep}
        ss = sub.sensor_slice(s)
        got = {int(p): (x, w) for p, x, w in zip(sub.points[ss], sub.rho[ss], sub.weight[ss])}
        assert got == want  # same points, bit-identical distances and weights
        assert np.all(np.diff(sub.rho[ss]) >= 0)
    with pytest.raises(ConfigError):
        ConeTable.build(GRID, SENSORS, MODEL, DirtyRegion(0, 50, 0, 10))


def test_routing_reaches_every_tile_a_cone_touches():
    lay = TileLayout.of(GRID, "3x2")
    route = TileRouting(lay, ConeFootprints.of(GRID, SENSORS, MODEL).bbox)
    for k, t in enumerate(lay.tiles):
        sub = ConeTable.build(GRID, SENSORS, MODEL, t.region)
        sees = np.diff(sub.offsets) > 0
        assert not np.any(sees & ~route.member[:, k])  # nobody who sees the tile is left out
    assert route.duplication > 1.0  # cones do cross the borders here
    assert set(route.sensors_of(0)) <= set(range(len(SENSORS)))


def _stream(rng, n, t0=0.0):
    base = rng.uniform(0.03, 0.33, len(SENSORS))
    base[rng.random(len(SENSORS)) < 0.3] = np.nan
    idx = rng.integers(0, len(SENSORS), n)
    r = base[idx] + rng.normal(0.0, 0.01, n)
    jump = rng.random(n) < 0.05
    r[jump] = rng.uniform(0.03, 0.33, jump.sum())
    return idx, r, t0 + np.arange(n) / 400.0


@pytest.mark.parametrize("union,lam", UNIONS)
@pytest.mark.parametrize("spec", ["2x1", "3x2"])
def test_stitched_tiles_equal_one_map_bit_for_bit(union, lam, spec):
    agg = AggregationConfig(union=union, dombi_lambda=lam, window_readings=5, window_s=0.5,
                            drop_on_jump_m=0.08)
    one = FuzzyMap(GRID, SENSORS, MODEL, agg, cones=FULL)
    lay = TileLayout.of(GRID, spec)
    fp = ConeFootprints.of(GRID, SENSORS, MODEL)
    route = TileRouting(lay, fp.bbox)
    tiles = [FuzzyMap(GRID, SENSORS, MODEL, agg, window=t.region, max_cover=fp.max_cover)
             for t in lay.tiles]
    assert all(m.scale == one.scale for m in tiles)
    rng = np.random.default_rng(3)
    stitched = StitchedMap(GRID.shape, agg)

    sent = [np.zeros(m.sums().shape, dtype=np.int64) for m in tiles]  # what each worker last sent
    seq = [0] * len(tiles)

    def send(k, dirty):  # only the changed points cross to the coordinator, as the workers send them
        if not dirty.is_empty:
            index, values = changed_points(tiles[k].sums(), sent[k], dirty)
            seq[k] += 1
            stitched.apply(TileUpdate(1, seq[k], seq[k] - 1, tiles[k].scale, lay.tiles[k].region, False,
                                      index, values))

    for step in range(6):
        idx, r, t = _stream(rng, 700, t0=step * 0.4)
        one.apply(idx, r, t)
        for k, m in enumerate(tiles):
            mine = route.member[idx, k]
            send(k, m.apply(idx[mine], r[mine], t[mine]))
        if step == 3:
            gone = np.arange(0, len(SENSORS), 7)
            one.forget(gone)
            for k, m in enumerate(tiles):
                send(k, m.forget(gone[route.member[gone, k]]))
        now = step * 0.4 + 1.5
        one.expire(now)
        for k, m in enumerate(tiles):
            send(k, m.expire(now))
    np.testing.assert_array_equal(stitched.sums(), one.sums())
    a, b = stitched.sets(), one.sets()
    for name in "EOAISU":
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_stitched_map_refuses_mismatched_tiles_and_clears():
    agg = AggregationConfig()
    m = StitchedMap((4, 6), agg)

    def full(region, scale):
        index, values = nonzero_points(np.ones((region.row1 - region.row0, region.col1 - region.col0, 2),
                                               dtype=np.int64))
        return TileUpdate(1, 1, 0, scale, region, True, index, values)

    m.apply(full(DirtyRegion(0, 2, 0, 3), 2.0))
    assert (m.sums(DirtyRegion(0, 2, 0, 3)) == 1).all() and not m.sums(DirtyRegion(2, 4, 0, 6)).any()
    with pytest.raises(MessageError):
        m.apply(full(DirtyRegion(0, 2, 0, 3), 4.0))
    with pytest.raises(MessageError):
        m.apply(full(DirtyRegion(3, 5, 0, 3), 2.0))
    m.clear(DirtyRegion(0, 4, 0, 6))
    assert not m.sums().any()
    assert (m.sets().I == 1.0).all()
