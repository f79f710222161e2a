"""Velocity tuning of one robot along its own polyline against space-time reservations.

Theory of operation (path-velocity decomposition, Kant & Zucker 1986): the path is fixed, only
the timing is searched. Arc length is cut into steps of ``ds = max_speed * step_s`` (the last
one shorter, ending at the goal); time into ``H = round(horizon_s / step_s)`` steps. A state
``(s, t)`` is the robot at sample ``s`` at time ``t * step_s``; each step it stays or advances
one sample (at the goal it stays). A state is forbidden when the robot's disc is closer than
``r_i + r_j + margin`` to a reserved robot j's disc at that time, and a move is forbidden when
the discs are that close half-way through it (both robots linearly interpolated). A pair that
is already closer than that at t = 0 only must not get closer than it is at t = 0: a pair
slightly too close is not stuck by that alone, and the state (0, 0) is always allowed.

The search is a dynamic programme over the reachable triangle ``s <= t`` (numba):
forward reachability, then the largest sample reachable at ``t = H`` (progress), then a
backward pass marking the states that still lead there, then a greedy forward walk that
advances whenever it still can. The set of feasible monotone walks to one end state is closed
under the pointwise maximum (two such walks can only cross where they meet), so that greedy
walk is the pointwise latest one: it also arrives earliest. No walk at all means the robot
cannot stay clear of the reservations along its own path (``feasible`` False).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from wsn_common.errors import PlanningError

_EPS_M = 1e-9  # distances within this of a limit count as at the limit (rounding)


# ---- polylines -----------------------------------------------------------------------------------
def working_path(xy: tuple[float, float], path_xy: np.ndarray) -> np.ndarray:
    """The polyline a robot at ``xy`` drives: ``xy`` first (prepended when the path starts
    elsewhere), then the path's vertices without repeated points. (k, 2) float64, k >= 1."""
    p = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    start = np.asarray(xy, dtype=np.float64).reshape(1, 2)
    if len(p) and np.hypot(*(p[0] - start[0])) < 1e-9:
        p = p[1:]
    pts = np.vstack([start, p])
    step = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], step > 1e-9])
    return np.ascontiguousarray(pts[keep])


def arc_lengths(path_xy: np.ndarray) -> np.ndarray:
    """Arc length at each vertex, (k,) float64, starting at 0."""
    p = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(p) < 2:
        return np.zeros(len(p))
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])


def points_at(path_xy: np.ndarray, cum_m: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """Positions (n, 2) at arc lengths ``s_m`` (clipped to the path) along the polyline."""
    s = np.clip(np.asarray(s_m, dtype=np.float64), 0.0, cum_m[-1])
    if len(path_xy) == 1:
        return np.repeat(path_xy[:1], len(s), axis=0)
    seg = np.clip(np.searchsorted(cum_m, s, side="right") - 1, 0, len(path_xy) - 2)
    span = np.maximum(cum_m[seg + 1] - cum_m[seg], 1e-12)
    u = ((s - cum_m[seg]) / span)[:, None]
    return path_xy[seg] * (1.0 - u) + path_xy[seg + 1] * u


def prefix(path_xy: np.ndarray, s_m: float) -> np.ndarray:
    """The polyline from its start up to arc length ``s_m`` (its start alone for s_m <= 0)."""
    p = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    cum = arc_lengths(p)
    if s_m <= _EPS_M:
        return p[:1].copy()
    if s_m >= cum[-1] - _EPS_M:
        return p.copy()
    k = int(np.searchsorted(cum, s_m, side="left"))  # vertices before k are strictly before s_m
    end = points_at(p, cum, np.array([s_m]))
    return np.vstack([p[:k], end])


def stationary(xy: tuple[float, float] | np.ndarray, n_steps: int) -> np.ndarray:
    """A schedule that stays at ``xy``: (n_steps + 1, 2)."""
    return np.repeat(np.asarray(xy, dtype=np.float64).reshape(1, 2), n_steps + 1, axis=0)


# ---- the reservations ---------------------------------------------------------------------------
class ReservationTable:
    """The schedules reserved so far in one round: robot id, (H+1, 2) positions, radius."""

    def __init__(self, n_steps: int, capacity: int = 8) -> None:
        self.n_steps = n_steps
        self.ids: list[str] = []
        self._xy = np.zeros((max(capacity, 1), n_steps + 1, 2))
        self._r = np.zeros(max(capacity, 1))

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, robot_id: object) -> bool:
        return robot_id in self.ids

    def add(self, robot_id: str, schedule_xy: np.ndarray, radius_m: float) -> None:
        sched = np.asarray(schedule_xy, dtype=np.float64)
        if sched.shape != (self.n_steps + 1, 2):
            raise PlanningError(f"schedule of {robot_id} has shape {sched.shape}, not {(self.n_steps + 1, 2)}")
        if robot_id in self.ids:
            raise PlanningError(f"robot {robot_id} is reserved twice")
        n = len(self.ids)
        if n == len(self._r):
            self._xy = np.concatenate([self._xy, np.zeros_like(self._xy)])
            self._r = np.concatenate([self._r, np.zeros_like(self._r)])
        self._xy[n] = sched
        self._r[n] = radius_m
        self.ids.append(robot_id)

    @property
    def xy(self) -> np.ndarray:
        """(n, H+1, 2) reserved positions, C-contiguous."""
        return self._xy[:len(self.ids)]

    @property
    def radius_m(self) -> np.ndarray:
        return self._r[:len(self.ids)]

    def schedule(self, robot_id: str) -> np.ndarray:
        return self._xy[self.ids.index(robot_id)]


# ---- the (s, t) search ----------------------------------------------------------------------------
@njit(cache=True)
def _state_clear(x, y, R, lim2, t):
    for j in range(R.shape[0]):
        dx = x - R[j, t, 0]
        dy = y - R[j, t, 1]
        if dx * dx + dy * dy < lim2[j]:
            return False
    return True


@njit(cache=True)
def _move_clear(x, y, R, lim2, t):
    """The robot at (x, y) (the middle of its move t -> t+1) against the reserved middles."""
    for j in range(R.shape[0]):
        dx = x - 0.5 * (R[j, t, 0] + R[j, t + 1, 0])
        dy = y - 0.5 * (R[j, t, 1] + R[j, t + 1, 1])
        if dx * dx + dy * dy < lim2[j]:
            return False
    return True


@njit(cache=True)
def _tune_kernel(P, n_samples, R, lim2):
    """Best walk (module docstring) over samples ``P`` (W, 2) of a path with ``n_samples``
    samples in all (W = min(n_samples, H + 1)); returns (s index per step (H+1,), feasible)."""
    H = R.shape[1] - 1
    W = P.shape[0]
    free = np.zeros((H + 1, W), dtype=np.int8)  # 0 not computed, 1 clear, 2 forbidden
    F = np.zeros((H + 1, W), dtype=np.bool_)
    stay = np.zeros((H, W), dtype=np.bool_)
    adv = np.zeros((H, W), dtype=np.bool_)
    F[0, 0] = True
    for t in range(H):
        hi = min(t, W - 1)
        for s in range(hi + 1):
            if not F[t, s]:
                continue
            for a in range(2):
                s2 = s + a
                if s2 >= W or s2 >= n_samples:
                    continue
                if free[t + 1, s2] == 0:
                    free[t + 1, s2] = 1 if _state_clear(P[s2, 0], P[s2, 1], R, lim2, t + 1) else 2
                if free[t + 1, s2] != 1:
                    continue
                mx = 0.5 * (P[s, 0] + P[s2, 0])
                my = 0.5 * (P[s, 1] + P[s2, 1])
                if not _move_clear(mx, my, R, lim2, t):
                    continue
                F[t + 1, s2] = True
                if a == 0:
                    stay[t, s] = True
                else:
                    adv[t, s] = True
    s_idx = np.zeros(H + 1, dtype=np.int64)
    s_max = -1
    for s in range(W - 1, -1, -1):
        if F[H, s]:
            s_max = s
            break
    if s_max < 0:
        return s_idx, False
    B = np.zeros((H + 1, W), dtype=np.bool_)
    B[H, s_max] = True
    for t in range(H - 1, -1, -1):
        for s in range(min(t, W - 1) + 1):
            if (stay[t, s] and B[t + 1, s]) or (s + 1 < W and adv[t, s] and B[t + 1, s + 1]):
                B[t, s] = True
    s = 0
    for t in range(H):
        if s + 1 < W and adv[t, s] and B[t + 1, s + 1]:
            s += 1
        s_idx[t + 1] = s
    return s_idx, True


@njit(cache=True)
def _conflicts_kernel(X, R, lim2):
    """Which reservations a schedule ``X`` (H+1, 2) comes too close to, at a step or half-step."""
    n = R.shape[0]
    H = R.shape[1] - 1
    out = np.zeros(n, dtype=np.bool_)
    for j in range(n):
        for t in range(H + 1):
            dx = X[t, 0] - R[j, t, 0]
            dy = X[t, 1] - R[j, t, 1]
            if dx * dx + dy * dy < lim2[j]:
                out[j] = True
                break
            if t < H:
                dx = 0.5 * (X[t, 0] + X[t + 1, 0] - R[j, t, 0] - R[j, t + 1, 0])
                dy = 0.5 * (X[t, 1] + X[t + 1, 1] - R[j, t, 1] - R[j, t + 1, 1])
                if dx * dx + dy * dy < lim2[j]:
                    out[j] = True
                    break
    return out


def _limits(start_xy: np.ndarray, radius_m: float, table: ReservationTable, margin_m: float) -> np.ndarray:
    """Squared separation limit per reservation: ``(r_i + r_j + margin)`` or, for a pair already
    closer at t = 0, that distance (module docstring), less the rounding tolerance."""
    if len(table) == 0:
        return np.zeros(0)
    need = radius_m + table.radius_m + margin_m
    d0 = np.hypot(table.xy[:, 0, 0] - start_xy[0], table.xy[:, 0, 1] - start_xy[1])
    lim = np.maximum(np.minimum(need, d0) - _EPS_M, 0.0)
    return np.ascontiguousarray(lim * lim)


@dataclass(frozen=True)
class SpeedProfile:
    """The timing found for one robot along one polyline.

    ``path_xy``: the polyline (starting at the robot). ``s_m`` (H+1,) arc length at each step,
    ``xy`` (H+1, 2) the positions (the schedule to reserve). ``first_wait``: the first step t at
    which the robot stays before the path's end (-1: it never waits before it); ``hold_s_m`` its
    arc length (the hold point; the path's length when it never waits). ``feasible`` False: no
    walk stays clear (then ``xy`` stays at the start and is not a valid reservation).
    """

    path_xy: np.ndarray
    length_m: float
    s_m: np.ndarray
    xy: np.ndarray
    feasible: bool
    first_wait: int
    hold_s_m: float

    @property
    def waits(self) -> bool:
        return self.first_wait >= 0

    @property
    def reaches_end(self) -> bool:
        return bool(self.s_m[-1] >= self.length_m - _EPS_M)

    def hold_path(self) -> np.ndarray:
        """The polyline up to the hold point (all of it when the robot never waits)."""
        return prefix(self.path_xy, self.hold_s_m) if self.waits else self.path_xy.copy()


def tune(path_xy: np.ndarray, radius_m: float, speed_mps: float, step_s: float,
         table: ReservationTable, margin_m: float) -> SpeedProfile:
    """Velocity-tune a robot along ``path_xy`` (its first point is the robot) against ``table``.

    Parameters
    ----------
    path_xy : np.ndarray
        (k, 2) polyline, metres, starting at the robot's position (see :func:`working_path`).
    radius_m, speed_mps : float
        The robot's disc and top speed.
    step_s : float
        Time step; the horizon is the table's ``n_steps`` steps.
    table : ReservationTable
        The schedules reserved before this robot.
    margin_m : float
        Extra separation beyond the sum of radii (``fleet.separation_margin_m``).
    """
    path = np.ascontiguousarray(np.asarray(path_xy, dtype=np.float64).reshape(-1, 2))
    H = table.n_steps
    ds = speed_mps * step_s
    cum = arc_lengths(path)
    length = float(cum[-1])
    n_samples = int(np.ceil(length / ds - 1e-9)) + 1 if length > _EPS_M else 1
    W = min(n_samples, H + 1)
    s_samples = np.minimum(np.arange(W) * ds, length)
    P = np.ascontiguousarray(points_at(path, cum, s_samples))
    lim2 = _limits(path[0], radius_m, table, margin_m)
    s_idx, ok = _tune_kernel(P, n_samples, np.ascontiguousarray(table.xy), lim2)
    s_m = s_samples[s_idx]
    xy = P[s_idx]
    first_wait = -1
    if ok:
        stays = (s_idx[1:] == s_idx[:-1]) & (s_idx[:-1] < n_samples - 1)
        if stays.any():
            first_wait = int(np.argmax(stays))
    hold = float(s_m[first_wait]) if first_wait >= 0 else length
    return SpeedProfile(path, length, s_m, xy, bool(ok), first_wait, hold)


def conflicts(schedule_xy: np.ndarray, radius_m: float, table: ReservationTable,
              margin_m: float) -> list[str]:
    """The reserved robots a schedule (H+1, 2) comes too close to (same rule as :func:`tune`)."""
    if len(table) == 0:
        return []
    X = np.ascontiguousarray(schedule_xy, dtype=np.float64)
    hit = _conflicts_kernel(X, np.ascontiguousarray(table.xy), _limits(X[0], radius_m, table, margin_m))
    return [rid for rid, h in zip(table.ids, hit) if h]


def free_run(path_xy: np.ndarray, speed_mps: float, step_s: float, n_steps: int) -> np.ndarray:
    """The schedule (n_steps + 1, 2) of driving the path at top speed without waiting."""
    path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    cum = arc_lengths(path)
    return points_at(path, cum, np.arange(n_steps + 1) * speed_mps * step_s)


def blockers(path_xy: np.ndarray, radius_m: float, speed_mps: float, step_s: float,
             table: ReservationTable, margin_m: float, *, include_standing: bool = False) -> tuple[str, ...]:
    """The reserved robots that keep a robot from driving its path freely: those its free run
    conflicts with (and, with ``include_standing``, those that reach it where it stands)."""
    H = table.n_steps
    found = conflicts(free_run(path_xy, speed_mps, step_s, H), radius_m, table, margin_m)
    if include_standing:
        start = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)[0]
        found += [b for b in conflicts(stationary(start, H), radius_m, table, margin_m) if b not in found]
    return tuple(found)


__all__ = ["ReservationTable", "SpeedProfile", "arc_lengths", "blockers", "conflicts", "free_run",
           "points_at", "prefix", "stationary", "tune", "working_path"]
