"""A lossy, late radio link from one node to the CCD, as a seeded model of its publications.

Why a model and not a real radio: the loss and delay a CCD sees are what matters to the map
(docs/WIRELESS.md, "Radio links"). Each batch the node publishes is, independently,

* **lost** with probability ``loss_prob``: its sequence numbers were used, so the CCD counts
  the readings as a gap (``lost``), as it would a frame the radio dropped after its retries;
* else **delivered** ``delay_s + U(0, jitter_s)`` after it was sent. Jitter larger than the
  node's period reorders batches; the CCD then rejects the late one's readings as
  ``stale_or_duplicate_seq`` (they were already counted lost when the newer batch came).

Every ``send`` draws two consecutive variates per batch, so a link's fate sequence depends only
on its seed and the number of batches (not on how they are grouped into calls). ``DelayLine`` holds delivered batches until they are due: the
live node drains it from a sender thread, the offline study at each evaluation time.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from wsn_common.errors import ConfigError

T = TypeVar("T")


@dataclass(frozen=True)
class Transmission:
    """Fate of n batches: ``delivered`` (n,) bool, ``arrival_s`` (n,) float64 (NaN if lost)."""

    delivered: np.ndarray
    arrival_s: np.ndarray


class RadioLink:
    """One node -> CCD link. ``seed`` may be a sequence, e.g. ``[wireless.seed, node_index]``."""

    def __init__(self, loss_prob: float, delay_s: float = 0.0, jitter_s: float = 0.0, seed=0) -> None:
        if not 0.0 <= loss_prob <= 1.0 or delay_s < 0 or jitter_s < 0:
            raise ConfigError("link loss must be in [0, 1], delay and jitter >= 0")
        self.loss_prob = float(loss_prob)
        self.delay_s = float(delay_s)
        self.jitter_s = float(jitter_s)
        self._rng = np.random.default_rng(seed)
        self.sent = 0
        self.lost = 0

    @property
    def immediate(self) -> bool:
        """No delay at all: a delivered batch can be published inline."""
        return self.delay_s == 0.0 and self.jitter_s == 0.0

    def send(self, n: int, now_s: float) -> Transmission:
        """Draw the fate of ``n`` batches sent at ``now_s`` (seconds, any clock)."""
        u = self._rng.random((n, 2))  # two consecutive variates per batch: any chunking agrees
        delivered = u[:, 0] >= self.loss_prob
        arrival = np.where(delivered, now_s + self.delay_s + self.jitter_s * u[:, 1], np.nan)
        self.sent += n
        self.lost += int(n - np.count_nonzero(delivered))
        return Transmission(delivered, arrival)


class DelayLine(Generic[T]):
    """Items in flight, released in arrival order (ties: in the order pushed)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, T]] = []
        self._order = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, due_s: float, item: T) -> None:
        heapq.heappush(self._heap, (float(due_s), next(self._order), item))

    def next_due(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now_s: float) -> list[T]:
        """Every item due by ``now_s``, earliest first."""
        out: list[T] = []
        while self._heap and self._heap[0][0] <= now_s:
            out.append(heapq.heappop(self._heap)[2])
        return out


__all__ = ["DelayLine", "RadioLink", "Transmission"]
