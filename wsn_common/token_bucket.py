"""A rate bound that lets a short burst through (pure: time only as arguments).

A tile worker sends its changed sums at most every ``ccd.tile_publish_interval_s``, so a flood
of small reading steps costs the coordinator no more than a steady stream does. But a steady
stream is itself bursty: each node's round reaches the worker as one step, two nodes' rounds
often fall within one interval, and so do the expiry sweep and the robots' echo restores. With
a plain interval the second change of such a pair waited the rest of the interval (up to 20 ms
of every reroute that came in it). A token bucket keeps the long-run bound (one send per
interval on average) and lets ``burst`` sends go at once.
"""

from __future__ import annotations


class TokenBucket:
    """``burst`` tokens, refilled at one per ``interval_s``; a send spends one.

    ``burst`` = 1 is the plain interval: after a send the next waits ``interval_s``."""

    def __init__(self, interval_s: float, burst: int, now_s: float) -> None:
        if interval_s <= 0 or burst < 1:
            raise ValueError(f"a token bucket needs interval_s > 0 and burst >= 1, not {interval_s}, {burst}")
        self.interval_s = interval_s
        self.burst = burst
        self._tokens = float(burst)
        self._at_s = now_s

    def _refill(self, now_s: float) -> None:
        if now_s > self._at_s:
            self._tokens = min(float(self.burst), self._tokens + (now_s - self._at_s) / self.interval_s)
            self._at_s = now_s

    def spend(self, now_s: float) -> None:
        """A send at ``now_s`` (it may run the bucket below zero: the wait grows accordingly)."""
        self._refill(now_s)
        self._tokens -= 1.0

    def wait_s(self, now_s: float) -> float:
        """How long until a send is allowed (0: now)."""
        self._refill(now_s)
        return max(0.0, (1.0 - self._tokens) * self.interval_s)


__all__ = ["TokenBucket"]
