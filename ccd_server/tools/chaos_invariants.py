"""The chaos soak's invariants, as pure functions of sampled plain data.

Why pure: the soak (``ccd_server.tools.chaos``) samples poses, plans, status, map snapshots and
the children's /proc counters; whether a sample breaks an invariant must not depend on timing
or Zenoh, so every decision is made here and unit-tested with hand-made samples. Every check
returns a list of ``Violation``s (empty: it holds). Tolerances are arguments, never hidden:
the soak passes what it can justify (a sensor's reach plus two raster points, the braking time
``max_speed / max_accel``) and reports them.

Shapes are the config's obstacle shapes as plain dicts (``{"type": "rect", "min": [x, y],
"max": [x, y]}``, ``circle`` with ``center`` and ``radius``, ``polygon`` with ``points``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Violation:
    kind: str  # obstacle_contact, robot_contact, moving_without_plan, unseen_safe, no_arrival, ...
    t: float  # UNIX seconds of the sample that showed it
    detail: str


# ---- geometry ---------------------------------------------------------------------------------------
def _segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    dx, dy = bx - ax, by - ay
    n2 = dx * dx + dy * dy
    u = 0.0 if n2 == 0 else min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / n2))
    return math.hypot(px - (ax + u * dx), py - (ay + u * dy))


def shape_distance_m(shape: dict, x: float, y: float) -> float:
    """Distance from (x, y) to the filled shape, 0 inside it."""
    kind = shape["type"]
    if kind == "rect":
        (x0, y0), (x1, y1) = shape["min"], shape["max"]
        return math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))
    if kind == "circle":
        cx, cy = shape["center"]
        return max(0.0, math.hypot(x - cx, y - cy) - float(shape["radius"]))
    if kind == "polygon":
        pts = [tuple(p) for p in shape["points"]]
        inside = False
        for (ax, ay), (bx, by) in zip(pts, pts[1:] + pts[:1]):
            if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
                inside = not inside
        if inside:
            return 0.0
        return min(_segment_distance(x, y, ax, ay, bx, by) for (ax, ay), (bx, by) in zip(pts, pts[1:] + pts[:1]))
    raise ValueError(f"unknown shape type {kind!r}")


# ---- contact -------------------------------------------------------------------------------------------
def obstacle_contacts(t: float, poses: dict[str, tuple[float, float]], obstacles: dict[str, dict],
                      radius_m: float, tolerance_m: float = 0.0) -> list[Violation]:
    """Robots whose disc overlaps an obstacle by more than ``tolerance_m``."""
    out = []
    for rid, (x, y) in sorted(poses.items()):
        for oid, shape in sorted(obstacles.items()):
            d = shape_distance_m(shape, x, y)
            if d < radius_m - tolerance_m:
                out.append(Violation("obstacle_contact", t, f"{rid} at ({x:.3f}, {y:.3f}) is {d:.3f} m from "
                                                            f"{oid} (radius {radius_m} m)"))
    return out


def robot_contacts(t: float, poses: dict[str, tuple[float, float]], radius_m: float,
                   tolerance_m: float = 0.0) -> list[Violation]:
    """Pairs of robots closer than the sum of their radii (all robots have ``radius_m``)."""
    ids = sorted(poses)
    out = []
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            d = math.hypot(poses[a][0] - poses[b][0], poses[a][1] - poses[b][1])
            if d < 2 * radius_m - tolerance_m:
                out.append(Violation("robot_contact", t, f"{a} and {b} are {d:.3f} m apart (< {2 * radius_m} m)"))
    return out


# ---- stop on stale plans -------------------------------------------------------------------------------
def in_judging_order(events: list[tuple]) -> list[tuple]:
    """One sampling batch of ``(t, kind, robot, message)`` with its plan messages (``"path"``)
    first, each kind in arrival order. The CCD's plans and a robot's poses reach the watcher
    over different links: a robot may take a plan, drive on and have its pose arrive a few ms
    before the plan does. Within a batch (~0.1 s, under ``StaleWatch.grace_s``) arrival order
    across links says nothing."""
    return sorted(events, key=lambda e: e[1] != "path")


@dataclass
class StaleWatch:
    """One robot's plans and motion: a robot must be stopped once it has had no valid plan for
    ``stale_s`` plus ``brake_s`` (the time its acceleration limit needs to stop it), and at
    once (within ``brake_s``) after a ``no_path``. Feed it in time order."""

    stale_s: float
    brake_s: float
    stop_speed_mps: float = 0.005
    grace_s: float = 0.25  # pose period (0.05 s), the speed estimate's lag and delivery jitter
    max_gap_s: float = 0.3  # poses further apart than this give no speed
    gaps_s: list[float] = field(default_factory=list)  # those gaps (the robot loop's stalls)
    resumed_at: float = -math.inf  # the first pose after the last stall
    relink_s: float = 1.0  # after the watcher hears the CCD again, how long until it has heard every plan (link_seen)
    relink_until: float = -math.inf
    valid_until: float = -math.inf  # after this the robot should be braking
    _last_pose: tuple[float, float, float] | None = None
    speed_mps: float = 0.0

    def on_plan(self, t: float, has_waypoints: bool) -> None:
        self.valid_until = t + self.stale_s if has_waypoints else min(self.valid_until, t)

    def ccd_back(self, t: float) -> None:
        """The CCD was resumed or restarted at ``t``. Its links come back in any order: a robot
        heard the resumed CCD's fresh keep-alive 15 ms after SIGCONT and drove on, while the
        watcher's own link was not back and never got it (the soak's ``moving_without_plan`` at
        the end of each pause); once, the watcher's link did not come back at all, and it heard
        no plan for the 24 s left of the run while all three robots drove and arrived. So
        moving is not judged until the watcher has a link to the CCD again (``link_seen``)."""
        self.relink_until = math.inf

    def link_seen(self, t: float) -> None:
        """The watcher heard the CCD again at ``t`` (a plan for any robot), or gave up waiting
        and renewed its own session then. Moving is judged again ``relink_s`` later (the CCD
        refreshes every plan every ``stale_s / 3``, so by then this robot's has come), braking
        time after it. Without a ``ccd_back`` before it, this changes nothing."""
        if self.relink_until == math.inf:
            self.relink_until = t + self.relink_s

    def on_leg_start(self, t: float) -> None:
        """A new robot process: it is stopped until its first plan."""
        self.valid_until = -math.inf
        self._last_pose = None
        self.speed_mps = 0.0

    def on_pose(self, rid: str, stamp: float, x: float, y: float, t: float) -> list[Violation]:
        """A pose (robot clock ``stamp``) seen at ``t``; a violation if it still moves too late."""
        last = self._last_pose
        if last is None or stamp - last[0] >= 0.04:
            if last is not None and stamp - last[0] > self.max_gap_s:
                # the robot's own loop published nothing for a while (it stalled): the move
                # between the two poses may have come at any time in the gap, so no speed
                self.speed_mps = 0.0
                self.gaps_s.append(stamp - last[0])
                # the simulated robot cannot brake while its loop does not run: it gets its
                # braking time again from here (the stall itself is counted in gaps_s)
                self.resumed_at = stamp
            elif last is not None:
                self.speed_mps = math.hypot(x - last[1], y - last[2]) / (stamp - last[0])
            self._last_pose = (stamp, x, y)
        elif stamp < last[0]:
            self._last_pose = (stamp, x, y)
        # judged on the robot's own stamp: a pose delivered late shows where the robot was then
        late = stamp - (max(self.valid_until, self.resumed_at, self.relink_until) + self.brake_s + self.grace_s)
        if late > 0 and self.speed_mps > self.stop_speed_mps and self.valid_until > -math.inf:
            return [Violation("moving_without_plan", stamp, f"{rid} moves at {self.speed_mps:.3f} m/s "
                                                        f"{late:.2f} s after it should have stopped")]
        return []


# ---- unseen points are never safe -------------------------------------------------------------------
def cone_masks(xs_m: np.ndarray, ys_m: np.ndarray, sx: np.ndarray, sy: np.ndarray, heading: np.ndarray,
               aperture: np.ndarray, reach_m: np.ndarray, slack_m: float) -> list[np.ndarray]:
    """Per sensor, the flat raster indices its cone may touch: within ``reach_m + slack_m`` of
    the sensor and within the half-aperture widened by ``slack_m`` at that distance (points
    within ``slack_m`` of the apex count too). An over-approximation on purpose: a point
    outside every live sensor's mask can hold no live evidence at all."""
    cols = xs_m.shape[0]
    out = []
    for k in range(len(sx)):
        r = reach_m[k] + slack_m
        jc = np.nonzero(np.abs(xs_m - sx[k]) <= r)[0]
        ir = np.nonzero(np.abs(ys_m - sy[k]) <= r)[0]
        if len(jc) == 0 or len(ir) == 0:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        dx = xs_m[jc][None, :] - sx[k]
        dy = ys_m[ir][:, None] - sy[k]
        rho = np.hypot(dx, dy)
        ang = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - heading[k]))))
        widen = np.arctan2(slack_m, np.maximum(rho, 1e-9))
        keep = (rho <= r) & ((ang <= aperture[k] / 2 + widen) | (rho <= slack_m))
        ii, jj = np.nonzero(keep)
        out.append((ir[ii] * cols + jc[jj]).astype(np.int64))
    return out


def unseen_safe(t: float, safe: np.ndarray, threshold: float, masks: list[np.ndarray],
                live: np.ndarray) -> list[Violation]:
    """Points with ``S >= threshold`` that no live sensor's cone covers (``live``: bool per
    sensor, in ``masks`` order)."""
    covered = np.zeros(safe.size, dtype=bool)
    for k in np.nonzero(live)[0]:
        covered[masks[k]] = True
    bad = (~covered) & (np.nan_to_num(safe.ravel(), nan=0.0) >= threshold)
    n = int(bad.sum())
    if n == 0:
        return []
    i, j = np.unravel_index(int(np.nonzero(bad)[0][0]), safe.shape)
    return [Violation("unseen_safe", t, f"{n} raster points safe (S >= {threshold}) with no live sensor "
                                        f"covering them (first at row {i}, col {j}); "
                                        f"{int((~live).sum())} sensors dead")]


@dataclass
class Downtime:
    """When a process was down: ``(t_down, t_up or None, how)`` with how ``kill`` or ``pause``."""

    spans: list[tuple[float, float | None, str]] = field(default_factory=list)

    def down(self, t: float, how: str) -> None:
        self.spans.append((t, None, how))

    def up(self, t: float) -> None:
        if self.spans and self.spans[-1][1] is None:
            a, _, how = self.spans[-1]
            self.spans[-1] = (a, t, how)

    def certainly_dead(self, t_req: float, t_reply: float, grace_s: dict[str, float]) -> bool:
        """Down through the whole query (from before ``t_req`` to after ``t_reply``) and for
        longer than its kind's grace already at ``t_req``: the CCD must have forgotten it."""
        for a, b, how in self.spans:
            if a + grace_s[how] <= t_req and (b is None or b > t_reply):
                return True
        return False


# ---- arrivals, accounting, leaks ------------------------------------------------------------------------
def missing_arrivals(t_end: float, last_fault_t: float, bound_s: float, robots: list[str],
                     arrivals: dict[str, list[float]]) -> list[Violation]:
    """Robots with no arrival in ``(last_fault_t, last_fault_t + bound_s]`` (each robot's legs
    go to reachable goals, so each must arrive again once the faults are over)."""
    out = []
    for rid in sorted(robots):
        if not any(last_fault_t < a <= last_fault_t + bound_s for a in arrivals.get(rid, [])):
            out.append(Violation("no_arrival", t_end, f"{rid} did not arrive within {bound_s:.0f} s of "
                                                      f"the last fault"))
    return out


def accounting(t: float, status: dict) -> list[Violation]:
    """The CCD's counters at rest: every reading received is applied, filtered, rejected or
    dropped, none pending."""
    parts = ("readings_applied", "readings_filtered", "readings_rejected", "readings_dropped")
    total = sum(int(status[p]) for p in parts)
    got = int(status["readings_received"])
    if got != total or int(status.get("readings_pending", 0)) != 0:
        return [Violation("accounting", t, f"received {got} != applied+filtered+rejected+dropped {total} "
                                           f"(pending {status.get('readings_pending')})")]
    return []


def leaks(t: float, name: str, series: Sequence[tuple[float, int, float]], warmup_s: float,
          max_fd_growth: int, max_rss_growth_mb: float) -> list[Violation]:
    """One process's ``(t, open fds, RSS MB)`` samples: growth from the first sample after
    ``warmup_s`` to the last beyond the bounds is a leak (a short-lived process is not judged)."""
    if not series:
        return []
    t0 = series[0][0]
    after = [s for s in series if s[0] - t0 >= warmup_s]
    if len(after) < 2:
        return []
    first, last = after[0], after[-1]
    out = []
    if last[1] - first[1] > max_fd_growth:
        out.append(Violation("fd_leak", t, f"{name}: open fds {first[1]} -> {last[1]}"))
    if last[2] - first[2] > max_rss_growth_mb:
        out.append(Violation("rss_leak", t, f"{name}: RSS {first[2]:.0f} -> {last[2]:.0f} MB"))
    return out


def orphans(t: float, seen: dict[int, str], alive: dict[int, str]) -> list[Violation]:
    """Processes started under the soak (pid -> command line) still alive at the end with the
    same command line (a reused pid with another command is not ours)."""
    return [Violation("orphan", t, f"pid {pid} still running: {cmd[:120]}")
            for pid, cmd in sorted(seen.items()) if alive.get(pid) == cmd]


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "max": round(float(a.max()), 3)}


# ---- reachability (for choosing goals and placing obstacles) ----------------------------------------------
def free_mask(width_m: float, height_m: float, step_m: float, obstacles: list[dict], inflate_m: float) -> np.ndarray:
    """Bool grid (rows from y = 0 up, ``step_m`` apart) of centres a disc of radius
    ``inflate_m`` can stand on: inside the area by ``inflate_m`` and that far from every obstacle."""
    xs = np.arange(step_m / 2, width_m, step_m)
    ys = np.arange(step_m / 2, height_m, step_m)
    X, Y = np.meshgrid(xs, ys)
    free = (X >= inflate_m) & (X <= width_m - inflate_m) & (Y >= inflate_m) & (Y <= height_m - inflate_m)
    for shape in obstacles:
        if shape["type"] == "rect":
            (x0, y0), (x1, y1) = shape["min"], shape["max"]
            d = np.hypot(np.maximum(np.maximum(x0 - X, 0.0), X - x1), np.maximum(np.maximum(y0 - Y, 0.0), Y - y1))
        elif shape["type"] == "circle":
            d = np.maximum(0.0, np.hypot(X - shape["center"][0], Y - shape["center"][1]) - float(shape["radius"]))
        else:
            d = np.vectorize(lambda x, y: shape_distance_m(shape, x, y))(X, Y)
        free &= d >= inflate_m
    return free


def reachable(free: np.ndarray, step_m: float, a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether ``a`` and ``b`` (metres) lie in one 4-connected component of ``free``."""
    from collections import deque

    rows, cols = free.shape

    def idx(p):
        return (min(rows - 1, max(0, int(p[1] / step_m))), min(cols - 1, max(0, int(p[0] / step_m))))

    start, goal = idx(a), idx(b)
    if not free[start] or not free[goal]:
        return False
    seen = np.zeros_like(free)
    seen[start] = True
    todo = deque([start])
    while todo:
        i, j = todo.popleft()
        if (i, j) == goal:
            return True
        for ni, nj in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= ni < rows and 0 <= nj < cols and free[ni, nj] and not seen[ni, nj]:
                seen[ni, nj] = True
                todo.append((ni, nj))
    return False


__all__ = ["Downtime", "StaleWatch", "Violation", "accounting", "cone_masks", "free_mask", "leaks", "missing_arrivals",
           "obstacle_contacts", "orphans", "percentiles", "reachable", "robot_contacts", "shape_distance_m",
           "unseen_safe"]
