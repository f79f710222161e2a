"""Summaries of ``ccd-server experiment2``'s runs: rates with Wilson intervals, means with
seeded bootstrap intervals (pure).

Why these: a success rate over 20 runs is a binomial proportion, and at 0 or 20 successes the
normal interval collapses to a point; Wilson's score interval does not. Path lengths and times
are skewed (a robot that backs out of a pocket drives far more), so their mean's interval is a
percentile bootstrap with a fixed seed (the same runs always give the same table).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
BOOTSTRAP_RESAMPLES = 2000


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion; (0, 1) when ``n`` is 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_mean_interval(values: Sequence[float], seed: int, resamples: int = BOOTSTRAP_RESAMPLES,
                            level: float = 0.95) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean; None without values, a point for one."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return None
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    a = (1.0 - level) / 2.0
    return float(np.quantile(means, a)), float(np.quantile(means, 1.0 - a))


def summarise(runs: Sequence[dict], seed: int = 0) -> dict:
    """One group of runs (same layout and mode) -> its summary.

    ``runs`` are ``RunResult.to_dict()`` rows. Path length and time to goal are over the runs
    that arrived (a failed run has neither); pocket distance over all runs."""
    n = len(runs)
    ok = [r for r in runs if r["arrived"]]
    hits = sum(1 for r in runs if r["entered_obstacle"])

    def stat(values: list[float], k: int) -> dict:
        ci = bootstrap_mean_interval(values, seed + k)
        return {"n": len(values), "mean": float(np.mean(values)) if values else None,
                "ci95": None if ci is None else [ci[0], ci[1]]}

    return {
        "runs": n,
        "arrived": len(ok),
        "success_rate": len(ok) / n if n else None,
        "success_ci95": list(wilson_interval(len(ok), n)),
        "path_length_m": stat([r["path_length_m"] for r in ok], 1),
        "time_to_goal_s": stat([r["time_to_goal_s"] for r in ok], 2),
        "pocket_distance_m": stat([r["pocket_distance_m"] for r in runs], 3),
        "entered_obstacle": hits,
        "entered_obstacle_ci95": list(wilson_interval(hits, n)),
    }


__all__ = ["BOOTSTRAP_RESAMPLES", "Z95", "bootstrap_mean_interval", "summarise", "wilson_interval"]
