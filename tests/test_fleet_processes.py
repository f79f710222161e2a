"""Issue 10's fleet cases with the real CLI processes on loopback.

Four ``robot-client`` processes on ``paper_static.toml``, whose config robot is one raster point
(``robot.radius_m`` 0.0125), each joining with a declared footprint of 0.15 m
(``--radius-m``): two swap places along row 9 (cells 182 <-> 199, each goal where the other
stands), two cross them along column 10 (cells 30 <-> 370). Before the fleet work every robot got
``no_path`` (``goal_lethal``) within 50 ms and none moved, and a robot whose declared radius
differed from the config's was walled in by its own echoes (the nodes simulated the config's
radius). Now every robot must arrive, and no two robots may ever touch (their traces, sampled
at 20 Hz and compared on a common clock).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from test_e2e import plain_session, query, start, stop
from conftest import free_endpoint, wait_for_sync

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.e2e

RADIUS_M = 0.15
TRIPS = {"a": (182, 199), "b": (199, 182), "c": (30, 370), "d": (370, 30)}


def on_common_clock(traces: dict[str, dict], dt_s: float = 0.05) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Every robot's (x, y) interpolated on one UNIX-time axis, over the span all were running."""
    tracks = {}
    for rid, run in traces.items():
        tr = np.asarray(run["trajectory"], dtype=float)
        tracks[rid] = (run["start_t"] + tr[:, 0], tr[:, 1], tr[:, 2])
    t0 = max(t[0] for t, _, _ in tracks.values())
    t1 = min(t[-1] for t, _, _ in tracks.values())
    axis = np.arange(t0, t1, dt_s)
    return axis, {rid: np.stack([np.interp(axis, t, x), np.interp(axis, t, y)], axis=1)
                  for rid, (t, x, y) in tracks.items()}


def test_four_robots_of_a_declared_size_swap_and_cross_without_touching(tmp_path):
    config = str(ROOT / "configs" / "paper_static.toml")
    ep = free_endpoint()
    procs = [start(["ccd_server.cli", "run", "--config", config, "--listen", ep], tmp_path / "ccd.log"),
             start(["sensor_nodes.cli", "run", "--config", config, "--nodes", "2", "--connect", ep],
                   tmp_path / "nodes.log")]
    robots = []
    session = plain_session(ep)
    try:
        def warm():
            raw = query(session, "wsn/ccd/status")
            st = json.loads(raw) if raw else None
            return st if st and st["sensors_alive"] == 1600 and st["readings_applied"] > 40 * 1600 else None

        wait_for_sync(warm, timeout_s=120, interval_s=0.3, what="a warm map")
        for rid, (start_cell, goal_cell) in TRIPS.items():
            robots.append(start(["robot_client.cli", "run", "--config", config, "--robot-id", rid,
                                 "--start", str(start_cell), "--goal", str(goal_cell),
                                 "--radius-m", str(RADIUS_M), "--duration", "150",
                                 "--trace", str(tmp_path / f"{rid}.json"), "--connect", ep],
                                tmp_path / f"{rid}.log"))
        for p in robots:
            p.wait(timeout=200)
    finally:
        session.close()
        stop(robots)
        codes = stop(procs)
    logs = {p.name: p.read_text()[-3000:] for p in tmp_path.glob("*.log")}
    traces = {rid: json.loads((tmp_path / f"{rid}.json").read_text()) for rid in TRIPS}
    arrived = {rid: run["arrived"] for rid, run in traces.items()}
    assert all(arrived.values()), (arrived, {rid: run["status"] for rid, run in traces.items()}, logs)
    _, xy = on_common_clock(traces)
    ids = sorted(xy)
    gaps = {f"{a}-{b}": float(np.hypot(*(xy[a] - xy[b]).T).min() - 2 * RADIUS_M)
            for i, a in enumerate(ids) for b in ids[i + 1:]}
    assert min(gaps.values()) >= 0.0, gaps  # no two robots ever overlapped
    print("min separation beyond the radii (m):", {k: round(v, 3) for k, v in gaps.items()}, file=sys.stderr)
    assert codes == [0, 0], logs
