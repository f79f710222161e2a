"""The tile workers' update encoding (``tile_update``): exact deltas on bytes, and their chain."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from ccd_server.mapping.stitched_map import StitchedMap
from ccd_server.mapping.tile_update import UpdateChain, changed_points, nonzero_points
from wsn_common.tile_updates import TILE_UPDATE_HEADER_SIZE, TileUpdate, decode_tile_update, encode_tile_update
from wsn_common.config import AggregationConfig
from wsn_common.errors import MessageError
from wsn_common.protocol import PROTOCOL_VERSION
from wsn_common.regions import DirtyRegion

REGION = DirtyRegion(10, 14, 20, 25)  # a 4 x 5 tile at rows 10.., cols 20.. of the raster
SCALE = 2.0**50


def update(seq=1, base=0, full=False, epoch=7, e=((), ()), o=((), ())) -> TileUpdate:
    return TileUpdate(epoch, seq, base, SCALE, REGION, full,
                      (np.asarray(e[0], np.uint32), np.asarray(o[0], np.uint32)),
                      (np.asarray(e[1], np.int64), np.asarray(o[1], np.int64)))


def test_the_wire_layout_byte_by_byte():
    u = update(seq=3, base=2, e=([1, 4], [11, -5]), o=([0], [2**62]))
    b = encode_tile_update(u)
    head = struct.pack("<4sBBHQQQdIIII", b"WSND", PROTOCOL_VERSION, 0, 0, 7, 3, 2, SCALE, 10, 14, 20, 25)
    assert b[:TILE_UPDATE_HEADER_SIZE] == head
    pos = TILE_UPDATE_HEADER_SIZE
    count, n_idx = struct.unpack_from("<II", b, pos)
    assert count == 2
    assert zlib.decompress(b[pos + 8:pos + 8 + n_idx]) == np.array([1, 3], "<u4").tobytes()  # deltas
    pos += 8 + n_idx
    assert b[pos:pos + 16] == np.array([11, -5], "<i8").tobytes()
    pos += 16
    count, n_idx = struct.unpack_from("<II", b, pos)
    assert count == 1 and zlib.decompress(b[pos + 8:pos + 8 + n_idx]) == np.array([0], "<u4").tobytes()
    assert b[pos + 8 + n_idx:] == np.array([2**62], "<i8").tobytes()
    back = decode_tile_update(b)
    assert (back.epoch, back.seq, back.base_seq, back.scale, back.region, back.full) == (7, 3, 2, SCALE, REGION, False)
    assert back.index[0].tolist() == [1, 4] and back.values[0].tolist() == [11, -5]
    assert back.index[1].tolist() == [0] and back.values[1].tolist() == [2**62]
    assert back.changed_region() == DirtyRegion(10, 11, 20, 25)  # points 0, 1, 4: row 0, cols 0..4
    assert decode_tile_update(encode_tile_update(update(full=True))).full


def test_changed_points_lists_exactly_what_differs_and_remembers_it():
    rng = np.random.default_rng(1)
    cur = rng.integers(0, 2**60, size=(4, 5, 2), dtype=np.int64)
    sent = cur.copy()
    cur[1, 2, 1] += 1
    cur[3, 4, 0] -= 9
    cur[0, 0, 1] = 0
    index, values = changed_points(cur, sent, DirtyRegion(0, 4, 1, 5))  # col 0 outside: not listed
    assert index[0].tolist() == [19] and values[0].tolist() == [cur[3, 4, 0]]
    assert index[1].tolist() == [7] and values[1].tolist() == [cur[1, 2, 1]]
    assert sent[1, 2, 1] == cur[1, 2, 1] and sent[0, 0, 1] != 0  # remembered inside only
    index, _ = changed_points(cur, sent)
    assert index[0].size == 0 and index[1].tolist() == [0]
    assert np.array_equal(sent, cur)


def test_a_chain_of_deltas_rebuilds_the_workers_sums_bit_for_bit():
    """A worker's sums changing at random points; the coordinator's stitched tile, fed the
    deltas (and a snapshot in the middle), always equals them, and a delta is small."""
    rng = np.random.default_rng(2)
    shape = (REGION.row1 - REGION.row0, REGION.col1 - REGION.col0, 2)
    worker = np.zeros(shape, np.int64)
    sent = np.zeros(shape, np.int64)
    stitched = StitchedMap((20, 30), AggregationConfig())
    chain = UpdateChain()
    seq = 0
    for k in range(40):
        mask = rng.random(shape) < 0.1
        worker[mask] = rng.integers(0, 2**61, size=int(mask.sum()))
        seq += 1
        index, values = changed_points(worker, sent)
        payload = encode_tile_update(TileUpdate(5, seq, seq - 1, SCALE, REGION, seq == 1, index, values))
        assert len(payload) < TILE_UPDATE_HEADER_SIZE + 16 + 8 * (index[0].size + index[1].size) + 64
        for u in chain.offer(decode_tile_update(payload)):
            stitched.apply(u)
        if k == 20:  # a snapshot of what was sent (as the worker answers a query)
            idx, val = nonzero_points(sent)
            for u in chain.offer(decode_tile_update(encode_tile_update(
                    TileUpdate(5, seq, seq, SCALE, REGION, True, idx, val)))):
                stitched.apply(u)
        assert np.array_equal(stitched.sums(REGION), worker)
        assert not stitched.sums().any(axis=2)[:REGION.row0].any()  # nothing outside the tile


def test_the_chain_holds_a_gap_until_a_full_update_and_refuses_a_dead_epoch():
    chain = UpdateChain()
    d2, d3 = update(seq=2, base=1, e=([0], [1])), update(seq=3, base=2, e=([0], [2]))
    assert chain.offer(d2) == [] and chain.wants_full  # no chain yet: held
    assert chain.offer(d3) == []
    full1 = update(seq=1, base=1, full=True)
    assert [u.seq for u in chain.offer(full1)] == [1, 2, 3] and not chain.wants_full
    assert chain.offer(update(seq=3, base=2)) == []  # old news
    assert chain.offer(update(seq=5, base=4)) == [] and chain.wants_full  # seq 4 went missing
    assert [u.seq for u in chain.offer(update(seq=4, base=4, full=True))] == [4, 5]
    assert chain.offer(update(seq=2, base=2, full=True)) == []  # a snapshot older than the chain
    chain.reset()  # the worker died
    assert chain.offer(update(seq=6, base=5)) == [] and chain.offer(update(seq=9, full=True)) == []
    assert not chain.wants_full
    restarted = update(seq=1, base=0, full=True, epoch=8)
    assert chain.offer(restarted) == [restarted]


@pytest.mark.parametrize("damage", ["short", "magic", "trailing", "truncated", "order", "outside", "bomb", "flags"])
def test_malformed_updates_raise_message_errors(damage):
    good = encode_tile_update(update(e=([1, 4], [11, -5]), o=([0], [3])))
    head = TILE_UPDATE_HEADER_SIZE

    def channel(indices: list[int], values: list[int], count: int | None = None) -> bytes:
        packed = zlib.compress(np.asarray(indices, "<u4").tobytes())
        return struct.pack("<II", len(values) if count is None else count, len(packed)) + packed + \
            np.asarray(values, "<i8").tobytes()
    empty = channel([], [])
    bomb = zlib.compress(bytes(4 * 10**6))  # 4 MB of zeros for a count of 1
    bad = {
        "short": good[:head - 1],
        "magic": b"XXXX" + good[4:],
        "trailing": good + b"\0",
        "truncated": good[:-3],
        "order": good[:head] + channel([3, 0], [1, 2]) + empty,   # deltas 3, 0: a repeat
        "outside": good[:head] + channel([20], [1]) + empty,      # the tile has 20 points
        "bomb": good[:head] + struct.pack("<II", 1, len(bomb)) + bomb + bytes(8) + empty,
        "flags": good[:5] + b"\x02" + good[6:],
    }[damage]
    with pytest.raises(MessageError):
        decode_tile_update(bad)


def test_random_bytes_only_ever_raise_message_errors():
    rng = np.random.default_rng(3)
    good = encode_tile_update(update(e=([1, 4], [11, -5]), o=([0], [3])))
    for _ in range(500):
        b = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        try:
            decode_tile_update(bytes(b))
        except MessageError:
            pass
