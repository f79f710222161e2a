"""The tile update wire format (``WSND``): what a tile worker tells its coordinator.

A worker of a tiled CCD sends the points of its tile whose fixed-point sums changed since its
previous update, exactly (``docs/PROTOCOL.md`` §9). Part of the wire contract, so it lives
here with the other codecs; what changed and which updates a coordinator applies is the CCD's
own logic (``ccd_server.mapping.tile_update``).

Wire format (little endian)::

    header  4s magic "WSND", B protocol version, B flags (1 = full), H 0,
            Q epoch, Q seq, Q base_seq, d scale, I row0, I row1, I col0, I col1 (global raster)
    then for E and then O:
            I count, I index_bytes, index_bytes of zlib(uint32 index deltas), count * int64 values

Pure: no Zenoh, no asyncio.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

from wsn_common.errors import MessageError
from wsn_common.protocol import PROTOCOL_VERSION
from wsn_common.regions import DirtyRegion

TILE_UPDATE_MAGIC = b"WSND"
FLAG_FULL = 1
_HEADER = struct.Struct("<4sBBHQQQdIIII")
_CHANNEL = struct.Struct("<II")
TILE_UPDATE_HEADER_SIZE = _HEADER.size
_INDEX_ZLIB_LEVEL = 1  # the indices shrink ~20x already at level 1; higher costs time for little


@dataclass(frozen=True)
class TileUpdate:
    """One worker update. ``index[c]`` are flat (row-major) positions inside ``region`` of the
    points whose channel ``c`` (0 = E, 1 = O) changed, increasing uint32; ``values[c]`` their new
    int64 sums. ``full``: the tile's whole content (unlisted points are 0)."""

    epoch: int
    seq: int
    base_seq: int
    scale: float
    region: DirtyRegion
    full: bool
    index: tuple[np.ndarray, np.ndarray]
    values: tuple[np.ndarray, np.ndarray]

    @property
    def n_changed(self) -> int:
        """Channel values carried (E and O counted separately)."""
        return int(self.index[0].size + self.index[1].size)

    def changed_region(self) -> DirtyRegion:
        """The global bounding rectangle of the listed points (the whole region if ``full``)."""
        if self.full:
            return self.region
        idx = np.concatenate(self.index)
        if idx.size == 0:
            return DirtyRegion.none()
        width = self.region.col1 - self.region.col0
        rows, cols = np.divmod(idx.astype(np.int64), width)
        return DirtyRegion(self.region.row0 + int(rows.min()), self.region.row0 + int(rows.max()) + 1,
                           self.region.col0 + int(cols.min()), self.region.col0 + int(cols.max()) + 1)


def encode_tile_update(u: TileUpdate) -> bytes:
    r = u.region
    n_points = (r.row1 - r.row0) * (r.col1 - r.col0)
    parts = [_HEADER.pack(TILE_UPDATE_MAGIC, PROTOCOL_VERSION, FLAG_FULL if u.full else 0, 0, int(u.epoch),
                          int(u.seq), int(u.base_seq), float(u.scale), r.row0, r.row1, r.col0, r.col1)]
    for ch in (0, 1):
        idx = np.asarray(u.index[ch], dtype=np.int64)
        val = np.ascontiguousarray(u.values[ch], dtype="<i8")
        if idx.shape != val.shape or (idx.size and (idx.min() < 0 or idx.max() >= n_points
                                                    or np.any(np.diff(idx) <= 0))):
            raise ValueError("tile update: indices must be increasing positions inside the region, "
                             "one value each")
        deltas = np.diff(idx, prepend=0).astype("<u4")
        packed = zlib.compress(deltas.tobytes(), _INDEX_ZLIB_LEVEL)
        parts += [_CHANNEL.pack(idx.size, len(packed)), packed, val.tobytes()]
    return b"".join(parts)


def decode_tile_update(payload: bytes | bytearray | memoryview) -> TileUpdate:
    """The update a payload carries; ``MessageError`` for anything malformed."""
    buf = memoryview(payload)
    if len(buf) < TILE_UPDATE_HEADER_SIZE:
        raise MessageError(f"tile update of {len(buf)} bytes is shorter than its header")
    (magic, version, flags, _r, epoch, seq, base_seq, scale,
     r0, r1, c0, c1) = _HEADER.unpack_from(buf, 0)
    if magic != TILE_UPDATE_MAGIC or version != PROTOCOL_VERSION:
        raise MessageError("tile update has a wrong magic or version")
    if r1 <= r0 or c1 <= c0 or not (scale > 0 and np.isfinite(scale)) or flags & ~FLAG_FULL:
        raise MessageError("tile update header is inconsistent")
    n_points = (r1 - r0) * (c1 - c0)
    pos = TILE_UPDATE_HEADER_SIZE
    index, values = [], []
    for _ch in (0, 1):
        if len(buf) < pos + _CHANNEL.size:
            raise MessageError("tile update is truncated")
        count, n_index = _CHANNEL.unpack_from(buf, pos)
        pos += _CHANNEL.size
        if count > n_points or len(buf) < pos + n_index + 8 * count:
            raise MessageError("tile update is truncated or lists more points than its region has")
        inflater = zlib.decompressobj()
        try:
            raw = inflater.decompress(bytes(buf[pos:pos + n_index]), 4 * count)
        except zlib.error as err:
            raise MessageError(f"tile update indices do not inflate: {err}") from None
        if len(raw) != 4 * count or not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
            raise MessageError("tile update indices do not match their count")
        pos += n_index
        idx = np.cumsum(np.frombuffer(raw, dtype="<u4").astype(np.int64))
        if idx.size and (idx[-1] >= n_points or np.any(np.diff(idx) <= 0)):
            raise MessageError("tile update indices are not increasing positions inside the region")
        index.append(idx.astype(np.uint32))
        values.append(np.frombuffer(buf, dtype="<i8", count=count, offset=pos).astype(np.int64))
        pos += 8 * count
    if pos != len(buf):
        raise MessageError(f"tile update has {len(buf) - pos} trailing bytes")
    return TileUpdate(int(epoch), int(seq), int(base_seq), float(scale), DirtyRegion(r0, r1, c0, c1),
                      bool(flags & FLAG_FULL), (index[0], index[1]), (values[0], values[1]))


__all__ = ["FLAG_FULL", "TILE_UPDATE_HEADER_SIZE", "TILE_UPDATE_MAGIC", "TileUpdate", "decode_tile_update",
           "encode_tile_update"]
