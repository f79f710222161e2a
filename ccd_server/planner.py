"""Incremental path planning on the 8-connected fine raster: D* Lite, plus A* as the reference.

Theory of operation
-------------------
Graph: raster points, 8-connected. The edge between neighbours a and b costs
``length * (weight[a] + weight[b]) / 2`` with ``length = res`` (orthogonal) or ``res * sqrt(2)``
(diagonal). No edge touches a lethal point, and a diagonal edge exists only when both points
orthogonally adjacent to it are non-lethal (no corner cutting). The graph is undirected.

:class:`IncrementalPlanner` is D* Lite (Koenig & Likhachev 2002, the optimised version of its
Fig. 4): it searches backwards from the goal, so ``g(s)`` is the cost from s to the goal, and the
robot's moving start only enters through the heuristic and the key modifier ``km``. Invariants
kept between calls:

- ``rhs(s) = min over neighbours s' of c(s, s') + g(s')`` for every s except the goal
  (``rhs(goal) = 0``), with the **current** costs;
- the priority queue holds exactly the locally inconsistent points (``g != rhs``), each with a
  key ``[min(g, rhs) + h(start, s) + km, min(g, rhs)]`` that is a lower bound of its current key.

:meth:`IncrementalPlanner.update` copies the new costs at the changed points, recomputes
``rhs`` of every point whose edges changed (the point and its 8 neighbours: the diagonals a
point guards against corner cutting join two of its orthogonal neighbours) and queues the ones
that became inconsistent; :meth:`IncrementalPlanner.plan` adds ``h(previous start, start)`` to
``km`` and runs ComputeShortestPath, which stops as soon as the start is consistent and no
queued key is smaller than the start's. The path is then read greedily: from the start, always
step to the neighbour minimising ``c + g``, preferring to keep the previous direction on ties.

Heuristic: octile distance times ``res * h_weight * (1 - 1e-9)``, with ``h_weight`` the
smallest weight ever seen (admissible and consistent). The tiny shrink matters: on plateaus of
equal weight the heuristic is exact, so a stale point and the start can have keys that tie in
real arithmetic, and rounding (a few ulp) would decide whether the stale point is processed
before the search stops; an unprocessed stale point on such a tie can trap the greedy path
read-out in a loop. Shrinking h turns every such tie into a strict inequality with a margin far
above rounding, which is exactly the order exact-arithmetic D* Lite uses. When an update brings
a smaller weight, ``h_weight`` is lowered and every queued key is recomputed (``km`` restarts
at 0); the same re-keying runs when ``km`` grows large, to keep rounding small.

The priority queue is a binary heap with lazy deletion: an entry is live only while its point
is queued with exactly that key; the heap is compacted when it fills up. All hot loops are
the numba ``@njit(cache=True)`` kernels below (state lives in flat numpy arrays owned by the
planner); the Python layer only validates and packages results.

Waypoints (:func:`waypoints`): the raster path is cut at its turning points, then turning points
are dropped greedily (string pulling) from the current anchor a: turning point ``t_k`` is dropped
when the straight segment from a to ``t_{k+1}`` (i) has a supercover (every raster point the
segment touches, both points at an exact corner crossing) with no lethal point and (ii) costs at
most ``(1 + cost_tolerance)`` times the raster path from a to ``t_{k+1}``, where the segment's
cost is its Euclidean length times the mean weight of its supercover points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numba import njit

from .errors import PlanningError
from .geometry import Grid

_H_SHRINK = 1.0 - 1e-9  # heuristic safety factor (module docstring, "Heuristic")
_KM_REKEY_STEPS = 1e6  # re-key when km exceeds this many minimal raster steps
WAYPOINT_COST_TOLERANCE = 0.05
"""A straight shortcut may cost this fraction more than the raster path it replaces."""

_DR = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)  # 8 directions, clockwise from up
_DC = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)

NoPathReason = Literal["start_lethal", "goal_lethal", "unreachable", "outside"]


@dataclass(frozen=True)
class Plan:
    """A path found.

    ``path_rc``: (k, 2) int64 raster (row, col) from start to goal, 8-connected.
    ``cost``: summed edge costs along ``path_rc`` (metres x weight).
    ``waypoints_rc``: (m, 2) int64, a subset of ``path_rc`` with the start and the goal.
    ``expanded``: points expanded by the search for this answer (benchmarks).
    """

    path_rc: np.ndarray
    cost: float
    waypoints_rc: np.ndarray
    expanded: int


@dataclass(frozen=True)
class NoPath:
    """No path: ``reason`` is 'start_lethal', 'goal_lethal', 'unreachable' or 'outside'."""

    reason: NoPathReason
    expanded: int = 0


# =============================================================================================
# numba kernels
# =============================================================================================


@njit(cache=True)
def _edge_cost(ra, ca, rb, cb, w, lethal, cols, res):
    """Cost of the edge between in-raster 8-neighbours a and b (inf when there is none)."""
    a = ra * cols + ca
    b = rb * cols + cb
    if lethal[a] or lethal[b]:
        return np.inf
    if ra != rb and ca != cb:
        if lethal[ra * cols + cb] or lethal[rb * cols + ca]:
            return np.inf
        return res * 1.4142135623730951 * (w[a] + w[b]) * 0.5
    return res * (w[a] + w[b]) * 0.5


@njit(cache=True)
def _octile(a, b, cols, scale):
    dr = abs(a // cols - b // cols)
    dc = abs(a % cols - b % cols)
    lo = min(dr, dc)
    hi = max(dr, dc)
    return scale * (hi + 0.41421356237309515 * lo)


@njit(cache=True)
def _heap_less(heap, i, j):
    return heap[i, 0] < heap[j, 0] or (heap[i, 0] == heap[j, 0] and heap[i, 1] < heap[j, 1])


@njit(cache=True)
def _heap_swap(heap, i, j):
    for k in range(3):
        t = heap[i, k]
        heap[i, k] = heap[j, k]
        heap[j, k] = t


@njit(cache=True)
def _sift_up(heap, i):
    while i > 0:
        p = (i - 1) >> 1
        if _heap_less(heap, i, p):
            _heap_swap(heap, i, p)
            i = p
        else:
            break


@njit(cache=True)
def _sift_down(heap, i, size):
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        m = left
        if left + 1 < size and _heap_less(heap, left + 1, left):
            m = left + 1
        if _heap_less(heap, m, i):
            _heap_swap(heap, i, m)
            i = m
        else:
            break


@njit(cache=True)
def _heap_push(heap, size, k1, k2, node):
    """Push; returns the (possibly reallocated) heap. The caller increments its size."""
    if size >= heap.shape[0]:
        bigger = np.empty((2 * heap.shape[0], 3))
        bigger[:size] = heap[:size]
        heap = bigger
    heap[size, 0] = k1
    heap[size, 1] = k2
    heap[size, 2] = node
    _sift_up(heap, size)
    return heap


@njit(cache=True)
def _heap_pop(heap, size):
    """Drop the root; returns the new size."""
    size -= 1
    if size > 0:
        for k in range(3):
            heap[0, k] = heap[size, k]
        _sift_down(heap, 0, size)
    return size


@njit(cache=True)
def _live(heap, i, inq, k1s, k2s):
    n = int(heap[i, 2])
    return inq[n] == 1 and k1s[n] == heap[i, 0] and k2s[n] == heap[i, 1]


@njit(cache=True)
def _rebuild(heap, size, inq, k1s, k2s):
    """Keep only live entries and re-heapify; returns the new size."""
    m = 0
    for i in range(size):
        if _live(heap, i, inq, k1s, k2s):
            for k in range(3):
                heap[m, k] = heap[i, k]
            m += 1
    for i in range(m // 2 - 1, -1, -1):
        _sift_down(heap, i, m)
    return m


@njit(cache=True)
def _queue_put(heap, ist, inq, k1s, k2s, node, k1, k2):
    """Queue ``node`` with key (k1, k2) (insert or update). ist[0] is the heap size."""
    if inq[node] == 1 and k1s[node] == k1 and k2s[node] == k2:
        return heap
    inq[node] = 1
    k1s[node] = k1
    k2s[node] = k2
    size = ist[0]
    if size >= heap.shape[0]:  # full: drop dead entries first, grow only if still crowded
        size = _rebuild(heap, size, inq, k1s, k2s)
        if size > heap.shape[0] // 2:
            bigger = np.empty((2 * heap.shape[0], 3))
            bigger[:size] = heap[:size]
            heap = bigger
    heap = _heap_push(heap, size, k1, k2, node)
    ist[0] = size + 1
    return heap


# ---- D* Lite -------------------------------------------------------------------------------
# ist: [heap size, start, goal, rows, cols]   fst: [km, h scale (res * h_weight), res]


@njit(cache=True)
def _update_vertex(u, g, rhs, k1s, k2s, inq, heap, ist, fst):
    if g[u] != rhs[u]:
        m = min(g[u], rhs[u])
        k1 = m + _octile(ist[1], u, ist[4], fst[1]) + fst[0]
        heap = _queue_put(heap, ist, inq, k1s, k2s, u, k1, m)
    else:
        inq[u] = 0
    return heap


@njit(cache=True)
def _best_rhs(u, g, w, lethal, rows, cols, res):
    ru = u // cols
    cu = u % cols
    best = np.inf
    if lethal[u]:
        return best
    for d in range(8):
        rv = ru + _DR[d]
        cv = cu + _DC[d]
        if rv < 0 or rv >= rows or cv < 0 or cv >= cols:
            continue
        v = rv * cols + cv
        if g[v] == np.inf:
            continue
        c = _edge_cost(ru, cu, rv, cv, w, lethal, cols, res)
        if c + g[v] < best:
            best = c + g[v]
    return best


@njit(cache=True)
def _dsl_init(g, rhs, k1s, k2s, inq, heap, ist, fst):
    g[:] = np.inf
    rhs[:] = np.inf
    inq[:] = 0
    ist[0] = 0
    fst[0] = 0.0
    goal = ist[2]
    rhs[goal] = 0.0
    return _update_vertex(goal, g, rhs, k1s, k2s, inq, heap, ist, fst)


@njit(cache=True)
def _dsl_touch(changed, g, rhs, k1s, k2s, inq, heap, ist, fst, w, lethal, mark):
    """Costs changed at ``changed``: fix rhs of the points whose edges changed, queue them."""
    rows = ist[3]
    cols = ist[4]
    goal = ist[2]
    res = fst[2]
    touched = np.empty(9 * len(changed), dtype=np.int64)
    n = 0
    for p in changed:
        rp = p // cols
        cp = p % cols
        for d in range(-1, 8):
            if d < 0:
                r = rp
                c = cp
            else:
                r = rp + _DR[d]
                c = cp + _DC[d]
            if r < 0 or r >= rows or c < 0 or c >= cols:
                continue
            u = r * cols + c
            if mark[u] == 0:
                mark[u] = 1
                touched[n] = u
                n += 1
    for i in range(n):
        u = touched[i]
        mark[u] = 0
        if u != goal:
            rhs[u] = _best_rhs(u, g, w, lethal, rows, cols, res)
        heap = _update_vertex(u, g, rhs, k1s, k2s, inq, heap, ist, fst)
    return heap


@njit(cache=True)
def _dsl_rekey(g, rhs, k1s, k2s, inq, heap, ist, fst):
    """Recompute every queued key with the current start and heuristic (km back to 0)."""
    fst[0] = 0.0
    size = 0
    cols = ist[4]
    for u in range(len(inq)):
        if inq[u] == 1:
            m = min(g[u], rhs[u])
            k1s[u] = m + _octile(ist[1], u, cols, fst[1])
            k2s[u] = m
            if size >= heap.shape[0]:
                bigger = np.empty((2 * heap.shape[0], 3))
                bigger[:size] = heap[:size]
                heap = bigger
            heap[size, 0] = k1s[u]
            heap[size, 1] = m
            heap[size, 2] = u
            size += 1
    for i in range(size // 2 - 1, -1, -1):
        _sift_down(heap, i, size)
    ist[0] = size
    return heap


@njit(cache=True)
def _dsl_compute(g, rhs, k1s, k2s, inq, heap, ist, fst, w, lethal):
    """ComputeShortestPath (optimised D* Lite). Returns (heap, points expanded)."""
    rows = ist[3]
    cols = ist[4]
    goal = ist[2]
    res = fst[2]
    expanded = 0
    while True:
        while ist[0] > 0 and not _live(heap, 0, inq, k1s, k2s):
            ist[0] = _heap_pop(heap, ist[0])
        start = ist[1]
        ms = min(g[start], rhs[start])
        ks1 = ms + fst[0]  # h(start, start) = 0
        if ist[0] == 0:
            break
        t1 = heap[0, 0]
        t2 = heap[0, 1]
        if not (t1 < ks1 or (t1 == ks1 and t2 < ms) or rhs[start] > g[start]):
            break
        u = int(heap[0, 2])
        mu = min(g[u], rhs[u])
        n1 = mu + _octile(start, u, cols, fst[1]) + fst[0]
        if t1 < n1 or (t1 == n1 and t2 < mu):
            ist[0] = _heap_pop(heap, ist[0])
            inq[u] = 0
            heap = _queue_put(heap, ist, inq, k1s, k2s, u, n1, mu)
            continue
        expanded += 1
        ru = u // cols
        cu = u % cols
        if g[u] > rhs[u]:
            g[u] = rhs[u]
            ist[0] = _heap_pop(heap, ist[0])
            inq[u] = 0
            for d in range(8):
                rs = ru + _DR[d]
                cs = cu + _DC[d]
                if rs < 0 or rs >= rows or cs < 0 or cs >= cols:
                    continue
                s = rs * cols + cs
                if s == goal:
                    continue
                c = _edge_cost(rs, cs, ru, cu, w, lethal, cols, res)
                if c + g[u] < rhs[s]:
                    rhs[s] = c + g[u]
                    heap = _update_vertex(s, g, rhs, k1s, k2s, inq, heap, ist, fst)
        else:
            g_old = g[u]
            g[u] = np.inf
            for d in range(8):
                rs = ru + _DR[d]
                cs = cu + _DC[d]
                if rs < 0 or rs >= rows or cs < 0 or cs >= cols:
                    continue
                s = rs * cols + cs
                if s == goal:
                    continue
                c = _edge_cost(rs, cs, ru, cu, w, lethal, cols, res)
                if c != np.inf and rhs[s] == c + g_old:  # s relied on u: recompute it
                    rhs[s] = _best_rhs(s, g, w, lethal, rows, cols, res)
                    heap = _update_vertex(s, g, rhs, k1s, k2s, inq, heap, ist, fst)
            heap = _update_vertex(u, g, rhs, k1s, k2s, inq, heap, ist, fst)
    return heap, expanded


@njit(cache=True)
def _extract(g, w, lethal, start, goal, rows, cols, res):
    """Greedy descent of c + g from start. Returns (flat path, cost, ok)."""
    path = np.empty(min(rows * cols, 1024), dtype=np.int64)
    path[0] = start
    k = 1
    cost = 0.0
    cur = start
    prev_d = -1
    while cur != goal:
        if k >= rows * cols:  # longer than the raster: a loop
            return path[:k], cost, False
        if k >= len(path):
            bigger = np.empty(min(rows * cols, 2 * len(path)), dtype=np.int64)
            bigger[:k] = path[:k]
            path = bigger
        rc = cur // cols
        cc = cur % cols
        best = np.inf
        best_c = np.inf
        best_d = -1
        for d in range(8):
            rv = rc + _DR[d]
            cv = cc + _DC[d]
            if rv < 0 or rv >= rows or cv < 0 or cv >= cols:
                continue
            v = rv * cols + cv
            if g[v] == np.inf:
                continue
            c = _edge_cost(rc, cc, rv, cv, w, lethal, cols, res)
            val = c + g[v]
            if val < best or (val == best and d == prev_d):
                best = val
                best_c = c
                best_d = d
        if best_d < 0 or best == np.inf:
            return path[:k], cost, False
        cost += best_c
        cur = (rc + _DR[best_d]) * cols + cc + _DC[best_d]
        prev_d = best_d
        path[k] = cur
        k += 1
    return path[:k].copy(), cost, True


# ---- A* ------------------------------------------------------------------------------------


@njit(cache=True)
def _astar(w, lethal, start, goal, rows, cols, res, hscale):
    """Plain A* from scratch. Returns (flat path, cost, expanded, found)."""
    n = rows * cols
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.uint8)
    heap = np.empty((1024, 3))
    size = 0
    g[start] = 0.0
    heap = _heap_push(heap, size, _octile(start, goal, cols, hscale), 0.0, start)
    size += 1
    expanded = 0
    found = False
    while size > 0:
        u = int(heap[0, 2])
        size = _heap_pop(heap, size)
        if closed[u]:
            continue
        closed[u] = 1
        expanded += 1
        if u == goal:
            found = True
            break
        ru = u // cols
        cu = u % cols
        for d in range(8):
            rv = ru + _DR[d]
            cv = cu + _DC[d]
            if rv < 0 or rv >= rows or cv < 0 or cv >= cols:
                continue
            v = rv * cols + cv
            if closed[v]:
                continue
            c = _edge_cost(ru, cu, rv, cv, w, lethal, cols, res)
            if c == np.inf:
                continue
            gv = g[u] + c
            if gv < g[v]:
                g[v] = gv
                parent[v] = u
                h = _octile(v, goal, cols, hscale)
                heap = _heap_push(heap, size, gv + h, h, v)
                size += 1
    if not found:
        return np.empty(0, dtype=np.int64), np.inf, expanded, False
    k = 1
    v = goal
    while v != start:
        v = parent[v]
        k += 1
    path = np.empty(k, dtype=np.int64)
    v = goal
    for i in range(k - 1, -1, -1):
        path[i] = v
        v = parent[v]
    return path, g[goal], expanded, True


# ---- waypoints -----------------------------------------------------------------------------


@njit(cache=True)
def _segment(r0, c0, r1, c1, w, lethal, cols):
    """Supercover walk from point (r0, c0) to (r1, c1): (touches a lethal point, mean weight)."""
    nr = abs(r1 - r0)
    nc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    r = r0
    c = c0
    total = w[r * cols + c]
    count = 1
    if lethal[r * cols + c]:
        return True, 0.0
    ir = 0
    ic = 0
    while ir < nr or ic < nc:
        dec = (1 + 2 * ic) * nr - (1 + 2 * ir) * nc
        if dec == 0:  # exactly through a corner: both side points are touched
            a = (r + sr) * cols + c
            b = r * cols + c + sc
            if lethal[a] or lethal[b]:
                return True, 0.0
            total += w[a] + w[b]
            count += 2
            r += sr
            c += sc
            ir += 1
            ic += 1
        elif dec < 0:
            c += sc
            ic += 1
        else:
            r += sr
            ir += 1
        p = r * cols + c
        if lethal[p]:
            return True, 0.0
        total += w[p]
        count += 1
    return False, total / count


@njit(cache=True)
def _waypoints(path, w, lethal, cols, res, tol):
    """Indices into ``path`` of the kept waypoints (see the module docstring)."""
    k = len(path)
    prefix = np.zeros(k)
    for i in range(1, k):
        prefix[i] = prefix[i - 1] + _edge_cost(path[i - 1] // cols, path[i - 1] % cols,
                                               path[i] // cols, path[i] % cols, w, lethal, cols, res)
    turns = np.empty(k, dtype=np.int64)
    nt = 0
    turns[nt] = 0
    nt += 1
    for i in range(1, k - 1):
        a0 = path[i - 1]
        a1 = path[i]
        a2 = path[i + 1]
        if (a1 // cols - a0 // cols != a2 // cols - a1 // cols
                or a1 % cols - a0 % cols != a2 % cols - a1 % cols):
            turns[nt] = i
            nt += 1
    if k > 1:
        turns[nt] = k - 1
        nt += 1
    keep = np.empty(nt, dtype=np.int64)
    nk = 0
    keep[nk] = 0
    nk += 1
    a = 0
    t = 1
    while t < nt - 1:
        ia = turns[a]
        ib = turns[t + 1]
        ra = path[ia] // cols
        ca = path[ia] % cols
        rb = path[ib] // cols
        cb = path[ib] % cols
        hit, mean_w = _segment(ra, ca, rb, cb, w, lethal, cols)
        length = res * np.sqrt(float((rb - ra) ** 2 + (cb - ca) ** 2))
        if hit or length * mean_w > (1.0 + tol) * (prefix[ib] - prefix[ia]):
            keep[nk] = turns[t]
            nk += 1
            a = t
        t += 1
    if nt > 1:
        keep[nk] = turns[nt - 1]
        nk += 1
    return keep[:nk].copy()


# =============================================================================================
# Python layer
# =============================================================================================


def _writable(a: np.ndarray, dtype) -> np.ndarray:
    """C-contiguous, writable array (numba compiles read-only arrays as a separate type)."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return a if a.flags.writeable else a.copy()


def _as_flat(weight: np.ndarray, lethal: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    weight = _writable(weight, np.float64)
    lethal = _writable(lethal, bool)
    if weight.ndim != 2 or weight.shape != lethal.shape:
        raise ValueError(f"weight and lethal must be 2-D of one shape, got {weight.shape}, {lethal.shape}")
    if not np.all(np.isfinite(weight)) or np.any(weight <= 0):
        raise ValueError("weights must be finite and > 0")
    return weight.ravel(), lethal.ravel(), (weight.shape[0], weight.shape[1])


def _inside(rc, shape) -> bool:
    return 0 <= rc[0] < shape[0] and 0 <= rc[1] < shape[1]


def waypoints(path_rc: np.ndarray, weight: np.ndarray, lethal: np.ndarray, resolution_m: float = 1.0,
              cost_tolerance: float = WAYPOINT_COST_TOLERANCE) -> np.ndarray:
    """Turning points of a raster path kept by the shortcut rule (module docstring).

    Parameters
    ----------
    path_rc : np.ndarray
        (k, 2) int raster path, 8-connected, k >= 1.
    weight, lethal : np.ndarray
        The costs the path was planned on, shape (rows, cols).
    resolution_m : float
        Raster spacing, metres.
    cost_tolerance : float
        Allowed relative cost increase of a shortcut.

    Returns
    -------
    np.ndarray
        (m, 2) int64 rows of ``path_rc``, first the start, last the goal.
    """
    cols = weight.shape[1]
    flat = (path_rc[:, 0] * cols + path_rc[:, 1]).astype(np.int64)
    keep = _waypoints(flat, _writable(weight, np.float64).ravel(), _writable(lethal, bool).ravel(),
                      cols, float(resolution_m), float(cost_tolerance))
    return np.asarray(path_rc, dtype=np.int64)[keep]


def _make_plan(flat_path, cost, expanded, w, lethal, shape, res, tol) -> Plan:
    cols = shape[1]
    path_rc = np.stack([flat_path // cols, flat_path % cols], axis=1).astype(np.int64)
    keep = _waypoints(flat_path, w, lethal, cols, res, tol)
    return Plan(path_rc=path_rc, cost=float(cost), waypoints_rc=path_rc[keep], expanded=int(expanded))


def astar(weight: np.ndarray, lethal: np.ndarray, start_rc: tuple[int, int], goal_rc: tuple[int, int],
          resolution_m: float = 1.0, cost_tolerance: float = WAYPOINT_COST_TOLERANCE) -> Plan | NoPath:
    """Plain A* from scratch on the same graph as :class:`IncrementalPlanner` (the reference).

    Parameters
    ----------
    weight : np.ndarray
        (rows, cols) float64 node weights, > 0.
    lethal : np.ndarray
        (rows, cols) bool.
    start_rc, goal_rc : (int, int)
        Raster (row, col), row 0 = top.
    resolution_m : float
        Raster spacing, metres (edge lengths).
    """
    w, leth, shape = _as_flat(weight, lethal)
    start_rc = (int(start_rc[0]), int(start_rc[1]))
    goal_rc = (int(goal_rc[0]), int(goal_rc[1]))
    if not (_inside(start_rc, shape) and _inside(goal_rc, shape)):
        return NoPath("outside")
    s = start_rc[0] * shape[1] + start_rc[1]
    t = goal_rc[0] * shape[1] + goal_rc[1]
    if leth[s]:
        return NoPath("start_lethal")
    if leth[t]:
        return NoPath("goal_lethal")
    hscale = float(resolution_m) * float(w.min())
    path, cost, expanded, found = _astar(w, leth, s, t, shape[0], shape[1], float(resolution_m), hscale)
    if not found:
        return NoPath("unreachable", int(expanded))
    return _make_plan(path, cost, expanded, w, leth, shape, float(resolution_m), cost_tolerance)


class IncrementalPlanner:
    """D* Lite towards one fixed goal, with a moving start and changing costs.

    Parameters
    ----------
    weight : np.ndarray
        (rows, cols) float64 node weights, finite and > 0 (copied).
    lethal : np.ndarray
        (rows, cols) bool (copied).
    goal_rc : (int, int)
        Raster (row, col) of the goal, row 0 = top. A new goal needs a new planner.
    resolution_m : float
        Raster spacing, metres: costs are metres x weight.
    cost_tolerance : float
        Waypoint shortcut tolerance (:func:`waypoints`).
    """

    def __init__(self, weight: np.ndarray, lethal: np.ndarray, goal_rc: tuple[int, int], *,
                 resolution_m: float = 1.0, cost_tolerance: float = WAYPOINT_COST_TOLERANCE) -> None:
        w, leth, shape = _as_flat(weight, lethal)
        self.shape = shape
        self.resolution_m = float(resolution_m)
        self.cost_tolerance = float(cost_tolerance)
        self.goal_rc = (int(goal_rc[0]), int(goal_rc[1]))
        self._w = w.copy()
        self._lethal = leth.copy()
        self._h_weight = float(w.min())
        n = shape[0] * shape[1]
        self._g = np.empty(n)
        self._rhs = np.empty(n)
        self._k1 = np.empty(n)
        self._k2 = np.empty(n)
        self._inq = np.zeros(n, dtype=np.uint8)
        self._mark = np.zeros(n, dtype=np.uint8)
        self._heap = np.empty((4096, 3))
        goal = self.goal_rc[0] * shape[1] + self.goal_rc[1] if _inside(self.goal_rc, shape) else -1
        self._ist = np.array([0, -1, goal, shape[0], shape[1]], dtype=np.int64)
        self._fst = np.array([0.0, self._h_scale(), self.resolution_m])
        self._initialised = False
        self.resets = 0
        """How many times the search was restarted from scratch (a safety net; expected 0)."""

    def _h_scale(self) -> float:
        return self.resolution_m * self._h_weight * _H_SHRINK

    def _rekey(self) -> None:
        self._heap = _dsl_rekey(self._g, self._rhs, self._k1, self._k2, self._inq, self._heap,
                                self._ist, self._fst)

    @property
    def h_weight(self) -> float:
        """The heuristic's weight (smallest weight seen so far)."""
        return self._h_weight

    def update(self, changed_flat_indices: np.ndarray, weight: np.ndarray, lethal: np.ndarray) -> None:
        """Costs changed at these flat (row-major) points: take their new values, repair lazily.

        Parameters
        ----------
        changed_flat_indices : array_like
            (k,) int flat indices (e.g. from :meth:`ccd_server.costmap.CostField.update`).
            Points not listed are assumed unchanged.
        weight, lethal : np.ndarray
            The new full cost arrays, shape (rows, cols); only the listed points are read.
        """
        idx = np.unique(np.asarray(changed_flat_indices, dtype=np.int64).ravel())
        n = self.shape[0] * self.shape[1]
        if idx.size and (idx[0] < 0 or idx[-1] >= n):
            raise ValueError("changed index outside the raster")
        if idx.size == 0:
            return
        new_w = np.asarray(weight, dtype=np.float64).reshape(-1)[idx]
        if not np.all(np.isfinite(new_w)) or np.any(new_w <= 0):
            raise ValueError("weights must be finite and > 0")
        self._w[idx] = new_w
        self._lethal[idx] = np.asarray(lethal, dtype=bool).reshape(-1)[idx]
        lowest = float(new_w.min())
        if not self._initialised:
            self._h_weight = min(self._h_weight, lowest)
            self._fst[1] = self._h_scale()
            return
        self._heap = _dsl_touch(idx, self._g, self._rhs, self._k1, self._k2, self._inq, self._heap,
                                self._ist, self._fst, self._w, self._lethal, self._mark)
        if lowest < self._h_weight:
            self._h_weight = lowest
            self._fst[1] = self._h_scale()
            self._rekey()

    def _reset(self, start: int) -> None:
        self._ist[1] = start
        self._heap = _dsl_init(self._g, self._rhs, self._k1, self._k2, self._inq, self._heap,
                               self._ist, self._fst)
        self._initialised = True

    def plan(self, start_rc: tuple[int, int]) -> Plan | NoPath:
        """Best path from ``start_rc`` (raster row, col) to the goal with the current costs."""
        start_rc = (int(start_rc[0]), int(start_rc[1]))
        if not (_inside(start_rc, self.shape) and self._ist[2] >= 0):
            return NoPath("outside")
        cols = self.shape[1]
        start = start_rc[0] * cols + start_rc[1]
        goal = int(self._ist[2])
        if not self._initialised:
            self._reset(start)
        elif start != self._ist[1]:
            self._fst[0] += _octile(int(self._ist[1]), start, cols, float(self._fst[1]))
            self._ist[1] = start
            if self._fst[0] > _KM_REKEY_STEPS * self._fst[1]:
                self._rekey()
        if self._lethal[start]:
            return NoPath("start_lethal")
        if self._lethal[goal]:
            return NoPath("goal_lethal")
        expanded = 0
        for attempt in range(2):
            self._heap, e = _dsl_compute(self._g, self._rhs, self._k1, self._k2, self._inq, self._heap,
                                         self._ist, self._fst, self._w, self._lethal)
            expanded += int(e)
            if start == goal:
                path, cost, ok = np.array([start], dtype=np.int64), 0.0, True
            elif min(self._g[start], self._rhs[start]) == np.inf:
                return NoPath("unreachable", expanded)
            else:
                path, cost, ok = _extract(self._g, self._w, self._lethal, start, goal,
                                          self.shape[0], cols, self.resolution_m)
            if ok:
                return _make_plan(path, cost, expanded, self._w, self._lethal, self.shape,
                                  self.resolution_m, self.cost_tolerance)
            self.resets += 1  # numerically stuck descent: restart the search from scratch
            self._reset(start)
        raise PlanningError("D* Lite path extraction failed twice")

    def cost_to_goal(self, rc: tuple[int, int]) -> float:
        """Current g value of a point (inf where unknown or unreachable); for diagnostics."""
        if not self._initialised:
            return float("inf")
        return float(self._g[int(rc[0]) * self.shape[1] + int(rc[1])])


# ---- world conversions ---------------------------------------------------------------------


def rc_to_xy(grid: Grid, rc: np.ndarray) -> np.ndarray:
    """World (x, y) metres of raster points: (k, 2) int (row, col) -> (k, 2) float64."""
    rc = np.asarray(rc).reshape(-1, 2)
    x, y = grid.point_xy(rc[:, 0], rc[:, 1])
    return np.stack([np.asarray(x, dtype=float), np.asarray(y, dtype=float)], axis=1)


def xy_to_rc(grid: Grid, x_m: float, y_m: float) -> tuple[int, int]:
    """Raster (row, col) of the point nearest world (x, y), clipped into the raster."""
    r, c = grid.point_index(x_m, y_m)
    return int(r), int(c)


__all__ = ["Plan", "NoPath", "IncrementalPlanner", "astar", "waypoints", "rc_to_xy", "xy_to_rc",
           "WAYPOINT_COST_TOLERANCE"]
