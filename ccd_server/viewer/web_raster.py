"""The web page's map raster: a float layer shrunk for display, quantised, and sent as patches.

Theory of operation
-------------------
A browser cannot take a 2000 x 2000 float raster ten times a second, and does not need to: a
canvas a few hundred pixels wide shows at most that many points. So each layer (values in
[0, 1], row 0 = top, as in the map file) is block-averaged by an integer ``factor`` chosen so
the longer side is at most ``max_px`` display pixels, and quantised to u8 (``round(v * 255)``).

Each page connection keeps the u8 raster it last sent (``RasterDiff``). A new frame is compared
with it in bands of ``band_rows`` display rows: every band with a changed pixel becomes one
rectangle spanning that band's changed columns, so two robots at opposite corners cost two
small rectangles, not the bounding box of both. The first frame (or one of another shape) is
sent whole. Pure: numpy only, tested with plain arrays.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass

import numpy as np


def display_factor(shape: tuple[int, int], max_px: int) -> int:
    """The smallest integer block size that brings the longer side to ``max_px`` or fewer."""
    if max_px < 1:
        raise ValueError("max_px must be at least 1")
    return max(1, math.ceil(max(int(shape[0]), int(shape[1])) / max_px))


def shrink_u8(layer: np.ndarray, factor: int) -> np.ndarray:
    """``layer`` (values in [0, 1]; NaN counts as 0) block-averaged by ``factor`` and quantised
    to uint8. A partial block at the bottom or right edge averages the points it has."""
    a = np.nan_to_num(np.asarray(layer, dtype=np.float32), nan=0.0)
    if factor > 1:
        rows, cols = a.shape
        out_r, out_c = -(-rows // factor), -(-cols // factor)
        pad_r, pad_c = out_r * factor - rows, out_c * factor - cols
        if pad_r or pad_c:  # edge blocks: sum what exists, divide by how many exist
            padded = np.zeros((out_r * factor, out_c * factor), np.float32)
            padded[:rows, :cols] = a
            count = np.zeros_like(padded)
            count[:rows, :cols] = 1.0
            sums = padded.reshape(out_r, factor, out_c, factor).sum(axis=(1, 3))
            n = count.reshape(out_r, factor, out_c, factor).sum(axis=(1, 3))
            a = sums / n
        else:
            a = a.reshape(out_r, factor, out_c, factor).mean(axis=(1, 3))
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)


class ShrunkLayer:
    """One layer's display raster, kept up to date by re-averaging only the display rows whose
    source rows changed: comparing a 2000 x 2000 float layer with its last copy costs about
    2 ms, averaging all of it about 30 ms, and a map update touches a few blocks. Each change
    gives a new frame array (pages keep references to the frames they were sent)."""

    def __init__(self, factor: int) -> None:
        self.factor = factor
        self.src: np.ndarray | None = None
        self.frame: np.ndarray | None = None

    def update(self, layer: np.ndarray) -> np.ndarray:
        f = self.factor
        if self.src is None or self.frame is None or self.src.shape != layer.shape:
            self.src = np.array(layer, dtype=np.float32)
            self.frame = shrink_u8(self.src, f)
            return self.frame
        rows_changed = (layer != self.src).any(axis=1)  # NaN rows count as changed: harmless
        if not rows_changed.any():
            return self.frame
        display_rows = np.unique(np.flatnonzero(rows_changed) // f)
        frame = self.frame.copy()
        runs = np.split(display_rows, np.flatnonzero(np.diff(display_rows) > 1) + 1)
        for run in runs:
            d0, d1 = int(run[0]), int(run[-1]) + 1
            s0, s1 = d0 * f, min(d1 * f, layer.shape[0])
            self.src[s0:s1] = layer[s0:s1]
            frame[d0:d1] = shrink_u8(self.src[s0:s1], f)
        self.frame = frame
        return frame


@dataclass(frozen=True)
class Patch:
    """One rectangle of display pixels: ``rect`` = ``[row0, row1, col0, col1]`` half-open."""

    rect: tuple[int, int, int, int]
    levels: np.ndarray  # uint8, shape (row1 - row0, col1 - col0)

    def to_json(self) -> dict:
        return {"rect": list(self.rect),
                "b64": base64.b64encode(np.ascontiguousarray(self.levels).tobytes()).decode("ascii")}


def changed_patches(old: np.ndarray | None, new: np.ndarray, band_rows: int) -> list[Patch]:
    """The rectangles where ``new`` differs from ``old``: the whole raster when there is no
    ``old`` of the same shape, else one rectangle per band of ``band_rows`` rows that changed."""
    if old is None or old.shape != new.shape:
        return [Patch((0, new.shape[0], 0, new.shape[1]), new.copy())]
    diff = old != new
    rows_changed = diff.any(axis=1)
    if not rows_changed.any():
        return []
    out = []
    for r0 in range(0, new.shape[0], band_rows):
        r1 = min(r0 + band_rows, new.shape[0])
        if not rows_changed[r0:r1].any():
            continue
        cols = np.flatnonzero(diff[r0:r1].any(axis=0))
        c0, c1 = int(cols[0]), int(cols[-1]) + 1
        out.append(Patch((r0, r1, c0, c1), new[r0:r1, c0:c1].copy()))
    return out


class RasterDiff:
    """What one page connection was last sent of one layer; ``update`` gives what to send now."""

    def __init__(self, band_rows: int) -> None:
        self.band_rows = band_rows
        self.sent: np.ndarray | None = None

    def reset(self) -> None:
        """Forget what was sent (a layer switch): the next update is the whole raster."""
        self.sent = None

    def update(self, frame: np.ndarray) -> tuple[bool, list[Patch]]:
        """``(full, patches)``: ``full`` when the patches replace the whole raster."""
        full = self.sent is None or self.sent.shape != frame.shape
        patches = changed_patches(self.sent, frame, self.band_rows)
        self.sent = frame
        return full, patches


__all__ = ["Patch", "RasterDiff", "ShrunkLayer", "changed_patches", "display_factor", "shrink_u8"]
