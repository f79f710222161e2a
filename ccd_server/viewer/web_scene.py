"""What the web page is told about a ``ViewerState``, as JSON-ready dicts. Pure.

The page draws in world metres (origin bottom-left, y up, docs/PROTOCOL.md §1) over a raster
whose row 0 is the top, so it needs the area's size and the raster's display shape once
(``info``), then small documents that change at their own rates: robots (20 Hz per robot),
plans (a few per second), sensors and obstacles (rarely), status (about once a second). Each is
built only when the view loop reports its name changed, so a 20 Hz pose does not resend 1600
sensor positions. Numbers are rounded to a millimetre (a milliradian for headings) to keep the
documents small; the page cannot show more.
"""

from __future__ import annotations

from ccd_server.viewer.state import LAYERS, TRUTH, ViewerState

#: the layers the page offers, in the order of its switch (ground truth last, when present)
WEB_LAYERS = (*LAYERS, TRUTH)


def _mm(v: float) -> float:
    return round(float(v), 3)


def info_doc(state: ViewerState, *, factor: int, can_operate: bool, operate_reason: str) -> dict:
    """The area and raster (``None`` before the first map), the layers available, and whether
    clicks may act (with the reason when not)."""
    grid = state.grid
    area = None
    if grid is not None:
        rows, cols = grid.shape
        area = {"width_m": grid.width_m, "height_m": grid.height_m, "rows": rows, "cols": cols,
                "resolution_m": grid.resolution_m, "factor": factor,
                "display_rows": -(-rows // factor), "display_cols": -(-cols // factor)}
    return {"area": area, "layers": [n for n in WEB_LAYERS if n in state.layers],
            "prefix": state.prefix, "can_operate": can_operate,
            "operate_reason": "" if can_operate else operate_reason}


def robots_doc(state: ViewerState, now_s: float) -> dict:
    """Every robot's disc and heading, and how long ago its last pose arrived."""
    return {"robots": [{"id": rid, "x": _mm(r.x), "y": _mm(r.y), "theta": round(float(r.theta), 3),
                        "radius_m": _mm(r.radius_m), "age_s": round(max(0.0, now_s - r.last_seen_s), 2)}
                       for rid, r in sorted(state.robots.items())]}


def plans_doc(state: ViewerState) -> dict:
    """Each robot's current plan: waypoints in metres, why it was sent, and the no-path detail."""
    return {"plans": [{"id": rid, "plan_id": p.plan_id, "reason": p.reason, "detail": p.detail,
                       "map_version": p.map_version,
                       "waypoints": [[_mm(x), _mm(y)] for x, y in p.waypoints]}
                      for rid, p in sorted(state.plans.items())]}


def sensors_doc(state: ViewerState) -> dict:
    """Sensor positions per node (a flat ``[x0, y0, x1, y1, ...]``) and whether the node lives."""
    return {"nodes": [{"node": node, "alive": bool(v.alive),
                       "xy": [_mm(c) for pair in zip(v.x.tolist(), v.y.tolist()) for c in pair]}
                      for node, v in sorted(state.sensors.items())]}


def obstacles_doc(state: ViewerState) -> dict:
    """The simulated world's active obstacles as the nodes report them (scenario shapes)."""
    return {"obstacles": [{"id": oid, "shape": shape} for oid, shape in sorted(state.obstacles.items())]}


def status_doc(state: ViewerState, now_s: float) -> dict:
    """The CCD's last ``CcdStatus`` (None before the first), its age, and the viewer's own
    map version and counters, so the panel shows the viewer's lag behind the CCD."""
    c = state.counters
    return {"ccd": state.status,
            "age_s": None if state.status_s is None else round(max(0.0, now_s - state.status_s), 2),
            "viewer": {"map_version": state.map_version, "needs_snapshot": state.needs_snapshot,
                       "updates_applied": c.updates_applied, "updates_missed": c.updates_missed,
                       "snapshots": c.snapshots, "malformed": c.malformed, "messages": c.messages}}


#: which document each name of ``state.CHANGES`` rebuilds (``map`` is the raster, not a doc)
DOCS = {"robots": "robots", "plans": "plans", "sensors": "sensors", "obstacles": "obstacles",
        "status": "status"}


def build_doc(name: str, state: ViewerState, now_s: float) -> dict:
    """The document called ``name`` (one of ``DOCS``)."""
    if name == "robots":
        return robots_doc(state, now_s)
    if name == "plans":
        return plans_doc(state)
    if name == "sensors":
        return sensors_doc(state)
    if name == "obstacles":
        return obstacles_doc(state)
    if name == "status":
        return status_doc(state, now_s)
    raise KeyError(name)


__all__ = ["DOCS", "WEB_LAYERS", "build_doc", "info_doc", "obstacles_doc", "plans_doc",
           "robots_doc", "sensors_doc", "status_doc"]
