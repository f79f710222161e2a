"""Splitting the map into tiles owned by separate CCD worker processes (``run --tiles``).

Theory of operation
-------------------
A ``TileLayout`` cuts the raster into ``cols x rows`` rectangles along cell boundaries. A
sensor belongs to every tile its cone's bounding box meets (``TileRouting``), and its readings
are published once per such tile, on that tile's key: Zenoh delivers each worker exactly the
readings it needs, nothing is forwarded by hand.

A worker keeps a ``FuzzyMap`` of its tile only (``FuzzyMap(window=tile.region)``). The map's
fixed-point sums at a raster point depend only on the readings of the sensors whose cones cover
that point, and every one of those sensors is routed to the point's tile, with the same fixed
point scale everywhere (``ConeFootprints.max_cover`` of the whole raster). So the tiles' sums,
laid side by side (``stitched_map.StitchedMap``), equal a single process's sums bit for bit:
no seam, nothing to blend at borders. The price is that a sensor whose cone crosses a border is
applied by each tile it reaches (``TileRouting.duplication`` says how much extra work that is).

Pure: no Zenoh, no asyncio.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.regions import DirtyRegion

TILES_PATTERN = r"^([1-9][0-9]*)x([1-9][0-9]*)$"
MAX_TILES = 64


def parse_tiles(spec: str) -> tuple[int, int]:
    """``"COLSxROWS"`` (e.g. ``"2x1"``: two tiles side by side) as ``(cols, rows)``."""
    m = re.match(TILES_PATTERN, str(spec).strip())
    if not m:
        raise ConfigError(f"tiles {spec!r}: expected COLSxROWS, e.g. 2x1")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols * rows > MAX_TILES:
        raise ConfigError(f"tiles {spec!r}: at most {MAX_TILES} tiles")
    return cols, rows


@dataclass(frozen=True)
class Tile:
    """One worker's rectangle of the raster, in global raster coordinates (half-open)."""

    id: str
    region: DirtyRegion


@dataclass(frozen=True)
class TileLayout:
    cols: int
    rows: int
    tiles: tuple[Tile, ...]

    @classmethod
    def of(cls, grid: Grid, spec: str) -> "TileLayout":
        """Cut ``grid``'s raster into ``spec`` (``COLSxROWS``) tiles of whole cells, as even as
        the cell count allows. Tile ids are ``r{row}c{col}``, row 0 at the top."""
        cols, rows = parse_tiles(spec)
        if cols > grid.n_cell_cols or rows > grid.n_cell_rows:
            raise ConfigError(f"tiles {spec!r}: the area has only {grid.n_cell_cols} x "
                              f"{grid.n_cell_rows} cells")
        k = grid.points_per_cell
        col_cuts = np.linspace(0, grid.n_cell_cols, cols + 1).round().astype(int) * k
        row_cuts = np.linspace(0, grid.n_cell_rows, rows + 1).round().astype(int) * k
        tiles = tuple(
            Tile(f"r{i}c{j}", DirtyRegion(int(row_cuts[i]), int(row_cuts[i + 1]),
                                          int(col_cuts[j]), int(col_cuts[j + 1])))
            for i in range(rows) for j in range(cols))
        return cls(cols, rows, tiles)

    @classmethod
    def from_message(cls, spec: str, tiles: list[tuple[str, list[int]]]) -> "TileLayout":
        """The layout a CCD announced (``protocol.Tiling``): tile ids and regions as sent."""
        cols, rows = parse_tiles(spec)
        return cls(cols, rows, tuple(Tile(tid, DirtyRegion(*region)) for tid, region in tiles))

    @property
    def spec(self) -> str:
        return f"{self.cols}x{self.rows}"

    @property
    def ids(self) -> list[str]:
        return [t.id for t in self.tiles]

    def tile(self, tile_id: str) -> Tile:
        for t in self.tiles:
            if t.id == tile_id:
                return t
        raise ConfigError(f"no tile {tile_id!r} in a {self.spec} layout (tiles: {', '.join(self.ids)})")


def bbox_meets(bbox: np.ndarray, region: DirtyRegion) -> np.ndarray:
    """(n,) bool: which cone bboxes (n, 4) overlap ``region`` (an empty bbox meets nothing)."""
    b = np.asarray(bbox, dtype=np.int64).reshape(-1, 4)
    return ((b[:, 1] > b[:, 0]) & (b[:, 0] < region.row1) & (b[:, 1] > region.row0)
            & (b[:, 2] < region.col1) & (b[:, 3] > region.col0))


class TileRouting:
    """Which tiles each sensor's readings must reach: every tile its cone bbox meets.

    ``bbox`` is ``ConeFootprints.bbox`` (or ``ConeTable.bbox`` of the full raster) of the
    sensors being routed, positions 0..n-1 in that array.
    """

    def __init__(self, layout: TileLayout, bbox: np.ndarray) -> None:
        self.layout = layout
        b = np.asarray(bbox, dtype=np.int64).reshape(-1, 4)
        self.member = np.zeros((b.shape[0], len(layout.tiles)), dtype=bool)
        for k, t in enumerate(layout.tiles):
            self.member[:, k] = bbox_meets(b, t.region)

    def sensors_of(self, tile_index: int) -> np.ndarray:
        """Positions of the sensors routed to one tile, ascending int64."""
        return np.flatnonzero(self.member[:, tile_index]).astype(np.int64)

    @property
    def duplication(self) -> float:
        """Tile deliveries per sensor that sees anything (1.0 = no sensor crosses a border)."""
        per_sensor = self.member.sum(axis=1)
        seen = per_sensor > 0
        return float(per_sensor[seen].mean()) if seen.any() else 1.0


__all__ = ["MAX_TILES", "TILES_PATTERN", "Tile", "TileLayout", "TileRouting", "bbox_meets", "parse_tiles"]
