"""D* Lite's compiled half: the planner's state and the one kernel that works on it.

State layout. Every per-point array lives on the raster padded by one point on every side
(``padded_cols = cols + 2`` points per row; raster (r, c) is padded flat index
``(r + 1) * padded_cols + c + 1``). The border points are never passable, so neighbour loops
need no bounds checks. ``DslState.weight`` is the weight of a passable point and inf at a lethal
or border point: :func:`~wsn_common.gridsearch.edges.edge_cost` then says "no edge" by itself.
The priority queue is an indexed binary heap (``heap_key1``, ``heap_key2``, ``heap_point``: the
keys and point of each slot; ``slot``: a point's slot or -1): every queued point is in it
exactly once, with its key. The heap's size is the only scalar the kernel changes, so it is a
one-element array in the state; everything else scalar (start, km, heuristic scale) belongs to
the Python layer and comes in as :class:`DslParams`.

Why one function. All D* Lite operations are one compiled function, :func:`dsl_run`, whose
helpers (heap moves, UpdateVertex, the rhs minimum) are closures over its local arrays: numba
inlines them with no reference counting. The same helpers as separate @njit functions taking the
arrays as arguments cost ~30-60 ns per call in array reference counts (atomic increments),
several times the work of a typical call; the search makes thousands of such calls per repair.
For the same reason the kernel unpacks the state's arrays into locals once, at its top, and the
closures use those. Scalar-only helpers (``edge_cost``, ``octile``) are separate @njit functions:
they take no arrays, so calling them costs nothing that inlining does not remove.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from wsn_common.gridsearch.edges import DIR_COL, DIR_ROW, edge_cost, octile


class DslState(NamedTuple):
    """D* Lite's arrays, owned by one planner. Per point: flat over the padded raster."""

    g: np.ndarray
    """float64 per point: cost from the point to the goal (inf: unknown or unreachable)."""
    rhs: np.ndarray
    """float64 per point: one-step lookahead of g (``min over neighbours of c + g``)."""
    weight: np.ndarray
    """float64 per point: weight of a passable point, inf at a lethal or border point."""
    lethal: np.ndarray
    """bool per point: lethal (the border is lethal)."""
    heap_key1: np.ndarray
    """float64 per heap slot: first key component."""
    heap_key2: np.ndarray
    """float64 per heap slot: second key component (tie-break)."""
    heap_point: np.ndarray
    """int32 per heap slot: the queued point."""
    slot: np.ndarray
    """int32 per point: its heap slot, -1 when not queued."""
    mark: np.ndarray
    """uint8 per point: scratch flags of one touch operation (all 0 between calls)."""
    heap_size: np.ndarray
    """int64, shape (1,): number of queued points (the kernel updates it)."""

    @classmethod
    def allocate(cls, n_points: int) -> DslState:
        """Arrays for ``n_points`` padded points; the heap holds at most one slot per point
        (allocated once, pages only touched when used). Contents are set by ``OP_INIT``."""
        return cls(g=np.empty(n_points), rhs=np.empty(n_points), weight=np.empty(n_points),
                   lethal=np.empty(n_points, dtype=bool), heap_key1=np.empty(n_points),
                   heap_key2=np.empty(n_points), heap_point=np.empty(n_points, dtype=np.int32),
                   slot=np.empty(n_points, dtype=np.int32), mark=np.zeros(n_points, dtype=np.uint8),
                   heap_size=np.zeros(1, dtype=np.int64))


class DslParams(NamedTuple):
    """The scalars of one D* Lite call (held by the Python layer). Build with int/float values
    only: numba compiles one signature per field type."""

    rows: int
    """Raster rows (unpadded)."""
    cols: int
    """Raster columns (unpadded)."""
    padded_cols: int
    """``cols + 2``."""
    goal: int
    """Padded flat index of the goal."""
    start: int
    """Padded flat index of the start."""
    start_row: int
    """Padded row of the start."""
    start_col: int
    """Padded column of the start."""
    km: float
    """D* Lite's key modifier (0 for ``OP_INIT`` and ``OP_REKEY``)."""
    h_scale: float
    """Heuristic scale: ``resolution_m * h_weight * (1 - 1e-9)``."""
    resolution_m: float
    """Raster spacing, metres."""


OP_INIT, OP_REKEY, OP_TOUCH, OP_COMPUTE = 0, 1, 2, 3
"""The operations of :func:`dsl_run`."""

TOUCH_OK, TOUCH_BAD_INDEX, TOUCH_BAD_WEIGHT = 0, 1, 2
"""Status of ``OP_TOUCH``."""


@njit(cache=True)
def dsl_run(op, state, params, changed, weight, lethal, repair):
    """One D* Lite operation on a planner's state. Returns (status, lowest weight, expanded).

    - ``OP_INIT``: forget every g, rhs and queue entry; queue the goal (``params.km`` is 0).
    - ``OP_REKEY``: recompute every queued key with the current start and heuristic; the caller
      has reset km to 0.
    - ``OP_TOUCH``: costs changed at ``changed`` (unpadded flat indices into ``weight``,
      ``lethal``). Validates first (nothing is written when it fails; status
      ``TOUCH_BAD_INDEX``: an index outside the raster, ``TOUCH_BAD_WEIGHT``: a weight not
      finite and > 0), then copies the new costs (lowest: the smallest new weight) and, when
      ``repair``, recomputes rhs of every point whose edges changed (the 3 x 3 neighbourhood of
      each changed point) and queues the inconsistent ones. A point that turned lethal is set to
      g = rhs = inf (no rhs depends on it).
    - ``OP_COMPUTE``: ComputeShortestPath (optimised D* Lite); expanded: points expanded.

    ``changed``, ``weight``, ``lethal`` and ``repair`` are read by ``OP_TOUCH`` only.
    """
    g = state.g
    rhs = state.rhs
    wl = state.weight
    leth = state.lethal
    hk1 = state.heap_key1
    hk2 = state.heap_key2
    hn = state.heap_point
    pos = state.slot
    mark = state.mark
    hsize = state.heap_size
    rows = params.rows
    cols = params.cols
    cp = params.padded_cols
    goal = params.goal
    start_r = params.start_row
    start_c = params.start_col
    km = params.km
    h_scale = params.h_scale
    res = params.resolution_m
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
            i = hsize[0]
            hsize[0] = i + 1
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
                    hp_down(i, hsize[0])

    def q_remove(u):  # take the queued point u out of the queue
        i = pos[u]
        pos[u] = -1
        size = hsize[0] - 1
        hsize[0] = size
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

    def h_start(r, c):  # heuristic between padded (r, c) and the start
        return octile(r - start_r, c - start_c, h_scale)

    def update_vertex(u, r, c):  # queue u (padded (r, c)) with its key if inconsistent, else unqueue
        gu = g[u]
        hu = rhs[u]
        if gu != hu:
            m = min(gu, hu)
            q_set(u, m + h_start(r, c) + km, m)
        elif pos[u] >= 0:
            q_remove(u)

    def edge(u, wu, d):  # c(u, neighbour d) for u of weight wu; inf when there is no edge
        dr = DIR_ROW[d] * cp
        dc = DIR_COL[d]
        wv = wl[u + dr + dc]
        if d & 1:  # diagonal: its side points are u + dr and u + dc
            return edge_cost(wu, wv, wl[u + dr], wl[u + dc], True, res)
        return edge_cost(wu, wv, wu, wv, False, res)  # orthogonal: the sides are the ends

    def best_rhs(u):  # min over neighbours v of c(u, v) + g(v) (inf for a lethal u)
        wu = wl[u]
        best = inf
        if wu != inf:
            for d in range(8):
                gv = g[u + DIR_ROW[d] * cp + DIR_COL[d]]
                if gv == inf:
                    continue
                x = edge(u, wu, d) + gv
                if x < best:
                    best = x
        return best

    if op == OP_INIT:
        g[:] = inf
        rhs[:] = inf
        pos[:] = -1
        hsize[0] = 0
        rhs[goal] = 0.0
        r = goal // cp
        update_vertex(goal, r, goal - r * cp)
        return TOUCH_OK, 0.0, 0

    if op == OP_REKEY:
        size = hsize[0]
        for i in range(size):
            u = hn[i]
            m = min(g[u], rhs[u])
            r = u // cp
            hk1[i] = m + h_start(r, u - r * cp)
            hk2[i] = m
        for i in range(size // 2 - 1, -1, -1):
            hp_down(i, size)
        return TOUCH_OK, 0.0, 0

    if op == OP_TOUCH:
        n = rows * cols
        lowest = inf
        for p in changed:
            if p < 0 or p >= n:
                return TOUCH_BAD_INDEX, lowest, 0
            x = weight[p]
            if not (x > 0.0 and x < inf):
                return TOUCH_BAD_WEIGHT, lowest, 0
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
        return TOUCH_OK, lowest, 0

    # OP_COMPUTE
    start = params.start
    expanded = 0
    while hsize[0] > 0:
        gs = g[start]
        hs = rhs[start]
        ms = min(gs, hs)
        ks1 = ms + km  # h(start, start) = 0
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
        n1 = mu + h_start(ru, cu) + km
        if t1 < n1 or (t1 == n1 and t2 < mu):  # the key was a lower bound: re-key in place
            hk1[0] = n1
            hk2[0] = mu
            hp_down(0, hsize[0])
            continue
        expanded += 1
        wu = wl[u]
        if gu > hu:  # overconsistent: g drops to rhs, neighbours may now go through u
            g[u] = hu
            q_remove(u)
            for d in range(8):
                s = u + DIR_ROW[d] * cp + DIR_COL[d]
                c = edge(u, wu, d)
                if c == inf or s == goal:
                    continue
                x = c + hu
                if x < rhs[s]:
                    rhs[s] = x
                    update_vertex(s, ru + DIR_ROW[d], cu + DIR_COL[d])
        else:  # underconsistent: g goes to inf, the neighbours that relied on u look again
            g[u] = inf
            if wu != inf:
                for d in range(8):
                    s = u + DIR_ROW[d] * cp + DIR_COL[d]
                    c = edge(u, wu, d)
                    if c == inf or s == goal:
                        continue
                    x = c + gu
                    if rhs[s] == x:
                        rhs[s] = best_rhs(s)
                        update_vertex(s, ru + DIR_ROW[d], cu + DIR_COL[d])
            update_vertex(u, ru, cu)
    return TOUCH_OK, 0.0, expanded


@njit(cache=True)
def extract_path(g, wl, start, goal, rows, cols, res):
    """Greedy descent of c + g from padded start to padded goal, preferring the previous
    direction on ties.

    Returns (path as unpadded (k, 2) row/col, cost, ok); not ok: the descent got stuck or looped.
    """
    cp = cols + 2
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
            dr = DIR_ROW[d] * cp
            dc = DIR_COL[d]
            gv = g[cur + dr + dc]
            if gv == np.inf:
                continue
            wv = wl[cur + dr + dc]
            if d & 1:
                c = edge_cost(wc, wv, wl[cur + dr], wl[cur + dc], True, res)
            else:
                c = edge_cost(wc, wv, wc, wv, False, res)
            if c == np.inf:
                continue
            val = c + gv
            if val < best or (val == best and d == prev_d):
                best = val
                best_c = c
                best_d = d
        if best_d < 0:
            ok = False
            break
        cost += best_c
        cur = cur + DIR_ROW[best_d] * cp + DIR_COL[best_d]
        prev_d = best_d
        path[k] = cur
        k += 1
    rc = np.empty((k, 2), dtype=np.int64)
    for i in range(k):
        r = path[i] // cp
        rc[i, 0] = r - 1
        rc[i, 1] = path[i] - r * cp - 1
    return rc, cost, ok
