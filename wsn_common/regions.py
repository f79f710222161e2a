"""Dirty regions: the rectangle of raster points an update changed (Nav2's ``updateBounds``).

A map update returns the region it touched; the cost field and the planner then work only
inside it. Half-open raster bounds ``[row0, row1) x [col0, col1)``; an empty region has
``row0 >= row1`` or ``col0 >= col1``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DirtyRegion:
    row0: int = 0
    row1: int = 0
    col0: int = 0
    col1: int = 0

    @classmethod
    def none(cls) -> "DirtyRegion":
        return cls(0, 0, 0, 0)

    @classmethod
    def full(cls, shape: tuple[int, int]) -> "DirtyRegion":
        return cls(0, shape[0], 0, shape[1])

    @property
    def is_empty(self) -> bool:
        return self.row0 >= self.row1 or self.col0 >= self.col1

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.row0, self.row1), slice(self.col0, self.col1)

    @property
    def size(self) -> int:
        return 0 if self.is_empty else (self.row1 - self.row0) * (self.col1 - self.col0)

    def union(self, other: "DirtyRegion") -> "DirtyRegion":
        if self.is_empty:
            return other
        if other.is_empty:
            return self
        return DirtyRegion(min(self.row0, other.row0), max(self.row1, other.row1),
                           min(self.col0, other.col0), max(self.col1, other.col1))

    def expanded(self, margin: int, shape: tuple[int, int]) -> "DirtyRegion":
        """Grown by ``margin`` points on every side, clipped to a raster of ``shape``."""
        if self.is_empty:
            return self
        return DirtyRegion(max(0, self.row0 - margin), min(shape[0], self.row1 + margin),
                           max(0, self.col0 - margin), min(shape[1], self.col1 + margin))

    def intersection(self, other: "DirtyRegion") -> "DirtyRegion":
        """The points in both (empty if they do not overlap)."""
        out = DirtyRegion(max(self.row0, other.row0), min(self.row1, other.row1),
                          max(self.col0, other.col0), min(self.col1, other.col1))
        return DirtyRegion.none() if out.is_empty else out

    def shifted(self, rows: int, cols: int) -> "DirtyRegion":
        """Moved by (rows, cols): between a tile's local and the raster's global coordinates."""
        if self.is_empty:
            return self
        return DirtyRegion(self.row0 + rows, self.row1 + rows, self.col0 + cols, self.col1 + cols)

    def as_list(self) -> list[int]:
        return [self.row0, self.row1, self.col0, self.col1]
