"""What a tile worker tells its coordinator: the fixed-point sums that changed, exactly (``WSND``).

Why not the dirty rectangle: a tile's dirty rectangle is the union of the cones of the sensors
that read since the last update, so at 20 Hz it is the whole tile every time (a 500 x 500 tile
is 4 MB of int64 sums; a 1000 x 2000 one 32 MB), although most of it did not change: a
no-echo reading entering a full window adds exactly what the reading leaving it subtracts
(integer sums), so only the points in some echo band change. On the paper's layout over racks
that is ~14 % of the points per round (``benchmarks/bench_warehouse_scale.py``).

So a worker keeps the sums it last sent and sends, per channel (E, O), the points whose value
differs: their flat indices in the tile (delta-coded, zlib) and their new int64 values. Lossless:
the stitched map stays equal to a single process's bit for bit, and navigation and the viewer
read the same sets as before. The values are not compressed (their low bits are sonar noise;
zlib gains < 5 % on them).

Updates form a chain per worker: ``seq`` counts the worker's updates, ``base_seq`` names the one
a delta applies on top of, ``epoch`` (the worker's start, ns) tells a restart from stale samples
of its predecessor. A ``full`` update (the first one, and every snapshot a coordinator asks for)
replaces the whole tile: points it does not list are 0. ``UpdateChain`` decides what a
coordinator applies: deltas in chain order, held while a gap waits for a full update.

The wire format (``TileUpdate``, ``encode_tile_update``, ``decode_tile_update``) is part of
the contract: ``wsn_common.tile_updates``.

Pure: no Zenoh, no asyncio.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from wsn_common.regions import DirtyRegion
from wsn_common.tile_updates import TileUpdate


def changed_points(current: np.ndarray, sent: np.ndarray, within: DirtyRegion | None = None
                   ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Per channel, the flat indices (uint32, increasing) of the points where ``current``
    differs from ``sent`` (both (rows, cols, 2) int64 of one tile) and their values in
    ``current``; only inside ``within`` (tile-local), the whole tile when None. ``sent`` is then
    updated to ``current`` there. One compiled pass: a worker runs it over its whole tile
    every update (numpy's compare / nonzero / gather / copy passes cost ~4x as much)."""
    rows, cols = current.shape[:2]
    w = DirtyRegion.full((rows, cols)) if within is None else within
    if w.is_empty:
        return ((np.zeros(0, np.uint32), np.zeros(0, np.uint32)), (np.zeros(0, np.int64), np.zeros(0, np.int64)))
    if current.shape != sent.shape or current.dtype != np.int64 or sent.dtype != np.int64:
        raise ValueError("current and sent must be int64 arrays of the same (rows, cols, 2) shape")
    ie, ve, io, vo = _diff_kernel(np.ascontiguousarray(current), sent, w.row0, w.row1, w.col0, w.col1)
    return (ie, io), (ve, vo)


@njit(cache=True)
def _diff_kernel(cur, sent, r0, r1, c0, c1):
    """Changed points of both channels inside rows r0:r1, cols c0:c1; ``sent`` updated."""
    cols = cur.shape[1]
    n = (r1 - r0) * (c1 - c0)
    ie = np.empty(n, np.uint32)
    io = np.empty(n, np.uint32)
    ve = np.empty(n, np.int64)
    vo = np.empty(n, np.int64)
    ne = 0
    no = 0
    for r in range(r0, r1):
        for c in range(c0, c1):
            e = cur[r, c, 0]
            o = cur[r, c, 1]
            if e != sent[r, c, 0]:
                ie[ne] = r * cols + c
                ve[ne] = e
                ne += 1
                sent[r, c, 0] = e
            if o != sent[r, c, 1]:
                io[no] = r * cols + c
                vo[no] = o
                no += 1
                sent[r, c, 1] = o
    return ie[:ne].copy(), ve[:ne].copy(), io[:no].copy(), vo[:no].copy()


def nonzero_points(sums: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Per channel, the flat indices and values of a tile's non-zero sums (a full update)."""
    index, values = [], []
    for ch in (0, 1):
        flat_ch = sums[..., ch].reshape(-1)
        idx = np.flatnonzero(flat_ch).astype(np.uint32)
        index.append(idx)
        values.append(flat_ch[idx].astype(np.int64))
    return (index[0], index[1]), (values[0], values[1])


class UpdateChain:
    """Which of one tile's updates a coordinator applies, and in what order.

    A full update is taken when it is newer than what the chain holds (a later epoch, or the
    same epoch and a seq not below the chain's); a delta when it continues the chain (same
    epoch, ``base_seq`` = the chain's seq). A delta that cannot be placed yet (no chain, a gap,
    or a newer epoch) is held, at most ``max_held`` of them, and ``wants_full`` says a full
    update should be asked for; deltas already covered by a full update are dropped. ``reset``
    (the worker is gone) forgets the chain and refuses every update of its epoch or older.
    """

    def __init__(self, max_held: int = 64) -> None:
        self.max_held = int(max_held)
        self.epoch: int | None = None
        self.seq = 0
        self.floor_epoch = -1
        self.held: list[TileUpdate] = []
        self.wants_full = False
        self.dropped = 0

    def offer(self, u: TileUpdate) -> list[TileUpdate]:
        """The updates to apply now, in order (``u`` and any held ones it unblocks)."""
        if u.epoch <= self.floor_epoch:
            self.dropped += 1
            return []
        if u.full:
            if self.epoch is not None and (u.epoch < self.epoch or (u.epoch == self.epoch and u.seq < self.seq)):
                self.dropped += 1
                return []
            self.epoch, self.seq, self.wants_full = u.epoch, u.seq, False
            return [u] + self._drain()
        if self.epoch == u.epoch and u.base_seq == self.seq:
            self.seq = u.seq
            return [u] + self._drain()
        if self.epoch == u.epoch and u.seq <= self.seq:
            self.dropped += 1  # already in the full update the chain started from
            return []
        self.held.append(u)
        if len(self.held) > self.max_held:
            self.held.pop(0)
            self.dropped += 1
        self.wants_full = True
        return []

    def _drain(self) -> list[TileUpdate]:
        assert self.epoch is not None  # called once a full update started the chain
        out = []
        progressed = True
        while progressed:
            progressed = False
            for h in list(self.held):
                if h.epoch < self.epoch or (h.epoch == self.epoch and h.seq <= self.seq):
                    self.held.remove(h)  # covered by the chain, or of a predecessor
                    self.dropped += 1
                elif h.epoch == self.epoch and h.base_seq == self.seq:
                    self.held.remove(h)
                    self.seq = h.seq
                    out.append(h)
                    progressed = True
        self.wants_full = bool(self.held)
        return out

    def reset(self) -> None:
        """The worker is gone: nothing of its epoch (or older) counts any more."""
        self.floor_epoch = max([self.floor_epoch, -1 if self.epoch is None else self.epoch]
                               + [h.epoch for h in self.held])
        self.epoch, self.seq, self.held, self.wants_full = None, 0, [], False


__all__ = ["UpdateChain", "changed_points", "nonzero_points"]
