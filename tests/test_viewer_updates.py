"""ccd/map/updates that scale: changed blocks only, quantised, chained by version; a viewer that
combines the snapshot with them holds exactly the sender's 8-bit raster. And the NPZ's
OccupancyGrid export."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from ccd_server.service.map_feed import map_update, quantise_safe
from ccd_server.viewer.state import ViewerState
from wsn_common.geometry import Grid
from wsn_common.protocol import Keys, MapUpdate
from wsn_common.regions import DirtyRegion

K = Keys()


class FakeGrid:
    def __init__(self, shape, res=0.025):
        self.shape, self.resolution_m = shape, res


def snapshot(S: np.ndarray, version: int) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, S=S, resolution_m=np.asarray(0.025), map_version=np.asarray(version))
    return buf.getvalue()


def test_only_changed_blocks_are_sent_and_the_viewer_matches_exactly():
    rng = np.random.default_rng(3)
    shape = (300, 250)
    grid = FakeGrid(shape)
    S = rng.random(shape)
    sent = quantise_safe(S)
    viewer = ViewerState()
    viewer.apply_snapshot(snapshot(S, 10))
    base, version = 10, 10
    sizes = []
    for step in range(30):
        r0, c0 = rng.integers(0, 280), rng.integers(0, 230)
        r1, c1 = r0 + rng.integers(1, 20), c0 + rng.integers(1, 20)
        S[r0:r1, c0:c1] = rng.random((r1 - r0, c1 - c0))
        # a wide dirty region whose far part changed by less than one level
        region = DirtyRegion(max(0, r0 - 40), min(300, r1 + 40), max(0, c0 - 40), min(250, c1 + 40))
        version += 3
        msg = map_update(version, base, region, grid, S[region.slices], sent, block_points=16)
        assert msg.base_version == base and msg.map_version == version
        for rect, levels in msg.patches():
            assert rect[0] % 16 == 0 and rect[2] % 16 == 0  # aligned blocks
            a, b, c, d = rect
            assert a < r1 + 16 and b > r0 - 16 and c < c1 + 16 * 20 and d > c0 - 16 * 20
        covered = sum((r[1] - r[0]) * (r[3] - r[2]) for r in msg.rects)
        sizes.append(covered / region.size)
        wire = MapUpdate.from_bytes(msg.to_bytes())
        assert viewer.on_message(K.ccd_map_updates, wire.to_bytes(), 0.0) == {"map"}
        base = msg.map_version
    np.testing.assert_array_equal(sent, quantise_safe(S))
    # the viewer holds the sender's 8-bit raster (the snapshot's float values where nothing changed)
    np.testing.assert_array_equal(quantise_safe(viewer.layers["S"].astype(np.float64)), quantise_safe(S))
    assert viewer.map_version == version and not viewer.needs_snapshot
    assert np.median(sizes) < 0.5  # far less than the dirty rectangle


def test_no_level_change_sends_only_the_version():
    S = np.full((64, 64), 0.5)
    sent = quantise_safe(S)
    S2 = S + 1e-4  # below one 8-bit level
    msg = map_update(2, 1, DirtyRegion.full((64, 64)), FakeGrid((64, 64)), S2, sent)
    assert msg.rects == [] and msg.region == [0, 0, 0, 0] and msg.patches() == []
    assert len(msg.to_bytes()) < 200
    viewer = ViewerState()
    viewer.apply_snapshot(snapshot(S, 1))
    assert viewer.on_message(K.ccd_map_updates, msg.to_bytes(), 0.0) == {"map"}
    assert viewer.map_version == 2 and viewer.layers["S"][0, 0] == np.float32(0.5)


def test_a_small_change_in_a_2000_raster_is_small_on_the_wire():
    shape = (2000, 2000)
    S = np.zeros(shape)
    sent = quantise_safe(S)
    S[1000:1010, 50:60] = 1.0
    S[10:12, 1900:1990] = 0.7
    region = DirtyRegion(10, 1010, 50, 1990)  # their bounding rectangle: ~2 M points
    msg = map_update(5, 4, region, FakeGrid(shape), S[region.slices], sent, block_points=32)
    assert len(msg.to_bytes()) < 4000  # the old message was the whole rectangle: ~2.6 MB of base64
    assert sum((r[1] - r[0]) * (r[3] - r[2]) for r in msg.rects) <= 5 * 32 * 32


def test_uncompressed_form_and_bad_levels():
    lv = np.arange(6, dtype=np.uint8).reshape(2, 3)
    m = MapUpdate.of_patches(map_version=2, base_version=1, shape=[4, 4], resolution_m=0.1,
                             patches=[([1, 3, 0, 3], lv)], stamp=0.0, compress=False)
    assert m.encoding == "u8" and m.region == [1, 3, 0, 3]
    np.testing.assert_array_equal(m.patches()[0][1], lv)
    from wsn_common.errors import ConfigError, MessageError
    with pytest.raises(ConfigError):  # levels that do not fit their rect
        MapUpdate.of_patches(map_version=2, base_version=1, shape=[4, 4], resolution_m=0.1,
                             patches=[([0, 1, 0, 3], lv)], stamp=0.0)
    short = m.model_copy(update={"rects": [[0, 4, 0, 4]]})
    with pytest.raises(MessageError):
        short.patches()


def test_npz_occupancy_grid_export():
    from ccd_server.mapping.map_core import MapCore, map_arrays
    from wsn_common.config import config_from_dict

    cfg = config_from_dict({"area": {"width_m": 1.0, "height_m": 0.5, "cell_m": 0.25, "resolution_m": 0.025}})
    core = MapCore(cfg)
    arrays = map_arrays(cfg, core.grid, core.map, core.logodds, np.zeros(core.grid.shape))
    occ = arrays["occupancy_grid"]
    assert occ.dtype == np.int8 and occ.shape == Grid.from_config(cfg.area).shape
    assert np.all(occ == -1)  # nothing seen yet: every point unknown
    assert str(arrays["frame_id"]) == "map" and list(arrays["origin_m"]) == [0, 0, 0]
    n = len(core.sensors) // 4
    for k in range(5):  # a quarter of the sensors sees no echo: the rest of the area stays unknown
        core.map.apply(np.arange(n), np.full(n, np.nan), np.full(n, time.time() + 0.01 * k))
    arrays = map_arrays(cfg, core.grid, core.map, core.logodds, np.zeros(core.grid.shape))
    occ = arrays["occupancy_grid"]
    expect = np.rint(100 * arrays["U"]).astype(np.int8)
    expect[arrays["I"] >= cfg.ccd.occupancy_unknown_i] = -1
    np.testing.assert_array_equal(occ, expect[::-1])  # row 0 = the bottom of the area
    assert (occ == -1).any() and (occ >= 0).any() and occ.max() <= 100
