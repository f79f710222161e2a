"""Which sensors ping in which slot: none (all at once) or a colouring of the overlap graph.

Why a colouring: two sensors whose cones overlap must not ping in the same slot, or each may
take the other's pulse for its own echo (``sensor_nodes.crosstalk``). A proper colouring of the
overlap graph (no edge inside one colour) gives slots that are crosstalk-free by construction.

The cost is the per-sensor rate. A slot is one node tick (one ping cycle, ``nodes.rate_hz``):
the tick is not subdivided, because a ping cycle is bounded below by the acoustics (flight time
to the range gate and the transducer's ring-down), which is what the node's rate stands for.
With S slots every sensor pings once every S ticks, at ``rate_hz / S``. Slots follow the
network-wide scenario clock, ``slot = floor(t * rate_hz) mod S``, so nodes sharing the
scenario epoch agree on them (as a TDMA schedule needs a common clock).

Colouring: DSatur (Brelaz 1979), greedy: always colour next the uncoloured sensor with the most
distinct colours among its neighbours (ties: more uncoloured neighbours, then the lower
position), with the smallest colour free. Deterministic, so every node computes the same
schedule from the same layout.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sensor_nodes.crosstalk import ConeOverlaps

ScheduleKind = Literal["none", "colouring"]


def dsatur(offsets: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Colours (n,) int64 from 0 of the graph in CSR form (``ConeOverlaps.adjacency``)."""
    n = int(offsets.shape[0] - 1)
    colour = np.full(n, -1, dtype=np.int64)
    seen: list[set[int]] = [set() for _ in range(n)]
    degree = np.diff(offsets).astype(np.int64)
    heap = [(0, -int(degree[v]), v) for v in range(n)]  # (-saturation, -uncoloured degree, v)
    heapq.heapify(heap)
    while heap:
        neg_sat, neg_deg, v = heapq.heappop(heap)
        if colour[v] >= 0 or -neg_sat != len(seen[v]) or -neg_deg != degree[v]:
            continue  # stale entry: a fresher one is in the heap
        c = 0
        while c in seen[v]:
            c += 1
        colour[v] = c
        for w in neighbours[offsets[v]:offsets[v + 1]]:
            w = int(w)
            if colour[w] >= 0:
                continue
            degree[w] -= 1
            seen[w].add(c)
            heapq.heappush(heap, (-len(seen[w]), -int(degree[w]), w))
    return colour


def is_proper(pairs: np.ndarray, slot_of: np.ndarray) -> bool:
    """No overlapping pair shares a slot."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return bool(np.all(slot_of[pairs[:, 0]] != slot_of[pairs[:, 1]]))


@dataclass(frozen=True, eq=False)
class FiringSchedule:
    """``slot_of`` (n,) int64 per sensor position, ``n_slots`` >= 1, and the node rate."""

    kind: ScheduleKind
    slot_of: np.ndarray
    n_slots: int
    rate_hz: float

    @classmethod
    def of(cls, kind: ScheduleKind, overlaps: ConeOverlaps, rate_hz: float) -> "FiringSchedule":
        if kind == "none":
            return cls(kind, np.zeros(overlaps.n_sensors, dtype=np.int64), 1, rate_hz)
        colour = dsatur(*overlaps.adjacency())
        n_slots = int(colour.max()) + 1 if colour.size else 1
        return cls(kind, colour, n_slots, rate_hz)

    @property
    def sensor_rate_hz(self) -> float:
        """Pings per second of one sensor."""
        return self.rate_hz / self.n_slots

    def slot_at(self, t_s: float) -> int:
        """The slot of scenario time ``t_s`` (the network-wide clock)."""
        return int(math.floor(t_s * self.rate_hz + 1e-9)) % self.n_slots

    def firing(self, slot: int) -> np.ndarray:
        """(n,) bool: the sensors that ping in ``slot``."""
        return self.slot_of == (slot % self.n_slots)


__all__ = ["FiringSchedule", "ScheduleKind", "dsatur", "is_proper"]
