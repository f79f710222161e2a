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

The priority queue is an indexed binary heap: each queued point has exactly one slot, holding
its key, and the planner knows every point's slot, so a key changes in place (sift up or down)
and a point that turns consistent leaves at once; the heap never holds more slots than points.
The state lives on the raster padded by one never-passable point on each side, in flat numpy
arrays owned by the planner; a lethal point stores weight inf, so neighbour loops need neither
bounds checks nor a separate lethal lookup. A point that turns lethal has no edges, so no rhs
depends on its g: :meth:`IncrementalPlanner.update` sets its g and rhs to inf at once (it is
consistent, and the search does not have to expand it). All hot loops are the numba
``@njit(cache=True)`` kernels below (D* Lite's in one function, ``_dsl_run``: see the note above
it); the Python layer only validates and packages results.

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

from wsn_common.errors import PlanningError
from wsn_common.geometry import Grid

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


# ---- D* Lite -------------------------------------------------------------------------------
# The planner's state lives on the raster padded by one point on every side (``cp = cols + 2``
# points per row; padded flat index ``(r + 1) * cp + c + 1``). The border points are never
# passable, so neighbour loops need no bounds checks. ``wl`` is the weight of a passable point and
# inf at a lethal or border point: an edge touching a lethal point costs inf by itself.
# The priority queue is an indexed binary heap (``hk1``, ``hk2``, ``hn``: keys and point of each
# slot; ``pos``: a point's slot or -1): every queued point is in it exactly once, with its key.
# ist: [heap size, start, goal, rows, cols, cp, start's padded row, start's padded col]
# fst: [km, h scale (res * h_weight), res]
#
# All D* Lite operations are one compiled function, ``_dsl_run``, whose helpers (heap moves,
# UpdateVertex, the rhs minimum) are closures over its arrays: numba inlines them with no
# reference counting. The same helpers as separate @njit functions taking the arrays as
# arguments cost ~30-60 ns per call in array reference counts (atomic increments), several times
# the work of a typical call; the search makes thousands of such calls per repair.

_OP_INIT, _OP_REKEY, _OP_TOUCH, _OP_COMPUTE = 0, 1, 2, 3


@njit(cache=True)
def _dsl_run(op, changed, weight, lethal, repair, g, rhs, hk1, hk2, hn, pos, ist, fst, wl, leth, mark):
    """One D* Lite operation on the planner's state. Returns (status, lowest weight, expanded).

    - ``_OP_INIT``: forget every g, rhs and queue entry; queue the goal.
    - ``_OP_REKEY``: recompute every queued key with the current start and heuristic (km = 0).
    - ``_OP_TOUCH``: costs changed at ``changed`` (unpadded flat indices into ``weight``,
      ``lethal``). Validates first (nothing is written when it fails; status 1: an index outside
      the raster, 2: a weight not finite and > 0), then copies the new costs (lowest: the
      smallest new weight) and, when ``repair``, recomputes rhs of every point whose edges
      changed (the 3 x 3 neighbourhood of each changed point) and queues the inconsistent ones.
      A point that turned lethal is set to g = rhs = inf (no rhs depends on it).
    - ``_OP_COMPUTE``: ComputeShortestPath (optimised D* Lite); expanded: points expanded.
    """
    rows = ist[3]
    cols = ist[4]
    cp = ist[5]
    goal = ist[2]
    res = fst[2]
    rd = res * 1.4142135623730951
    inf = np.inf

    def hp_up(i):  # move slot i towards the root until its parent's key is not larger
        k1 = hk1[i]
        k2 = hk2[i]
        n = hn[i]
        while i > 0:
            p = (i - 1) >> 1
            p1 = hk1[p]
            if k1 < p1 or (k1 == p1 and k2 < hk2[p]):
                hk1[i] = p1
                hk2[i] = hk2[p]
                hn[i] = hn[p]
                pos[hn[i]] = i
                i = p
            else:
                break
        hk1[i] = k1
        hk2[i] = k2
        hn[i] = n
        pos[n] = i

    def hp_down(i, size):  # move slot i towards the leaves until no child's key is smaller
        k1 = hk1[i]
        k2 = hk2[i]
        n = hn[i]
        while True:
            m = 2 * i + 1
            if m >= size:
                break
            m1 = hk1[m]
            m2 = hk2[m]
            if m + 1 < size:
                r1 = hk1[m + 1]
                if r1 < m1 or (r1 == m1 and hk2[m + 1] < m2):
                    m += 1
                    m1 = r1
                    m2 = hk2[m]
            if m1 < k1 or (m1 == k1 and m2 < k2):
                hk1[i] = m1
                hk2[i] = m2
                hn[i] = hn[m]
                pos[hn[i]] = i
                i = m
            else:
                break
        hk1[i] = k1
        hk2[i] = k2
        hn[i] = n
        pos[n] = i

    def q_set(u, k1, k2):  # queue u with key (k1, k2): insert, or move it to its new key
        i = pos[u]
        if i < 0:
            i = ist[0]
            ist[0] = i + 1
            hk1[i] = k1
            hk2[i] = k2
            hn[i] = u
            hp_up(i)
        else:
            o1 = hk1[i]
            o2 = hk2[i]
            if k1 != o1 or k2 != o2:
                hk1[i] = k1
                hk2[i] = k2
                if k1 < o1 or (k1 == o1 and k2 < o2):
                    hp_up(i)
                else:
                    hp_down(i, ist[0])

    def q_remove(u):  # take the queued point u out of the queue
        i = pos[u]
        pos[u] = -1
        size = ist[0] - 1
        ist[0] = size
        if i != size:
            hk1[i] = hk1[size]
            hk2[i] = hk2[size]
            hn[i] = hn[size]
            pos[hn[i]] = i
            p = (i - 1) >> 1
            if i > 0 and (hk1[i] < hk1[p] or (hk1[i] == hk1[p] and hk2[i] < hk2[p])):
                hp_up(i)
            else:
                hp_down(i, size)

    def h_start(r, c):  # octile heuristic between padded (r, c) and the start
        dr = abs(r - ist[6])
        dc = abs(c - ist[7])
        if dr < dc:
            return fst[1] * (dc + 0.41421356237309515 * dr)
        return fst[1] * (dr + 0.41421356237309515 * dc)

    def update_vertex(u, r, c):  # queue u (padded (r, c)) with its key if inconsistent, else unqueue
        gu = g[u]
        hu = rhs[u]
        if gu != hu:
            m = min(gu, hu)
            q_set(u, m + h_start(r, c) + fst[0], m)
        elif pos[u] >= 0:
            q_remove(u)

    def edge(u, wu, d):  # c(u, neighbour d) for u of weight wu; inf when there is no edge
        ws = wl[u + _DR[d] * cp + _DC[d]]
        if ws == inf:
            return inf
        if d & 1:  # diagonal: both side points must be passable
            if wl[u + _DR[d] * cp] == inf or wl[u + _DC[d]] == inf:
                return inf
            return rd * (ws + wu) * 0.5
        return res * (ws + wu) * 0.5

    def best_rhs(u):  # min over neighbours v of c(u, v) + g(v) (inf for a lethal u)
        wu = wl[u]
        best = inf
        if wu != inf:
            for d in range(8):
                gv = g[u + _DR[d] * cp + _DC[d]]
                if gv == inf:
                    continue
                x = edge(u, wu, d) + gv
                if x < best:
                    best = x
        return best

    if op == _OP_INIT:
        g[:] = inf
        rhs[:] = inf
        pos[:] = -1
        ist[0] = 0
        fst[0] = 0.0
        rhs[goal] = 0.0
        r = goal // cp
        update_vertex(goal, r, goal - r * cp)
        return 0, 0.0, 0

    if op == _OP_REKEY:
        fst[0] = 0.0
        size = ist[0]
        for i in range(size):
            u = hn[i]
            m = min(g[u], rhs[u])
            r = u // cp
            hk1[i] = m + h_start(r, u - r * cp)
            hk2[i] = m
        for i in range(size // 2 - 1, -1, -1):
            hp_down(i, size)
        return 0, 0.0, 0

    if op == _OP_TOUCH:
        n = rows * cols
        lowest = inf
        for p in changed:
            if p < 0 or p >= n:
                return 1, lowest, 0
            x = weight[p]
            if not (x > 0.0 and x < inf):
                return 2, lowest, 0
            if x < lowest:
                lowest = x
        m = len(changed)
        touched = np.empty(9 * m, dtype=np.int64)
        tr = np.empty(9 * m, dtype=np.int64)  # padded row and column of each touched point
        tc = np.empty(9 * m, dtype=np.int64)
        k = 0
        for p in changed:
            r = p // cols
            c = p - r * cols
            q = (r + 1) * cp + c + 1
            leth[q] = lethal[p]
            wl[q] = inf if lethal[p] else weight[p]
            if not repair:
                continue
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    u = q + dr * cp + dc
                    if mark[u] == 0:
                        mark[u] = 1
                        touched[k] = u
                        tr[k] = r + 1 + dr
                        tc[k] = c + 1 + dc
                        k += 1
        for i in range(k):
            u = touched[i]
            mark[u] = 0
            r = tr[i]
            c = tc[i]
            if r == 0 or r > rows or c == 0 or c > cols:  # border: never passable, never queued
                continue
            if u != goal:
                if wl[u] == inf:  # lethal: no edges, so no rhs depends on g(u): consistent at inf
                    g[u] = inf
                    rhs[u] = inf
                else:
                    rhs[u] = best_rhs(u)
            update_vertex(u, r, c)
        return 0, lowest, 0

    # _OP_COMPUTE
    start = ist[1]
    expanded = 0
    while ist[0] > 0:
        gs = g[start]
        hs = rhs[start]
        ms = min(gs, hs)
        ks1 = ms + fst[0]  # h(start, start) = 0
        t1 = hk1[0]
        t2 = hk2[0]
        if not (t1 < ks1 or (t1 == ks1 and t2 < ms) or hs > gs):
            break
        u = hn[0]
        ru = u // cp
        cu = u - ru * cp
        gu = g[u]
        hu = rhs[u]
        mu = min(gu, hu)
        n1 = mu + h_start(ru, cu) + fst[0]
        if t1 < n1 or (t1 == n1 and t2 < mu):  # the key was a lower bound: re-key in place
            hk1[0] = n1
            hk2[0] = mu
            hp_down(0, ist[0])
            continue
        expanded += 1
        wu = wl[u]
        if gu > hu:  # overconsistent: g drops to rhs, neighbours may now go through u
            g[u] = hu
            q_remove(u)
            for d in range(8):
                s = u + _DR[d] * cp + _DC[d]
                c = edge(u, wu, d)
                if c == inf or s == goal:
                    continue
                x = c + hu
                if x < rhs[s]:
                    rhs[s] = x
                    update_vertex(s, ru + _DR[d], cu + _DC[d])
        else:  # underconsistent: g goes to inf, the neighbours that relied on u look again
            g[u] = inf
            if wu != inf:
                for d in range(8):
                    s = u + _DR[d] * cp + _DC[d]
                    c = edge(u, wu, d)
                    if c == inf or s == goal:
                        continue
                    x = c + gu
                    if rhs[s] == x:
                        rhs[s] = best_rhs(s)
                        update_vertex(s, ru + _DR[d], cu + _DC[d])
            update_vertex(u, ru, cu)
    return 0, 0.0, expanded


def _read_only(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


_NO_INDEX = np.empty(0, dtype=np.int64)
_NO_WEIGHT = _read_only(np.empty(0))
_NO_FLAG = _read_only(np.empty(0, dtype=bool))


def _dsl_touch(changed, weight, lethal, repair, g, rhs, hk1, hk2, hn, pos, ist, fst, wl, leth, mark):
    """``_dsl_run(_OP_TOUCH)``: returns (status, lowest new weight)."""
    status, lowest, _ = _dsl_run(_OP_TOUCH, changed, weight, lethal, repair, g, rhs, hk1, hk2, hn, pos,
                                 ist, fst, wl, leth, mark)
    return status, lowest


def _dsl_compute(g, rhs, hk1, hk2, hn, pos, ist, fst, wl, leth, mark):
    """``_dsl_run(_OP_COMPUTE)``: returns the number of points expanded."""
    return _dsl_run(_OP_COMPUTE, _NO_INDEX, _NO_WEIGHT, _NO_FLAG, True, g, rhs, hk1, hk2, hn, pos, ist, fst,
                    wl, leth, mark)[2]


@njit(cache=True)
def _extract(g, wl, start, goal, rows, cols, res):
    """Greedy descent of c + g from padded start to padded goal.

    Returns (path as unpadded (k, 2) row/col, cost, ok).
    """
    cp = cols + 2
    rd = res * 1.4142135623730951
    n = rows * cols
    cap = min(n, 1024)
    path = np.empty(cap, dtype=np.int64)
    path[0] = start
    k = 1
    cost = 0.0
    cur = start
    prev_d = -1
    ok = True
    while cur != goal:
        if k >= n:  # longer than the raster: a loop
            ok = False
            break
        if k >= cap:
            cap = min(n, 2 * cap)
            bigger = np.empty(cap, dtype=np.int64)
            bigger[:k] = path[:k]
            path = bigger
        wc = wl[cur]
        best = np.inf
        best_c = np.inf
        best_d = -1
        for d in range(8):
            v = cur + _DR[d] * cp + _DC[d]
            wv = wl[v]
            if wv == np.inf:
                continue
            gv = g[v]
            if gv == np.inf:
                continue
            if d & 1:
                if wl[cur + _DR[d] * cp] == np.inf or wl[cur + _DC[d]] == np.inf:
                    continue
                c = rd * (wc + wv) * 0.5
            else:
                c = res * (wc + wv) * 0.5
            val = c + gv
            if val < best or (val == best and d == prev_d):
                best = val
                best_c = c
                best_d = d
        if best_d < 0:
            ok = False
            break
        cost += best_c
        cur = cur + _DR[best_d] * cp + _DC[best_d]
        prev_d = best_d
        path[k] = cur
        k += 1
    rc = np.empty((k, 2), dtype=np.int64)
    for i in range(k):
        r = path[i] // cp
        rc[i, 0] = r - 1
        rc[i, 1] = path[i] - r * cp - 1
    return rc, cost, ok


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
def _waypoints(path_rc, w, lethal, cols, off, res, tol):
    """Indices into ``path_rc`` of the kept waypoints (see the module docstring).

    ``path_rc``: (k, 2) raster (row, col); point (r, c) is ``(r + off) * cols + c + off`` in the
    flat ``w`` and ``lethal`` (off = 1 and cols = the padded width for the planner's state).
    """
    k = len(path_rc)
    rr = np.empty(k, dtype=np.int64)
    cc = np.empty(k, dtype=np.int64)
    for i in range(k):
        rr[i] = path_rc[i, 0] + off
        cc[i] = path_rc[i, 1] + off
    prefix = np.zeros(k)
    rd = res * 1.4142135623730951
    for i in range(1, k):
        wa = w[rr[i - 1] * cols + cc[i - 1]]
        wb = w[rr[i] * cols + cc[i]]
        if rr[i] != rr[i - 1] and cc[i] != cc[i - 1]:
            prefix[i] = prefix[i - 1] + rd * (wa + wb) * 0.5
        else:
            prefix[i] = prefix[i - 1] + res * (wa + wb) * 0.5
    turns = np.empty(k, dtype=np.int64)
    nt = 0
    turns[nt] = 0
    nt += 1
    for i in range(1, k - 1):
        if rr[i] - rr[i - 1] != rr[i + 1] - rr[i] or cc[i] - cc[i - 1] != cc[i + 1] - cc[i]:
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
        hit, mean_w = _segment(rr[ia], cc[ia], rr[ib], cc[ib], w, lethal, cols)
        length = res * np.sqrt(float((rr[ib] - rr[ia]) ** 2 + (cc[ib] - cc[ia]) ** 2))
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
    path_rc = np.ascontiguousarray(path_rc, dtype=np.int64)
    keep = _waypoints(path_rc, _writable(weight, np.float64).ravel(), _writable(lethal, bool).ravel(),
                      weight.shape[1], 0, float(resolution_m), float(cost_tolerance))
    return path_rc[keep]


def _make_plan(path_rc, cost, expanded, w, lethal, cols, off, res, tol) -> Plan:
    """Waypoints (``w``, ``lethal`` flat, point (r, c) at ``(r + off) * cols + c + off``) and the Plan."""
    keep = _waypoints(path_rc, w, lethal, cols, off, res, tol)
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
    path_rc = np.stack([path // shape[1], path % shape[1]], axis=1).astype(np.int64)
    return _make_plan(path_rc, cost, expanded, w, leth, shape[1], 0, float(resolution_m), cost_tolerance)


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
        rows, cols = shape
        self.shape = shape
        self.resolution_m = float(resolution_m)
        self.cost_tolerance = float(cost_tolerance)
        self.goal_rc = (int(goal_rc[0]), int(goal_rc[1]))
        self._h_weight = float(w.min())
        cp = cols + 2
        n = (rows + 2) * cp
        if n >= 2**31:
            raise ValueError(f"raster {shape} too large for the planner's int32 queue slots")
        # padded state (see "D* Lite" above the kernels): border points are lethal
        self._leth = np.ones((rows + 2, cp), dtype=bool)
        self._leth[1:-1, 1:-1] = leth.reshape(shape)
        self._wl = np.full((rows + 2, cp), np.inf)
        self._wl[1:-1, 1:-1] = np.where(leth, np.inf, w).reshape(shape)
        self._leth = self._leth.reshape(-1)
        self._wl = self._wl.reshape(-1)
        self._g = np.empty(n)
        self._rhs = np.empty(n)
        self._pos = np.empty(n, dtype=np.int32)
        self._mark = np.zeros(n, dtype=np.uint8)
        # the heap never holds more than one slot per point: allocated once (pages only touched
        # when used)
        self._hk1 = np.empty(n)
        self._hk2 = np.empty(n)
        self._hn = np.empty(n, dtype=np.int32)
        goal = self._pad(self.goal_rc) if _inside(self.goal_rc, shape) else -1
        self._ist = np.array([0, -1, goal, rows, cols, cp, -1, -1], dtype=np.int64)
        self._fst = np.array([0.0, self._h_scale(), self.resolution_m])
        self._initialised = False
        self.resets = 0
        """How many times the search was restarted from scratch (a safety net; expected 0)."""

    def _pad(self, rc: tuple[int, int]) -> int:
        """Padded flat index of an in-raster (row, col)."""
        return (rc[0] + 1) * (self.shape[1] + 2) + rc[1] + 1

    def _inner(self, a: np.ndarray) -> np.ndarray:
        """View of a padded per-point array as (rows, cols), the border dropped (diagnostics)."""
        rows, cols = self.shape
        return a.reshape(rows + 2, cols + 2)[1:-1, 1:-1]

    def _h_scale(self) -> float:
        return self.resolution_m * self._h_weight * _H_SHRINK

    def _run(self, op: int) -> None:
        _dsl_run(op, _NO_INDEX, _NO_WEIGHT, _NO_FLAG, True, self._g, self._rhs, self._hk1, self._hk2,
                 self._hn, self._pos, self._ist, self._fst, self._wl, self._leth, self._mark)

    def _rekey(self) -> None:
        self._run(_OP_REKEY)

    @property
    def h_weight(self) -> float:
        """The heuristic's weight (smallest weight seen so far)."""
        return self._h_weight

    def update(self, changed_flat_indices: np.ndarray, weight: np.ndarray, lethal: np.ndarray) -> None:
        """Costs changed at these flat (row-major) points: take their new values, repair lazily.

        Parameters
        ----------
        changed_flat_indices : array_like
            (k,) int flat indices (e.g. from :meth:`ccd_server.planning.costmap.CostField.update`);
            repeats are allowed. Points not listed are assumed unchanged.
        weight, lethal : np.ndarray
            The new full cost arrays, shape (rows, cols); only the listed points are read.
        """
        idx = _writable(changed_flat_indices, np.int64).reshape(-1)
        if idx.size == 0:
            return
        n = self.shape[0] * self.shape[1]
        w = _read_only(np.asarray(weight, dtype=np.float64).reshape(-1))  # one compiled signature
        leth = _read_only(np.asarray(lethal, dtype=bool).reshape(-1))
        if w.size != n or leth.size != n:
            raise ValueError(f"weight and lethal must have {n} points")
        status, lowest = _dsl_touch(idx, w, leth, self._initialised, self._g, self._rhs, self._hk1,
                                    self._hk2, self._hn, self._pos, self._ist, self._fst, self._wl,
                                    self._leth, self._mark)
        if status == 1:
            raise ValueError("changed index outside the raster")
        if status == 2:
            raise ValueError("weights must be finite and > 0")
        if lowest < self._h_weight:
            self._h_weight = lowest
            self._fst[1] = self._h_scale()
            if self._initialised:
                self._rekey()

    def _set_start(self, start: int) -> None:
        cp = self.shape[1] + 2
        self._ist[1] = start
        self._ist[6] = start // cp
        self._ist[7] = start % cp

    def _reset(self, start: int) -> None:
        self._set_start(start)
        self._run(_OP_INIT)
        self._initialised = True

    def plan(self, start_rc: tuple[int, int]) -> Plan | NoPath:
        """Best path from ``start_rc`` (raster row, col) to the goal with the current costs."""
        start_rc = (int(start_rc[0]), int(start_rc[1]))
        ist, fst = self._ist, self._fst
        goal = int(ist[2])
        if not (_inside(start_rc, self.shape) and goal >= 0):
            return NoPath("outside")
        cp = self.shape[1] + 2
        start = self._pad(start_rc)
        if not self._initialised:
            self._reset(start)
        elif start != ist[1]:
            prev = int(ist[1])
            dr, dc = abs(prev // cp - start // cp), abs(prev % cp - start % cp)
            fst[0] += fst[1] * (max(dr, dc) + 0.41421356237309515 * min(dr, dc))
            self._set_start(start)
            if fst[0] > _KM_REKEY_STEPS * fst[1]:
                self._rekey()
        if self._leth[start]:
            return NoPath("start_lethal")
        if self._leth[goal]:
            return NoPath("goal_lethal")
        expanded = 0
        for attempt in range(2):
            expanded += int(_dsl_compute(self._g, self._rhs, self._hk1, self._hk2, self._hn, self._pos,
                                         ist, fst, self._wl, self._leth, self._mark))
            if start == goal:
                rc, cost, ok = np.array([start_rc], dtype=np.int64), 0.0, True
            elif min(self._g[start], self._rhs[start]) == np.inf:
                return NoPath("unreachable", expanded)
            else:
                rc, cost, ok = _extract(self._g, self._wl, start, goal, self.shape[0], self.shape[1],
                                        self.resolution_m)
            if ok:
                return _make_plan(rc, cost, expanded, self._wl, self._leth, cp, 1, self.resolution_m,
                                  self.cost_tolerance)
            self.resets += 1  # numerically stuck descent: restart the search from scratch
            self._reset(start)
        raise PlanningError("D* Lite path extraction failed twice")

    def cost_to_goal(self, rc: tuple[int, int]) -> float:
        """Current g value of a point (inf where unknown or unreachable); for diagnostics."""
        if not self._initialised:
            return float("inf")
        return float(self._g[self._pad((int(rc[0]), int(rc[1])))])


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
