"""Plans as polylines in metres: the point some distance ahead on one, and how close one comes
to a rectangle (a box put in a robot's way, and whether a plan avoids it).

Pure; shared by the benchmarks and tools that drop obstacles on robots' plans (``bench_e2e``,
``bench_load``, ``ccd_server.tools.warehouse_run``) so they all test "an avoiding plan" alike.
"""

from __future__ import annotations

import numpy as np


def point_ahead(wps: np.ndarray, p: np.ndarray, ahead: float) -> tuple[np.ndarray | None, float]:
    """The point ``ahead`` metres along the polyline from the projection of ``p``; and the
    polyline length left after the projection. (None, left) when it is shorter than ``ahead``."""
    a, b = wps[:-1], wps[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    t = np.clip(np.sum((p - a) * ab, axis=1) / L2, 0.0, 1.0)
    k = int(np.argmin(np.sum((a + t[:, None] * ab - p) ** 2, axis=1)))
    seg_len = np.sqrt(L2)
    left = (1.0 - t[k]) * seg_len[k] + seg_len[k + 1:].sum()
    d = ahead + t[k] * seg_len[k]
    for j in range(k, len(ab)):
        if d <= seg_len[j]:
            return a[j] + ab[j] * (d / seg_len[j]), float(left)
        d -= seg_len[j]
    return None, float(left)


def segment_rect_distance(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Euclidean distance between segment p0-p1 and the axis-aligned rectangle [lo, hi]."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0  # Liang-Barsky: does the segment enter the rectangle?
    hit = True
    for k in range(2):
        if abs(d[k]) < 1e-15:
            if p0[k] < lo[k] or p0[k] > hi[k]:
                hit = False
                break
            continue
        ta, tb = (lo[k] - p0[k]) / d[k], (hi[k] - p0[k]) / d[k]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            hit = False
            break
    if hit:
        return 0.0

    def pt_rect(q):
        return float(np.hypot(*np.maximum(np.maximum(lo - q, q - hi), 0.0)))

    def pt_seg(q):
        L2 = float(d @ d)
        u = 0.0 if L2 == 0 else min(1.0, max(0.0, float((q - p0) @ d) / L2))
        return float(np.hypot(*(p0 + u * d - q)))

    corners = [lo, hi, np.array([lo[0], hi[1]]), np.array([hi[0], lo[1]])]
    return min([pt_rect(p0), pt_rect(p1)] + [pt_seg(c) for c in corners])


def path_clearance(wps: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Least distance between the polyline ``wps`` and the rectangle ``[lo, hi]`` (0 inside it)."""
    if len(wps) < 2:
        return float(np.hypot(*np.maximum(np.maximum(lo - wps[0], wps[0] - hi), 0.0))) if len(wps) else 0.0
    return min(segment_rect_distance(wps[i], wps[i + 1], lo, hi) for i in range(len(wps) - 1))


__all__ = ["path_clearance", "point_ahead", "segment_rect_distance"]
