"""Cost field: lethal points and node weights on the fine raster, for one robot.

Theory of operation
-------------------
The fuzzy map gives, per raster point, the memberships S (safe) and U (unsafe). One robot (a
disc of radius ``robot_radius_m``) turns them into what the planner needs (docs/MODEL.md, "Planning
on the fuzzy map"):

- **lethal** ``L(p)``: the robot centred at p would touch a point with ``S < safe_threshold``, or
  would stick out of the raster. ``L = dilate(S < threshold, disc)``, i.e. the erosion (min
  filter) of S by the footprint disc, with everything outside the raster counted as unsafe.
  The disc holds the offsets ``(di, dj)`` with ``di^2 + dj^2 <= (radius_m / resolution_m)^2``.
  It is computed exactly: per row, the horizontal distance ``hd`` to the nearest unsafe point
  (two running max/min passes); then p is lethal iff some row offset ``di`` has
  ``hd[i + di, j] <= half_width(di)``. That is ``2R + 1`` comparisons per point for a footprint
  of R points. ``dilate_disc`` is this in numpy; ``CostField`` runs it, the weights and the diff
  of a window in one compiled pass (``_window_refresh``, numba), about 5x faster on the small
  windows of one obstacle's map change.
- **weight** ``W(p) = 1 + risk_weight * q(U)``, ``q(U) = round(U / cost_step) * cost_step``:
  quantised so sensor noise does not change the costs (and trigger repairs) on every update.
  NaN U counts as 1 (unknown is never safe); U is clipped to [0, 1].
- **overlays** (dynamic, per robot): other robots' footprints grown by this robot's radius are
  forced lethal; this robot's own current footprint is forced non-lethal (it wins over the
  others) so the robot can always start, even when its own echo darkened the map under it.
  Effective ``lethal = (L | others) & ~cleared``. Separately, the map points under this robot's
  own body (its disc plus a margin) count as safe in the footprint test (``set_own_body``): the
  sensors cannot see under or right behind a robot, and that darkness must not box it in.

Every mutator returns the flat (row-major) indices whose effective lethal flag or weight really
changed, found by diffing a recomputed window against the stored arrays. Those indices are
exactly the input of :meth:`wsn_common.gridsearch.IncrementalPlanner.update`. A map change inside
a dirty region R can change lethal flags only inside R grown by the footprint radius, so only
that window is recomputed (the S it reads extends one more radius, padded as unsafe outside).

Before the first :meth:`CostField.update` everything is lethal and weights are those of U = 1.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numba import njit

from wsn_common.config import PlannerConfig
from wsn_common.geometry import Grid
from wsn_common.discs import DISC_TOLERANCE, dilate_padded, disc_half_widths
from wsn_common.errors import ConfigError, PlanningError
from wsn_common.regions import DirtyRegion

@njit(cache=True)
def _window_refresh(s, u, body, base, others, cleared, lethal, weight, r0, r1, c0, c1, half, thr,
                    risk, step, with_weight):
    """One compiled pass over the window rows r0:r1, cols c0:c1 (the numpy steps of
    ``footprint_lethal`` + ``quantised_weight`` + ``CostField._refresh``, same arithmetic).

    Footprint test on S (outside the raster and NaN count as unsafe, ``body`` as safe) by the
    per-row horizontal distance of ``dilate_padded``; then base, the effective lethal flags and,
    when ``with_weight``, the quantised weights of U are written. Returns the flat row-major
    indices whose effective lethal flag or weight changed, sorted.
    """
    rows, cols = base.shape
    r = (len(half) - 1) // 2
    oh = r1 - r0
    ow = c1 - c0
    pw = ow + 2 * r
    hd = np.empty((oh + 2 * r, ow), dtype=np.int64)
    last = np.empty(pw, dtype=np.int64)
    bad = np.empty(pw, dtype=np.bool_)
    far = 1 << 30
    for a in range(oh + 2 * r):
        i = r0 - r + a
        for b in range(pw):
            j = c0 - r + b
            if i < 0 or i >= rows or j < 0 or j >= cols:
                bad[b] = True
            else:
                bad[b] = not (s[i, j] >= thr) and not body[i, j]
        prev = -far
        for b in range(pw):
            if bad[b]:
                prev = b
            last[b] = prev
        nxt = far
        for b in range(pw - 1, r - 1, -1):
            if bad[b]:
                nxt = b
            if b < r + ow:
                hd[a, b - r] = min(b - last[b], nxt - b)
    out = np.empty(oh * ow, dtype=np.int64)
    n = 0
    for a in range(oh):
        i = r0 + a
        for b in range(ow):
            j = c0 + b
            hit = False
            for k in range(2 * r + 1):
                if hd[a + k, b] <= half[k]:
                    hit = True
                    break
            base[i, j] = hit
            eff = (hit or others[i, j]) and not cleared[i, j]
            changed = eff != lethal[i, j]
            lethal[i, j] = eff
            if with_weight:
                x = u[i, j]
                if x != x:
                    x = 1.0
                elif x < 0.0:
                    x = 0.0
                elif x > 1.0:
                    x = 1.0
                nw = 1.0 + risk * (np.rint(x / step) * step)
                if nw != weight[i, j]:
                    changed = True
                weight[i, j] = nw
            if changed:
                out[n] = i * cols + j
                n += 1
    return out[:n].copy()


@njit(cache=True)
def _follow_kernel(changed, layer_base, layer_weight, base, weight, lethal, others, cleared):
    """``CostField.follow``'s copy in one compiled pass (flat arrays): the layer's flag and
    weight at each changed point, the effective flag from the overlays; the indices whose
    effective flag or weight changed, in the order given."""
    out = np.empty(changed.size, dtype=np.int64)
    n = 0
    for k in range(changed.size):
        i = changed[k]
        nb = layer_base[i]
        nw = layer_weight[i]
        base[i] = nb
        moved = nw != weight[i]
        weight[i] = nw
        eff = (nb or others[i]) and not cleared[i]
        if eff != lethal[i]:
            moved = True
        lethal[i] = eff
        if moved:
            out[n] = i
            n += 1
    return out[:n].copy()


def update_window(shape: tuple[int, int], margin: int, filled: bool, s: np.ndarray, u: np.ndarray,
                  region: DirtyRegion | None) -> tuple[np.ndarray, np.ndarray, DirtyRegion]:
    """``s`` and ``u`` as float64 arrays of ``shape`` (``PlanningError`` otherwise), and where a
    map change inside ``region`` can change footprint flags: the region grown by the
    footprint's ``margin`` (points), or the whole raster for None and a first fill."""
    s = np.asarray(s, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if s.shape != shape or u.shape != shape:
        raise PlanningError(f"S and U must have shape {shape}, got {s.shape} and {u.shape}")
    if region is None or not filled:
        return s, u, DirtyRegion.full(shape)
    return s, u, region.expanded(margin, shape)


def raster_position(grid: Grid, x_m: float, y_m: float) -> tuple[float, float]:
    """Fractional raster coordinates (row, col) of a world point (row 0 = top, unclipped)."""
    return ((grid.height_m - y_m) / grid.resolution_m - 0.5, x_m / grid.resolution_m - 0.5)


def _read_only(a: np.ndarray) -> np.ndarray:
    """A view callers cannot write through (the field's arrays change only by its methods)."""
    v = a.view()
    v.flags.writeable = False
    return v


class CostField:
    """Lethal flags and node weights of one robot on the fine raster.

    Parameters
    ----------
    shape : tuple of int
        Raster shape ``(rows, cols)``; row 0 is the top of the area.
    resolution_m : float
        Raster spacing, metres.
    planner : PlannerConfig
        ``safe_threshold``, ``risk_weight`` and ``cost_step`` are used.
    robot_radius_m : float
        This robot's radius, metres (its footprint disc).

    Raises
    ------
    ConfigError
        ``resolution_m <= 0`` or ``robot_radius_m < 0``.
    """

    def __init__(self, shape: tuple[int, int], resolution_m: float, planner: PlannerConfig,
                 robot_radius_m: float) -> None:
        if resolution_m <= 0 or robot_radius_m < 0:
            raise ConfigError("resolution_m must be > 0 and robot_radius_m >= 0")
        self.shape = (int(shape[0]), int(shape[1]))
        self.resolution_m = float(resolution_m)
        self.config = planner
        self.robot_radius_m = float(robot_radius_m)
        self.radius_pts = self.robot_radius_m / self.resolution_m
        self.margin = int(np.floor(self.radius_pts + DISC_TOLERANCE))
        self._half = disc_half_widths(self.radius_pts)
        self._base = np.ones(self.shape, dtype=bool)       # footprint test on S alone
        self._others = np.zeros(self.shape, dtype=bool)    # other robots' grown footprints
        self._cleared = np.zeros(self.shape, dtype=bool)   # this robot's own footprint
        self._body = np.zeros(self.shape, dtype=bool)      # map points this robot's body covers
        self._body_box = DirtyRegion.none()
        self._lethal = np.ones(self.shape, dtype=bool)     # effective
        self._weight = np.full(self.shape, 1.0 + planner.risk_weight, dtype=np.float64)
        self._filled = False
        self._disc_boxes: list[DirtyRegion] = []
        self._cleared_box = DirtyRegion.none()
        # the overlays' last arguments: a robot standing still re-sends the same pose 20 times a
        # second, and each overlay it would redo costs a window diff (no change: nothing to do)
        self._discs_key: tuple | None = None
        self._cleared_key: tuple | None = None
        self._body_key: tuple | None = None

    # ---- read-only views ----------------------------------------------------------------------
    @property
    def lethal(self) -> np.ndarray:
        """Effective lethal flags, shape ``self.shape``, bool, read-only view."""
        return _read_only(self._lethal)

    @property
    def weight(self) -> np.ndarray:
        """Node weights (>= 1, dimensionless), shape ``self.shape``, float64, read-only view."""
        return _read_only(self._weight)

    @property
    def others_mask(self) -> np.ndarray:
        """Points lethal because of other robots' discs, bool, read-only view."""
        return _read_only(self._others)

    @property
    def map_free(self) -> np.ndarray:
        """Where the robot's centre may be by the map and the other robots alone: not lethal,
        and without the clearing of its own footprint (``set_cleared_disc``), bool, new array."""
        return ~(self._base | self._others)

    @property
    def body_mask(self) -> np.ndarray:
        """Map points treated as this robot's own body (see ``set_own_body``), read-only view."""
        return _read_only(self._body)

    # ---- map input ----------------------------------------------------------------------------
    def quantised_weight(self, u: np.ndarray) -> np.ndarray:
        """``1 + risk_weight * round(U / cost_step) * cost_step`` (NaN -> 1, clipped to [0, 1])."""
        step = self.config.cost_step
        q = np.round(np.clip(np.nan_to_num(u, nan=1.0), 0.0, 1.0) / step) * step
        return 1.0 + self.config.risk_weight * q

    def footprint_lethal(self, s: np.ndarray, window: DirtyRegion) -> np.ndarray:
        """Footprint test on S inside ``window``: shape (window rows, window cols), bool."""
        m = self.margin
        rows, cols = self.shape
        r0, r1, c0, c1 = window.row0 - m, window.row1 + m, window.col0 - m, window.col1 + m
        bad = np.ones((r1 - r0, c1 - c0), dtype=bool)  # outside the raster: unsafe
        ir0, ir1, ic0, ic1 = max(r0, 0), min(r1, rows), max(c0, 0), min(c1, cols)
        inside = ~(s[ir0:ir1, ic0:ic1] >= self.config.safe_threshold) & ~self._body[ir0:ir1, ic0:ic1]
        bad[ir0 - r0:ir1 - r0, ic0 - c0:ic1 - c0] = inside
        return dilate_padded(bad, self.radius_pts)

    def update(self, s: np.ndarray, u: np.ndarray, region: DirtyRegion | None) -> np.ndarray:
        """Take a new fuzzy map; return the flat indices whose lethal flag or weight changed.

        Parameters
        ----------
        s, u : np.ndarray
            Safe and unsafe memberships, shape ``self.shape``, float (NaN = unknown).
        region : DirtyRegion or None
            Where S or U changed since the previous call; None (and always the first call)
            means the whole raster.

        Returns
        -------
        np.ndarray
            Shape (k,), int64, sorted flat row-major indices.

        Raises
        ------
        PlanningError
            ``s`` or ``u`` does not have ``self.shape``.
        """
        s, u, window = update_window(self.shape, self.margin, self._filled, s, u, region)
        self._filled = True
        if window.is_empty:
            return np.empty(0, dtype=np.int64)
        return self._refresh_window(s, u, window)

    def follow(self, layer_base: np.ndarray, layer_weight: np.ndarray, changed: np.ndarray,
               s: np.ndarray, region: DirtyRegion) -> np.ndarray:
        """Take a shared map layer's change (``footprint_layer.FootprintLayer`` of this radius)
        for the map change ``region``: ``changed`` are the flat indices whose footprint flag or
        weight changed in the layer, and its ``base`` and ``weight`` are copied at them. Where
        the change reaches this robot's own body the footprint test is redone on ``s`` (the
        layer knows no body: beside it a flag of the robot's can change while the layer's does
        not). Returns the flat indices whose effective lethal flag or weight may have changed (a
        superset: the planner re-reads them). The field must have been filled (``update``) from
        the S the layer had before."""
        changed = np.asarray(changed, dtype=np.int64).reshape(-1)
        if not self._filled:
            raise PlanningError("follow() needs a field filled by update() first")
        out = _follow_kernel(changed, np.asarray(layer_base).reshape(-1), np.asarray(layer_weight).reshape(-1),
                             self._base.reshape(-1), self._weight.reshape(-1), self._lethal.reshape(-1),
                             self._others.reshape(-1), self._cleared.reshape(-1))
        if not self._body_box.is_empty and not region.is_empty:
            win = self._body_box.expanded(self.margin, self.shape)
            reach = region.expanded(self.margin, self.shape)
            if not DirtyRegion(max(win.row0, reach.row0), min(win.row1, reach.row1),
                               max(win.col0, reach.col0), min(win.col1, reach.col1)).is_empty:
                out = np.union1d(out, self._refresh_window(np.asarray(s), None, win))
        return out

    # ---- overlays -----------------------------------------------------------------------------
    def _disc_points(self, center_rc: Sequence[float] | np.ndarray, radius_m: float
                     ) -> tuple[DirtyRegion, np.ndarray]:
        """Bounding box (clipped) and mask of the raster points within ``radius_m`` of a centre."""
        rp = radius_m / self.resolution_m
        cr, cc = float(center_rc[0]), float(center_rc[1])
        box = DirtyRegion(int(np.floor(cr - rp)), int(np.floor(cr + rp)) + 2,
                          int(np.floor(cc - rp)), int(np.floor(cc + rp)) + 2)
        box = box.expanded(0, self.shape)  # clip to the raster
        if box.is_empty:
            return DirtyRegion.none(), np.zeros((0, 0), dtype=bool)
        ii = np.arange(box.row0, box.row1)[:, None] - cr
        jj = np.arange(box.col0, box.col1)[None, :] - cc
        return box, ii**2 + jj**2 <= rp**2 + DISC_TOLERANCE

    def set_lethal_discs(self, centers_rc: np.ndarray | Sequence, radii_m: np.ndarray | Sequence
                         ) -> np.ndarray:
        """Replace the other robots' footprints; return the flat indices that changed.

        Parameters
        ----------
        centers_rc : array_like
            Shape (n, 2), float: fractional raster (row, col) of each other robot's centre
            (see :func:`raster_position`).
        radii_m : array_like
            Shape (n,), the other robots' radii, metres. Each disc gets this robot's radius added.
        """
        centers = np.asarray(centers_rc, dtype=float).reshape(-1, 2)
        radii = np.asarray(radii_m, dtype=float).reshape(-1)
        if len(radii) != len(centers):
            raise PlanningError("centers_rc and radii_m must have the same length")
        key = (centers.tobytes(), radii.tobytes())
        if key == self._discs_key:
            return np.empty(0, dtype=np.int64)
        self._discs_key = key
        dirty = list(self._disc_boxes)
        for box in dirty:
            self._others[box.slices] = False
        self._disc_boxes = []
        for c, r in zip(centers, radii):
            box, mask = self._disc_points(c, r + self.robot_radius_m)
            if not box.is_empty:
                self._others[box.slices] |= mask
                self._disc_boxes.append(box)
        return self._refresh_boxes(dirty + self._disc_boxes)

    def set_cleared_disc(self, center_rc: tuple[float, float] | None,
                         radius_m: float | None = None) -> np.ndarray:
        """Force this robot's own footprint non-lethal (None: no such overlay).

        Parameters
        ----------
        center_rc : (float, float) or None
            Fractional raster (row, col) of this robot's centre. The nearest raster point is
            always cleared, whatever the radius.
        radius_m : float, optional
            Radius of the cleared disc, metres; default this robot's radius.

        Returns
        -------
        np.ndarray
            Flat indices that changed, shape (k,), int64.
        """
        key = None if center_rc is None else (float(center_rc[0]), float(center_rc[1]), radius_m)
        if key == self._cleared_key and center_rc is not None:
            return np.empty(0, dtype=np.int64)
        self._cleared_key = key
        dirty = [self._cleared_box]
        self._cleared[self._cleared_box.slices] = False
        self._cleared_box = DirtyRegion.none()
        if center_rc is not None:
            r = self.robot_radius_m if radius_m is None else float(radius_m)
            box, mask = self._disc_points(center_rc, r)
            ni, nj = int(np.rint(center_rc[0])), int(np.rint(center_rc[1]))
            if 0 <= ni < self.shape[0] and 0 <= nj < self.shape[1]:
                near = DirtyRegion(ni, ni + 1, nj, nj + 1)
                if box.is_empty:
                    box, mask = near, np.ones((1, 1), dtype=bool)
                else:
                    grown = box.union(near)
                    full = np.zeros((grown.row1 - grown.row0, grown.col1 - grown.col0), dtype=bool)
                    full[box.row0 - grown.row0:box.row1 - grown.row0,
                         box.col0 - grown.col0:box.col1 - grown.col0] = mask
                    full[ni - grown.row0, nj - grown.col0] = True
                    box, mask = grown, full
            if not box.is_empty:
                self._cleared[box.slices] = mask
                self._cleared_box = box
        return self._refresh_boxes(dirty + [self._cleared_box])

    def set_own_body(self, center_rc: tuple[float, float] | None, radius_m: float,
                     s: np.ndarray) -> np.ndarray:
        """Treat the map points under this robot's body as safe in the footprint test.

        The sensors cannot see under a robot, nor right behind it, so the map is dark there
        (indeterminate) whatever the robot does; for the robot itself those points are its own
        body, not an obstacle. Unlike :meth:`set_cleared_disc` (which frees footprint centres),
        this edits the S the footprint test reads, so the footprint still must fit between the
        real obstacles around the robot. ``s`` is the current full S raster.

        Returns the flat indices whose effective lethal flag changed, shape (k,), int64.
        """
        key = None if center_rc is None else (float(center_rc[0]), float(center_rc[1]), float(radius_m))
        if key == self._body_key and center_rc is not None and self._filled:
            return np.empty(0, dtype=np.int64)  # the map's changes around the body come by update/follow
        self._body_key = key
        old = self._body_box
        self._body[old.slices] = False
        self._body_box = DirtyRegion.none()
        if center_rc is not None:
            box, mask = self._disc_points(center_rc, float(radius_m))
            if not box.is_empty:
                self._body[box.slices] = mask
                self._body_box = box
        window = old.union(self._body_box).expanded(self.margin, self.shape)
        if window.is_empty or not self._filled:
            return np.empty(0, dtype=np.int64)
        return self._refresh_window(np.asarray(s), None, window)

    # ---- internals ----------------------------------------------------------------------------
    def _refresh_window(self, s: np.ndarray, u: np.ndarray | None, window: DirtyRegion) -> np.ndarray:
        """Footprint test on S, and the weights of U unless None, inside ``window``; changed indices."""
        if s.dtype != np.float64:
            s = s.astype(np.float64)
        with_weight = u is not None
        if u is None:
            u = s  # not read
        elif u.dtype != np.float64:
            u = u.astype(np.float64)
        return _window_refresh(s, u, self._body, self._base, self._others, self._cleared, self._lethal,
                               self._weight, window.row0, window.row1, window.col0, window.col1,
                               self._half, float(self.config.safe_threshold),
                               float(self.config.risk_weight), float(self.config.cost_step), with_weight)

    def _refresh(self, window: DirtyRegion, new_weight: np.ndarray | None = None) -> np.ndarray:
        """Recompute the effective arrays inside ``window``; flat indices that changed."""
        sl = window.slices
        eff = (self._base[sl] | self._others[sl]) & ~self._cleared[sl]
        changed = eff != self._lethal[sl]
        if new_weight is not None:
            changed |= new_weight != self._weight[sl]
            self._weight[sl] = new_weight
        self._lethal[sl] = eff
        i, j = np.nonzero(changed)
        return ((i + window.row0) * self.shape[1] + (j + window.col0)).astype(np.int64)

    def _refresh_boxes(self, boxes: list[DirtyRegion]) -> np.ndarray:
        boxes = [b for b in boxes if not b.is_empty]
        if len(boxes) == 2:  # a disc that moved: its old and new boxes mostly overlap
            u = boxes[0].union(boxes[1])
            area = sum((b.row1 - b.row0) * (b.col1 - b.col0) for b in boxes)
            if (u.row1 - u.row0) * (u.col1 - u.col0) <= 2 * area:
                return self._refresh(u)  # one window, sorted and unique already
        parts = [self._refresh(b) for b in boxes]
        if not parts:
            return np.empty(0, dtype=np.int64)
        return np.unique(np.concatenate(parts))
