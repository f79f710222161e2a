"""The fuzzy global map: running fusion of sliding windows of sonar readings (docs/MODEL.md).

Theory of operation
-------------------
Per raster point the map keeps the *transformed* evidence ``tE = sum phi(E_i)`` and
``tO = sum phi(O_i)`` over every reading currently in some sensor's window, where ``phi`` is the
union's additive generator (``fuzzy_model.to_transformed``). Then ``E = phi^-1(tE)`` is the union
of the windowed readings, whatever order they arrived in.

The sums are kept in **fixed point** (int64, ``t = round(phi * scale)``, ``scale`` a power of two
chosen so the largest possible sum cannot overflow; its quantum is far below float64 resolution
of typical values). Integer sums are exact and associative: subtracting a reading restores the
bits there were before it, a point whose last reading left is exactly 0 (indeterminate), and
merged maps are bitwise equal in any merge order. There is no float drift to clamp.

Each sensor owns a ring buffer of its last ``window_readings`` readings (range, stamp). A reading
enters by adding its contribution over its cone and leaves -- when the window is full, when it is
older than ``window_s``, when the sensor's readings change (``_must_drop``: an echo nearer than
its whole window by ``drop_on_closer_m`` at once, a jump farther by ``drop_on_jump_m`` once the
next reading confirms it; then its whole older window goes), or when the sensor is forgotten --
by subtracting the same
contribution, recomputed from the stored range. Within one ``apply`` batch each sensor's readings
keep their order; readings of different sensors commute (their windows are independent and the
sums associative), so a batch is swept in spatial order for cache locality.

Invariant: the sums equal the union of the readings in the windows. Two maps fed with disjoint
sensors therefore merge by adding (max for ``max``) their sums and taking each sensor's window
from the map that holds it: the paper's per-cell local maps merged into the global map.

``max`` has no generator: ``t`` holds quantised memberships, adding is ``t = max(t, E_i)``, and
removing a reading that held the maximum of a point recomputes that point from the windows of
every sensor covering it (the cone table's inverse point -> entries index). Exact, but slower.

One reading touches only its cone's points, walked in order of distance up to ``r + delta_r``;
points in front of the echo band add a precomputed ``phi(k_E * weight)``. The kernels are
compiled with numba; ``ReferenceFuzzyMap`` is the same map written per reading in float numpy,
the yardstick the kernel is tested and benchmarked against.

A range is NaN for "no echo" (free up to the maximum range, no occupied evidence), and a
negative range ``-r`` means "free up to r, no occupied evidence": an echo a known robot's body
explains (``map_core`` applies it so, or holds the sensor's window instead, ``hold``). Both
cost the kernel one branch in ``_decode`` per reading, none per point.
Stamps of one sensor are assumed non-decreasing: a reading that arrives out of order leaves by
age only once it has become the sensor's oldest.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numba import njit

from wsn_common.config import AggregationConfig, SensorModelConfig
from wsn_common.errors import ConfigError
from ccd_server.mapping.cones import ConeTable
from ccd_server.mapping.fuzzy_model import UNION_CODES, FuzzySets, derive_sets, from_transformed, reading_memberships, to_transformed
from wsn_common.geometry import Grid, SensorArray
from wsn_common.regions import DirtyRegion

_DOMBI, _ALGEBRAIC, _MAX = UNION_CODES["dombi"], UNION_CODES["algebraic_sum"], UNION_CODES["max"]
_NO_JUMP = -1.0  # drop_on_jump_m disabled
_SWEEP_BAND_POINTS = 16  # apply() sweeps a batch in horizontal bands of this many raster rows
_FIXED_POINT_BITS = 62  # the largest possible sum stays below 2**62 (int64 holds 2**63 - 1)


def fixed_point_scale(max_contribution: float, max_terms: int) -> float:
    """Largest power of two ``scale`` with ``max_terms * max_contribution * scale < 2**62``."""
    bound = max(max_terms, 1) * max_contribution
    return float(2.0 ** math.floor(_FIXED_POINT_BITS - math.log2(bound)))


# ---- compiled kernels ------------------------------------------------------------------------
# st   = (t (n_points, 2) int64, ring_r (n, W), ring_t (n, W), head (n,), fill (n,))
# cone = (offsets, points, rho, weight, front, max_range, inv_off, inv_ent, owner, bbox)
# par  = (k_e, k_o, delta_r, lam, window_s, jump_m or _NO_JUMP, scale); closer_m or _NO_JUMP apart

@njit(cache=True)
def _phi(mu, union, lam):
    if union == _DOMBI:
        odds = mu / (1.0 - mu)
        return odds if lam == 1.0 else odds ** lam
    if union == _ALGEBRAIC:
        return -math.log1p(-mu)
    return mu


@njit(cache=True)
def _fixed(x, scale):
    """x >= 0 to fixed point, rounded to nearest."""
    return np.int64(x * scale + 0.5)


@njit(cache=True)
def _decode(r, max_range):
    """A stored range as (distance, gives occupied evidence): NaN = no echo, -r = free up to r."""
    if math.isnan(r):
        return max_range, False
    if math.copysign(1.0, r) < 0.0:  # -0.0 too: a sensor touching the robot sees nothing free
        return -r, False
    return r, True


@njit(cache=True)
def _memberships(rh, r, occ, k_e, k_o, dr, w):
    """(E, O) at distance rh, weight w, of a reading decoded to (r, occ) by ``_decode``."""
    if rh < r - dr:
        return k_e * w, 0.0
    if rh < r:
        q = (r - rh) / dr
        return k_e * q * q * w, (k_o * (1.0 - q * q) * w if occ else 0.0)
    if occ and rh < r + dr:
        q = (rh - r) / dr
        return 0.0, k_o * (1.0 - q * q) * w
    return 0.0, 0.0


@njit(cache=True, inline="always")
def _first_at_or_beyond(rho, lo, hi, x):
    """The first entry in ``lo:hi`` with ``rho >= x`` (a sensor's entries are sorted by rho)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if rho[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _contribute_sum(s, r, sign, union, st, cone, par, start):
    """dombi / algebraic sum: add (sign=+1) or subtract (sign=-1) phi of reading r of sensor s,
    over the sensor's cone entries from ``start`` on (``offsets[s]``: the whole cone)."""
    t = st[0]
    offsets, points, rho, weight, front, max_range = cone[0], cone[1], cone[2], cone[3], cone[4], cone[5]
    k_e, k_o, dr, lam, scale = par[0], par[1], par[2], par[3], par[6]
    r, occ = _decode(r, max_range[s])
    stop = r + dr if occ else r
    near = r - dr
    hi = offsets[s + 1]
    band = _first_at_or_beyond(rho, start, hi, near)
    for k in range(start, band):  # in front of the echo band: E = k_e * weight, precomputed
        t[points[k], 0] += sign * front[k]  # (no rho read: the walk streams less memory)
    for k in range(band, hi):
        rh = rho[k]
        if rh >= stop:
            break
        p = points[k]
        w = weight[k]
        q = (r - rh) / dr
        q2 = q * q
        if rh < r:
            t[p, 0] += sign * _fixed(_phi(k_e * q2 * w, union, lam), scale)
        if occ:
            t[p, 1] += sign * _fixed(_phi(k_o * (1.0 - q2) * w, union, lam), scale)


@njit(cache=True, inline="always")
def _recompute_point(p, k_own, want_e, want_o, st, cone, par):
    """max union: E and/or O of point p from all windowed readings covering it.

    ``k_own`` is the entry of the sensor whose reading just left. The new maximum cannot exceed
    the old one, so the scan stops as soon as remaining readings tie the old value; that sensor's
    own window goes first, as it most often does (every no-echo reading gives the same E).
    """
    t, ring_r, head, fill = st[0], st[1], st[3], st[4]
    rho, weight, max_range, inv_off, inv_ent, owner = cone[2], cone[3], cone[5], cone[6], cone[7], cone[8]
    k_e, k_o, dr, scale = par[0], par[1], par[2], par[6]
    w_len = ring_r.shape[1]
    goal_e = t[p, 0] if want_e else np.int64(0)
    goal_o = t[p, 1] if want_o else np.int64(0)
    be, bo = np.int64(0), np.int64(0)
    for j in range(inv_off[p] - 1, inv_off[p + 1]):  # j = inv_off[p] - 1 stands for k_own
        k = k_own if j < inv_off[p] else inv_ent[j]
        if j >= inv_off[p] and k == k_own:
            continue
        s = owner[k]
        for slot in range(fill[s]):
            if be >= goal_e and bo >= goal_o:
                return  # ties the old maximum: unchanged
            r = ring_r[s, (head[s] + slot) % w_len]
            r, occ = _decode(r, max_range[s])
            e, o = _memberships(rho[k], r, occ, k_e, k_o, dr, weight[k])
            be = max(be, _fixed(e, scale))
            bo = max(bo, _fixed(o, scale))
    if want_e:
        t[p, 0] = be
    if want_o:
        t[p, 1] = bo


@njit(cache=True)
def _contribute_max(s, r, sign, st, cone, par):
    """max: raise points to reading r of sensor s (sign=+1), or recompute those it held (-1).

    The reading has already left its ring buffer when it is removed.
    """
    t = st[0]
    offsets, points, rho, weight, max_range = cone[0], cone[1], cone[2], cone[3], cone[5]
    k_e, k_o, dr, scale = par[0], par[1], par[2], par[6]
    r, occ = _decode(r, max_range[s])
    stop = r + dr if occ else r
    for k in range(offsets[s], offsets[s + 1]):
        rh = rho[k]
        if rh >= stop:
            break
        p = points[k]
        e, o = _memberships(rh, r, occ, k_e, k_o, dr, weight[k])
        qe, qo = _fixed(e, scale), _fixed(o, scale)
        if sign > 0:
            t[p, 0] = max(t[p, 0], qe)
            t[p, 1] = max(t[p, 1], qo)
            continue
        want_e = qe > 0 and qe >= t[p, 0]
        want_o = qo > 0 and qo >= t[p, 1]
        if want_e or want_o:
            _recompute_point(p, k, want_e, want_o, st, cone, par)


@njit(cache=True)
def _contribute(s, r, sign, union, st, cone, par):
    if union == _MAX:
        _contribute_max(s, r, sign, st, cone, par)
    else:
        _contribute_sum(s, r, sign, union, st, cone, par, cone[0][s])


@njit(cache=True)
def _same_reading(a, b):
    """Two stored ranges that contribute exactly the same (both no echo, or equal with one sign)."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


@njit(cache=True)
def _replace_sum(s, r_old, r_new, union, st, cone, par):
    """dombi / algebraic sum: reading ``r_new`` of sensor s in place of ``r_old``, which left its
    window. Returns whether any sum changed. Entries in front of both echo bands get the same
    precomputed E from both readings, so the walks start where the nearer band starts; and a
    reading equal to the one it replaces (a sonar that still sees nothing: most of them, every
    round) changes nothing at all. Integer sums: the result is the same, bit for bit, as
    subtracting the whole of one and adding the whole of the other."""
    if _same_reading(r_old, r_new):
        return False
    offsets, rho, max_range, dr = cone[0], cone[2], cone[5], par[2]
    a, _ = _decode(r_old, max_range[s])
    b, _ = _decode(r_new, max_range[s])
    start = _first_at_or_beyond(rho, offsets[s], offsets[s + 1], min(a, b) - dr)
    _contribute_sum(s, r_old, -1, union, st, cone, par, start)
    _contribute_sum(s, r_new, 1, union, st, cone, par, start)
    return True


@njit(cache=True)
def _touch(s, bbox, acc):
    if bbox[s, 1] > bbox[s, 0]:
        acc[0] = min(acc[0], bbox[s, 0])
        acc[1] = max(acc[1], bbox[s, 1])
        acc[2] = min(acc[2], bbox[s, 2])
        acc[3] = max(acc[3], bbox[s, 3])


@njit(cache=True)
def _take_oldest(s, st):
    """Sensor s's oldest reading out of its ring buffer (its contribution stays in the sums)."""
    ring_r, head, fill = st[1], st[3], st[4]
    r = ring_r[s, head[s]]
    head[s] = (head[s] + 1) % ring_r.shape[1]
    fill[s] -= 1
    return r


@njit(cache=True)
def _pop_oldest(s, union, st, cone, par):
    _contribute(s, _take_oldest(s, st), -1, union, st, cone, par)


@njit(cache=True)
def _jumped(last, r, jump, max_range, dr):
    """A new obstacle or one gone: two echoes more than ``jump`` apart, or an echo appearing or
    vanishing, unless that echo is within ``dr`` of the maximum range (an echo flickering at the
    edge of the range is noise, not a change)."""
    no_last, no_r = math.isnan(last), math.isnan(r)
    if no_last and no_r:
        return False
    if no_last or no_r:
        echo = last if no_r else r
        return max_range - echo > dr
    return abs(last - r) > jump


@njit(cache=True)
def _farther(a, b, jump, max_range, dr):
    """Range ``b`` is a jump farther than ``a``: an echo vanishing (unless it was within ``dr``
    of the maximum range), or an echo more than ``jump`` longer."""
    if math.isnan(b):
        return not math.isnan(a) and max_range - a > dr
    if math.isnan(a):
        return False
    return b - a > jump


@njit(cache=True)
def _closer_than_window(ring_r, s, h, f, r, closer, max_range):
    """A new obstacle in front of everything the window saw: echo ``r`` is nearer than the
    nearest range of the sensor's window (no echo counting as the maximum range, ``-r`` as r)
    by more than ``closer``. Noise scatters the window around the true range and its minimum
    already sits ~2 sigma below it, so a new echo below that minimum by ``closer`` (~2 sigma)
    is ~4 sigma out; multipath only lengthens echoes and cannot move the minimum down."""
    w_len = ring_r.shape[1]
    near = max_range
    for slot in range(f):
        x = ring_r[s, (h + slot) % w_len]
        if not math.isnan(x):
            near = min(near, abs(x))
    return r < near - closer


@njit(cache=True)
def _must_drop(ring_r, s, h, f, r, max_range, dr, jump, closer):
    """Whether sensor ``s``'s window (head ``h``, ``f`` > 0 readings) goes before reading ``r``
    enters it. Scalars and one array only: a small kernel's array arguments cost numba
    reference counting on every call.

    ``closer`` disabled: every jump at once (``_jumped`` between the newest reading and ``r``).
    Else a nearer echo drops at once (``_closer_than_window``: a new obstacle is unsafe after one
    reading), while a farther one (an obstacle gone) drops only once confirmed: the newest
    reading jumped farther from the one before it and ``r`` agrees with it. A single multipath
    echo (too long, then normal again) so costs no history. A window of one reading is dropped
    at the first farther jump; robot-explained ranges (``-r``) follow ``_jumped`` at once.
    """
    w_len = ring_r.shape[1]
    last = ring_r[s, (h + f - 1) % w_len]
    if closer < 0.0:
        return _jumped(last, r, jump, max_range, dr)
    pos_r = math.isnan(r) or math.copysign(1.0, r) > 0.0
    pos_last = math.isnan(last) or math.copysign(1.0, last) > 0.0
    if not (pos_r and pos_last):
        return _jumped(last, r, jump, max_range, dr)
    if not math.isnan(r) and _closer_than_window(ring_r, s, h, f, r, closer, max_range):
        return True
    if f == 1:
        return _farther(last, r, jump, max_range, dr)
    prev = ring_r[s, (h + f - 2) % w_len]
    if not (math.isnan(prev) or math.copysign(1.0, prev) > 0.0):
        return False
    return _farther(prev, last, jump, max_range, dr) and not _jumped(last, r, jump, max_range, dr)


@njit(cache=True, nogil=True)  # Zenoh's threads keep receiving meanwhile
def _apply_kernel(sensor_index, ranges, stamps, union, st, cone, par, closer, acc):
    """Apply readings in order; returns how many readings entered or left windows."""
    if union != _MAX:
        return _apply_kernel_sum(sensor_index, ranges, stamps, union, st, cone, par, closer, acc)
    ring_r, ring_t, head, fill = st[1], st[2], st[3], st[4]
    window_s, jump = par[4], par[5]
    w_len = ring_r.shape[1]
    changes = 0
    for i in range(sensor_index.shape[0]):
        s = sensor_index[i]
        r = ranges[i]
        t = stamps[i]
        while fill[s] > 0 and ring_t[s, head[s]] < t - window_s:
            _pop_oldest(s, union, st, cone, par)
            changes += 1
        if jump >= 0.0 and fill[s] > 0:
            if _must_drop(ring_r, s, head[s], fill[s], r, cone[5][s], par[2], jump, closer):
                while fill[s] > 0:
                    _pop_oldest(s, union, st, cone, par)
                    changes += 1
        if fill[s] == w_len:
            _pop_oldest(s, union, st, cone, par)
            changes += 1
        slot = (head[s] + fill[s]) % w_len
        ring_r[s, slot] = r
        ring_t[s, slot] = t
        fill[s] += 1
        _contribute(s, r, 1, union, st, cone, par)
        changes += 1
        _touch(s, cone[9], acc)
    return changes


@njit(cache=True, nogil=True)
def _apply_kernel_sum(sensor_index, ranges, stamps, union, st, cone, par, closer, acc):
    """``_apply_kernel`` for the sum unions, whose sums are integer additions in any order: the
    last reading a new one pushes out of its window is not subtracted on its own but replaced
    by the new one (``_replace_sum``): a sonar that goes on seeing nothing costs no cone walk,
    and one whose echo moved walks only from the nearer echo band on. The dirty rectangle
    covers the sensors whose readings changed a sum. A loop of its own, not a branch in
    ``_apply_kernel``'s: one loop for both unions (a union test at each reading leaving its
    window) took 0.70-0.95 us per reading on a warehouse tile, against 0.45 for this one."""
    ring_r, ring_t, head, fill = st[1], st[2], st[3], st[4]
    window_s, jump = par[4], par[5]
    w_len = ring_r.shape[1]
    changes = 0
    for i in range(sensor_index.shape[0]):
        s = sensor_index[i]
        r = ranges[i]
        t = stamps[i]
        lo = cone[0][s]
        n_out = 0  # readings taken out of the window; the last one's contribution is still in the sums
        r_out = 0.0
        while fill[s] > 0 and ring_t[s, head[s]] < t - window_s:
            if n_out > 0:
                _contribute_sum(s, r_out, -1, union, st, cone, par, lo)
            r_out = _take_oldest(s, st)
            n_out += 1
        if jump >= 0.0 and fill[s] > 0:
            if _must_drop(ring_r, s, head[s], fill[s], r, cone[5][s], par[2], jump, closer):
                while fill[s] > 0:
                    if n_out > 0:
                        _contribute_sum(s, r_out, -1, union, st, cone, par, lo)
                    r_out = _take_oldest(s, st)
                    n_out += 1
        if fill[s] == w_len:
            if n_out > 0:
                _contribute_sum(s, r_out, -1, union, st, cone, par, lo)
            r_out = _take_oldest(s, st)
            n_out += 1
        slot = (head[s] + fill[s]) % w_len
        ring_r[s, slot] = r
        ring_t[s, slot] = t
        fill[s] += 1
        changes += n_out + 1
        if n_out == 0:
            _contribute_sum(s, r, 1, union, st, cone, par, lo)
            _touch(s, cone[9], acc)
        elif _replace_sum(s, r_out, r, union, st, cone, par) or n_out > 1:
            _touch(s, cone[9], acc)
    return changes


@njit(cache=True, nogil=True)  # Zenoh's threads keep receiving meanwhile
def _drop_kernel(sensor_index, cutoff, union, st, cone, par, acc):
    """Pop each listed sensor's readings stamped before ``cutoff`` (all of them for +inf)."""
    ring_t, head, fill = st[2], st[3], st[4]
    changes = 0
    for i in range(sensor_index.shape[0]):
        s = sensor_index[i]
        before = changes
        while fill[s] > 0 and ring_t[s, head[s]] < cutoff:
            _pop_oldest(s, union, st, cone, par)
            changes += 1
        if changes > before:
            _touch(s, cone[9], acc)
    return changes


# ---- shared views ----------------------------------------------------------------------------
class MapViews:
    """The fuzzy sets of a map that provides its transformed sums (``_transformed``): shared by
    the fast map, the reference map and the tiled CCD's stitched map."""

    aggregation: AggregationConfig  # set by each subclass: the union and its lambda

    def _transformed(self, region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def memberships(self, region: DirtyRegion | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Fused (E, O), 2-D float64: the region's crop, or the full raster ``shape``."""
        lam = self.aggregation.dombi_lambda
        union = self.aggregation.union
        t_e, t_o = self._transformed(region)
        return from_transformed(t_e, union, lam), from_transformed(t_o, union, lam)

    def sets(self, region: DirtyRegion | None = None) -> FuzzySets:
        """E, O, A, I, S, U (2-D float64) of the region's crop or the full raster."""
        return derive_sets(*self.memberships(region))


class _WindowedMapViews(MapViews):
    """Plus the per-sensor windows, which a map fed with readings holds (``_fill_array``)."""

    def _fill_array(self) -> np.ndarray:
        raise NotImplementedError

    def window_fill(self, sensor_index=None) -> np.ndarray:
        """Readings currently in the windows of some sensors (all when None), int64."""
        fill = self._fill_array()
        return fill.copy() if sensor_index is None else fill[_check_index(len(fill), sensor_index)]


def _check_index(n_sensors: int, sensor_index) -> np.ndarray:
    idx = np.ascontiguousarray(sensor_index, dtype=np.int64).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n_sensors):
        raise ConfigError(f"sensor index out of range 0..{n_sensors - 1}")
    return idx


def _check_readings(n_sensors: int, sensor_index, ranges, stamps):
    idx = _check_index(n_sensors, sensor_index)
    rng = np.ascontiguousarray(ranges, dtype=np.float64).ravel()
    stp = np.ascontiguousarray(stamps, dtype=np.float64).ravel()
    if rng.shape != idx.shape or stp.shape != idx.shape:
        raise ConfigError(f"{idx.size} sensor indices, {rng.size} ranges and {stp.size} stamps")
    return idx, rng, stp


# ---- the fast map ----------------------------------------------------------------------------
class FuzzyMap(_WindowedMapViews):
    """The fuzzy map of a raster, fed with readings of a static sensor array.

    Parameters
    ----------
    grid, sensors, model, aggregation
        Raster, sensor placements, sonar model and fusion settings.
    cones : ConeTable, optional
        Precomputed cones of ``sensors`` on ``grid`` (share one between maps); built if None.
    window : DirtyRegion, optional
        Keep only this rectangle of the raster (a map tile, ``tiling``): arrays, point indices and
        returned regions are then window-local. A tile's sums equal the full map's sums over the
        same points bit for bit, given the same ``max_cover``.
    max_cover : int, optional
        The most cones covering any raster point of the *whole* raster (it sets the fixed-point
        scale); taken from the cone table if None, which for a tile would be the tile's own.

    Attributes
    ----------
    version : int, bumps on every change.
    scale : float, fixed-point scale of the transformed sums (``tE = sums / scale``).
    """

    def __init__(self, grid: Grid, sensors: SensorArray, model: SensorModelConfig,
                 aggregation: AggregationConfig, cones: ConeTable | None = None, *,
                 window: DirtyRegion | None = None, max_cover: int | None = None):
        self.grid, self.sensors, self.model, self.aggregation = grid, sensors, model, aggregation
        self.window = DirtyRegion.full(grid.shape) if window is None else window
        self.cones = c = ConeTable.build(grid, sensors, model, window) if cones is None else cones
        self.shape = (self.window.row1 - self.window.row0, self.window.col1 - self.window.col0)
        if c.shape != self.shape or c.n_sensors != len(sensors):
            raise ConfigError("cone table does not match the grid (or window) or the sensor array")
        n, w = len(sensors), aggregation.window_readings
        union, lam = aggregation.union, aggregation.dombi_lambda
        self._union = UNION_CODES[union]
        self.version = 0
        # E and O sums of a point side by side (one cache line), fixed point
        self._t = np.zeros((c.n_points, 2), dtype=np.int64)
        self._ring_r = np.full((n, w), np.nan)
        self._ring_t = np.zeros((n, w))
        self._head = np.zeros(n, dtype=np.int64)
        self._fill = np.zeros(n, dtype=np.int64)
        # fixed point: a point's sum has at most window * (sensors covering it) terms
        if max_cover is None:
            max_cover = int(np.bincount(c.points, minlength=1).max()) if c.points.size else 1
        terms = 1 if self._union == _MAX else w * max(int(max_cover), 1)
        top = float(to_transformed(max(model.k_e, model.k_o), union, lam))
        self.scale = fixed_point_scale(top, terms)
        front = np.floor(to_transformed(model.k_e * c.weight, union, lam) * self.scale + 0.5).astype(np.int64)
        if self._union == _MAX:
            inv_off, inv_ent = c.inverse
            owner = c.entry_sensor
        else:
            inv_off = inv_ent = owner = np.zeros(1, dtype=np.int64)
        # the kernels' copy of the point indices is int32 where it fits: less memory to stream
        points = c.points.astype(np.int32) if c.n_points < 2**31 else c.points
        self._cone = (c.offsets, points, c.rho, c.weight, front, c.max_range_m,
                      inv_off, inv_ent, owner, c.bbox)
        jump = _NO_JUMP if aggregation.drop_on_jump_m is None else float(aggregation.drop_on_jump_m)
        self._closer = _NO_JUMP if aggregation.drop_on_closer_m is None else float(aggregation.drop_on_closer_m)
        self._par = (float(model.k_e), float(model.k_o), float(model.delta_r_m), float(lam),
                     float(aggregation.window_s), jump, self.scale)
        # apply() sweeps a batch in horizontal bands, left to right (cache locality)
        band = np.where(c.bbox[:, 1] > c.bbox[:, 0], c.bbox[:, 0] // _SWEEP_BAND_POINTS, 0)
        self._rank = np.lexsort((c.bbox[:, 2], band)).argsort().astype(np.int64)

    # ---- state plumbing --------------------------------------------------------------------
    def _state(self):
        return (self._t, self._ring_r, self._ring_t, self._head, self._fill)

    def _fill_array(self) -> np.ndarray:
        return self._fill

    @property
    def tE(self) -> np.ndarray:
        """(rows*cols,) float64: transformed empty evidence of every point (a copy)."""
        return self._t[:, 0] / self.scale

    @property
    def tO(self) -> np.ndarray:
        """(rows*cols,) float64: transformed occupied evidence of every point (a copy)."""
        return self._t[:, 1] / self.scale

    def sums(self, region: DirtyRegion | None = None) -> np.ndarray:
        """The fixed-point sums (rows, cols, 2) int64 of a region or the whole raster (a view):
        what a tile worker sends its coordinator (``stitched_map``)."""
        t = self._t.reshape(self.shape + (2,))
        return t if region is None else t[region.slices]

    def _transformed(self, region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray]:
        t = self.sums(region)
        return t[..., 0] / self.scale, t[..., 1] / self.scale

    def _acc(self) -> np.ndarray:
        rows, cols = self.shape
        return np.array([rows, 0, cols, 0], dtype=np.int64)

    def _finish(self, changes: int, acc: np.ndarray) -> DirtyRegion:
        if changes == 0:
            return DirtyRegion.none()
        self.version += 1
        if acc[0] >= acc[1]:  # only sensors that see no raster point changed
            return DirtyRegion.none()
        return DirtyRegion(int(acc[0]), int(acc[1]), int(acc[2]), int(acc[3]))

    # ---- updates ---------------------------------------------------------------------------
    def apply(self, sensor_index, ranges, stamps) -> DirtyRegion:
        """Apply readings; each sensor's in the order given.

        Parameters
        ----------
        sensor_index : (k,) int, positions into the SensorArray (not wire ids).
        ranges : (k,) float, metres; NaN = no echo, -r = free up to r with no occupied arc.
        stamps : (k,) float, seconds.

        Returns
        -------
        DirtyRegion : bounding rectangle of the cones of the sensors whose readings changed the
        sums (for the sum unions a reading equal to the one it pushed out of its window changes
        nothing: a sonar that goes on seeing nothing is left out; for ``max``, every sensor read).
        """
        idx, rng, stp = _check_readings(len(self.sensors), sensor_index, ranges, stamps)
        rank = self._rank[idx]
        if idx.size > 1 and np.any(rank[1:] < rank[:-1]):
            order = np.argsort(rank, kind="stable")
            idx, rng, stp = idx[order], rng[order], stp[order]
        acc = self._acc()
        changes = _apply_kernel(idx, rng, stp, self._union, self._state(), self._cone, self._par, self._closer, acc)
        return self._finish(changes, acc)

    def _drop(self, idx: np.ndarray, cutoff: float) -> DirtyRegion:
        acc = self._acc()
        changes = _drop_kernel(idx, cutoff, self._union, self._state(), self._cone, self._par, acc)
        return self._finish(changes, acc)

    def expire(self, now: float) -> DirtyRegion:
        """Drop readings stamped before ``now - window_s`` (seconds)."""
        cutoff = float(now) - self.aggregation.window_s
        has = np.flatnonzero(self._fill > 0)
        stale = has[self._ring_t[has, self._head[has]] < cutoff]
        return self._drop(stale.astype(np.int64), cutoff)

    def hold(self, sensor_index, stamps) -> None:
        """Keep some sensors' current windows alive as of ``stamps`` (no evidence changes).

        For a sensor whose echo a known robot explains: that reading says nothing new about
        the static world, so the sensor's earlier evidence is held (re-stamped) instead of
        expiring, until the sensor sees past the robot again. Readings applied later still
        push the held ones out of the window in order.
        """
        idx = _check_index(len(self.sensors), sensor_index)
        t = np.broadcast_to(np.asarray(stamps, dtype=np.float64), idx.shape)
        if idx.size:
            self._ring_t[idx, :] = np.maximum(self._ring_t[idx, :], t[:, None])

    def latest(self, sensor_index) -> np.ndarray:
        """The newest windowed range of some sensors (float64; NaN also for an empty window,
        tell the two apart with ``window_fill``): what a robot-explained reading is checked
        against to decide whether that evidence may be held (``map_core``)."""
        idx = _check_index(len(self.sensors), sensor_index)
        last = (self._head[idx] + self._fill[idx] - 1) % self._ring_r.shape[1]
        return np.where(self._fill[idx] > 0, self._ring_r[idx, last], np.nan)

    def forget(self, sensor_index) -> DirtyRegion:
        """Drop all evidence of some sensors (int positions): their area returns to indeterminate."""
        return self._drop(np.unique(_check_index(len(self.sensors), sensor_index)), math.inf)

    # ---- merging ---------------------------------------------------------------------------
    def merge_from(self, other: "FuzzyMap") -> DirtyRegion:
        """Fold another map's evidence and windows into this one (the CCD's local -> global merge).

        Both maps must share grid, sensor array and settings, and each sensor's windowed
        readings must live in one of them only (``ConfigError`` otherwise). The result equals one
        accumulation of both maps' readings, bit for bit and in any merge order.
        """
        if (other.window != self.window or len(other.sensors) != len(self.sensors)
                or other.aggregation != self.aggregation or other.model != self.model
                or other.scale != self.scale):
            raise ConfigError("can only merge maps of the same grid, sensors and settings")
        theirs = np.flatnonzero(other._fill > 0)
        if np.any(self._fill[theirs] > 0):
            raise ConfigError("both maps hold readings of the same sensor; merge disjoint sensor sets")
        if theirs.size == 0:
            return DirtyRegion.none()
        if self._union == _MAX:
            np.maximum(self._t, other._t, out=self._t)
        else:
            self._t += other._t
        for mine, src in ((self._ring_r, other._ring_r), (self._ring_t, other._ring_t),
                          (self._head, other._head), (self._fill, other._fill)):
            mine[theirs] = src[theirs]
        self.version += 1
        return self.cones.region_of(theirs)

    @classmethod
    def merge(cls, maps: list["FuzzyMap"]) -> "FuzzyMap":
        """A new map holding the merged evidence of ``maps`` (sharing the first one's cone table)."""
        if not maps:
            raise ConfigError("nothing to merge")
        first = maps[0]
        out = cls(first.grid, first.sensors, first.model, first.aggregation, cones=first.cones,
                  window=first.window)
        for m in maps:
            out.merge_from(m)
        return out


# ---- the reference map -----------------------------------------------------------------------
class ReferenceFuzzyMap(_WindowedMapViews):
    """The same map, one reading at a time in plain numpy (the yardstick for ``FuzzyMap``).

    Same constructor, ``apply``, ``expire``, ``forget``, ``sets``, ``memberships``,
    ``window_fill`` and ``version`` semantics; memberships come from
    ``fuzzy_model.reading_memberships``. With ``max`` each removal recomputes the removed
    reading's cone from every window.
    """

    def __init__(self, grid: Grid, sensors: SensorArray, model: SensorModelConfig,
                 aggregation: AggregationConfig, cones: ConeTable | None = None):
        self.grid, self.sensors, self.model, self.aggregation = grid, sensors, model, aggregation
        self.cones = ConeTable.build(grid, sensors, model) if cones is None else cones
        self.shape = grid.shape
        self.tE = np.zeros(self.cones.n_points)
        self.tO = np.zeros(self.cones.n_points)
        self._count = np.zeros((self.cones.n_points, 2), dtype=np.int64)
        self.windows: list[deque] = [deque() for _ in range(len(sensors))]
        self.version = 0

    def _fill_array(self) -> np.ndarray:
        return np.array([len(w) for w in self.windows], dtype=np.int64)

    def _transformed(self, region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray]:
        t_e, t_o = self.tE.reshape(self.shape), self.tO.reshape(self.shape)
        if region is not None:
            t_e, t_o = t_e[region.slices], t_o[region.slices]
        return t_e.copy(), t_o.copy()

    def _reading(self, s: int, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.cones
        sl = c.sensor_slice(s)
        free = not math.isnan(r) and math.copysign(1.0, r) < 0.0  # -r, -0.0: free up to r, no O
        e, o = reading_memberships(c.rho[sl], c.theta_off[sl], math.nan if free else r, self.model,
                                   max_range_m=-r if free else float(c.max_range_m[s]),
                                   half_aperture_rad=float(c.half_aperture_rad[s]))
        return c.points[sl], e, o

    def _add(self, s: int, r: float, sign: float) -> None:
        agg, c = self.aggregation, self.cones
        pts, e, o = self._reading(s, r)
        if agg.union == "max":
            if sign > 0:
                self.tE[pts] = np.maximum(self.tE[pts], e)
                self.tO[pts] = np.maximum(self.tO[pts], o)
            else:
                self._recompute_max(s, pts)
            return
        # float sums drift: count the readings supporting each point (E on [0, r), [0, max range)
        # for no echo; O on the echo band [r - dr, r + dr)) and reset a point none supports to 0
        rho = c.rho[c.sensor_slice(s)]
        in_e = rho < (float(c.max_range_m[s]) if math.isnan(r) else abs(r))
        in_o = (rho >= r - c.delta_r_m) & (rho < r + c.delta_r_m) if math.copysign(1.0, r) > 0 else np.zeros_like(in_e)
        self._count[pts[in_e], 0] += int(sign)
        self._count[pts[in_o], 1] += int(sign)
        self.tE[pts] = np.maximum(self.tE[pts] + sign * to_transformed(e, agg.union, agg.dombi_lambda), 0.0)
        self.tO[pts] = np.maximum(self.tO[pts] + sign * to_transformed(o, agg.union, agg.dombi_lambda), 0.0)
        self.tE[pts[self._count[pts, 0] == 0]] = 0.0
        self.tO[pts[self._count[pts, 1] == 0]] = 0.0

    def _recompute_max(self, s: int, pts: np.ndarray) -> None:
        mask = np.zeros(self.cones.n_points, dtype=bool)
        mask[pts] = True
        self.tE[pts] = 0.0
        self.tO[pts] = 0.0
        box = self.cones.bbox
        near = np.flatnonzero((box[:, 0] < box[s, 1]) & (box[s, 0] < box[:, 1])
                              & (box[:, 2] < box[s, 3]) & (box[s, 2] < box[:, 3]))
        for s2 in near:
            for r2, _ in self.windows[s2]:
                p2, e2, o2 = self._reading(int(s2), r2)
                keep = mask[p2]
                np.maximum.at(self.tE, p2[keep], e2[keep])
                np.maximum.at(self.tO, p2[keep], o2[keep])

    def _pop(self, s: int) -> None:
        r, _ = self.windows[s].popleft()
        self._add(s, r, -1.0)

    def _must_drop(self, s: int, r: float, win: deque) -> bool:
        """The rule of the kernel's ``_must_drop``, in plain Python."""
        agg, max_range, dr = self.aggregation, float(self.cones.max_range_m[s]), self.model.delta_r_m
        jump = float(agg.drop_on_jump_m)  # type: ignore[arg-type]  # checked by the caller

        def jumped(a: float, b: float) -> bool:
            if math.isnan(a) != math.isnan(b):
                return max_range - (a if math.isnan(b) else b) > dr
            return not math.isnan(a) and abs(a - b) > jump

        def farther(a: float, b: float) -> bool:
            if math.isnan(b):
                return not math.isnan(a) and max_range - a > dr
            return not math.isnan(a) and b - a > jump

        def positive(x: float) -> bool:
            return math.isnan(x) or math.copysign(1.0, x) > 0

        last = win[-1][0]
        if agg.drop_on_closer_m is None or not (positive(r) and positive(last)):
            return jumped(last, r)
        if not math.isnan(r):
            near = min([abs(x) for x, _ in win if not math.isnan(x)] + [max_range])
            if r < near - agg.drop_on_closer_m:
                return True
        if len(win) == 1:
            return farther(last, r)
        prev = win[-2][0]
        return positive(prev) and farther(prev, last) and not jumped(last, r)

    def apply(self, sensor_index, ranges, stamps) -> DirtyRegion:
        idx, rng, stp = _check_readings(len(self.sensors), sensor_index, ranges, stamps)
        agg = self.aggregation
        touched = []
        for s, r, t in zip(idx.tolist(), rng.tolist(), stp.tolist()):
            win = self.windows[s]
            while win and win[0][1] < t - agg.window_s:
                self._pop(s)
            if win and agg.drop_on_jump_m is not None and self._must_drop(s, r, win):
                while win:
                    self._pop(s)
            if len(win) == agg.window_readings:
                self._pop(s)
            win.append((r, t))
            self._add(s, r, 1.0)
            touched.append(s)
        return self._done(touched)

    def _done(self, touched: list[int]) -> DirtyRegion:
        if touched:
            self.version += 1
        return self.cones.region_of(touched)

    def expire(self, now: float) -> DirtyRegion:
        cutoff = float(now) - self.aggregation.window_s
        touched = []
        for s, win in enumerate(self.windows):
            if win and win[0][1] < cutoff:
                while win and win[0][1] < cutoff:
                    self._pop(s)
                touched.append(s)
        return self._done(touched)

    def forget(self, sensor_index) -> DirtyRegion:
        touched = []
        for s in np.unique(_check_index(len(self.sensors), sensor_index)).tolist():
            if self.windows[s]:
                while self.windows[s]:
                    self._pop(s)
                touched.append(s)
        return self._done(touched)


__all__ = ["FuzzyMap", "ReferenceFuzzyMap"]
