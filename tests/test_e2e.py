"""End to end: the real CLI processes on loopback, observed with a plain Zenoh session."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from wsn_common.geometry import Grid
from wsn_common.config import load_config

from conftest import free_endpoint, published_state, wait_for_sync

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.e2e


def plain_session(endpoint: str) -> zenoh.Session:
    """A bare zenoh session, configured by hand as an outside client would."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def query(session: zenoh.Session, key: str) -> bytes | None:
    for reply in session.get(key, timeout=2.0):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


def start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=open(log, "wb"),
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=os.environ.copy())


def stop(procs: list[subprocess.Popen]) -> list[int]:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=10))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
            raise AssertionError(f"process {p.args} did not stop on SIGTERM")
    return codes


def test_cli_processes_keep_a_live_map_and_world_commands_reach_it(tmp_path):
    config = str(ROOT / "configs" / "paper_static.toml")
    cfg = load_config(config)
    grid = Grid.from_config(cfg.area)
    ep = free_endpoint()
    procs = [start(["ccd_server.cli", "run", "--config", config, "--listen", ep, "--no-nav"], tmp_path / "ccd.log"),
             start(["sensor_nodes.cli", "run", "--config", config, "--nodes", "2", "--connect", ep], tmp_path / "nodes.log")]
    session = plain_session(ep)
    try:
        def warm():
            raw = query(session, "wsn/ccd/status")
            st = json.loads(raw) if raw else None
            return st if st and st["sensors_alive"] == 1600 and st["readings_applied"] > 40 * 1600 else None

        st = wait_for_sync(warm, timeout_s=120, interval_s=0.3, what="CCD status with 1600 live sensors")
        assert st["nodes_alive"] == 2, st
        # a box in the middle of cell 190 (free before)
        cx, cy = grid.cell_center(190)
        before = np.load(io.BytesIO(query(session, "wsn/ccd/map")))
        r, c = grid.point_index(cx, cy)
        assert before["S"][r, c] >= cfg.planner.safe_threshold, before["S"][r - 2:r + 3, c - 2:c + 3]
        add = subprocess.run([sys.executable, "-m", "sensor_nodes.cli", "world", "add", "box1", "--rect",
                              f"{cx - 0.06},{cy - 0.06},{cx + 0.06},{cy + 0.06}", "--connect", ep],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert add.returncode == 0, add.stderr
        assert "applied on 2/2 nodes" in add.stdout, add.stdout + add.stderr

        def blocked():
            m = np.load(io.BytesIO(query(session, "wsn/ccd/map")))
            box = m["truth"][r - 1:r + 2, c - 1:c + 2]
            return m if box.all() and m["S"][r - 1:r + 2, c - 1:c + 2].max() < cfg.planner.safe_threshold else None

        after = wait_for_sync(blocked, timeout_s=10, interval_s=0.2, what="the new box in the map")
        assert int(after["map_version"]) > int(before["map_version"])
        listed = subprocess.run([sys.executable, "-m", "sensor_nodes.cli", "world", "list", "--connect", ep],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert listed.returncode == 0 and "box1" in listed.stdout
        # kill one node process outright: the CCD must see it gone within 2 s
        children = subprocess.run(["pgrep", "-P", str(procs[1].pid)], capture_output=True, text=True).stdout.split()
        assert len(children) == 2
        os.kill(int(children[0]), signal.SIGKILL)
        t_kill = time.monotonic()

        def one_node_left():
            raw = query(session, "wsn/ccd/status")
            st = json.loads(raw) if raw else None
            return st if st and st["nodes_alive"] == 1 else None

        st = wait_for_sync(one_node_left, timeout_s=5, interval_s=0.05, what="the killed node declared dead")
        elapsed = time.monotonic() - t_kill
        assert elapsed <= 2.0, f"declared dead after {elapsed:.2f} s: {st}"
        assert st["sensors_alive"] == 800, st
    finally:
        session.close()
        codes = stop(procs)
    assert codes == [0, 0], [p.read_text()[-2000:] for p in (tmp_path / "ccd.log", tmp_path / "nodes.log")]


def test_tiled_ccd_cli_stitches_across_the_border_and_restarts_a_killed_worker(tmp_path):
    config = str(ROOT / "configs" / "paper_static.toml")
    cfg = load_config(config)
    grid = Grid.from_config(cfg.area)
    ep = free_endpoint()
    procs = [start(["ccd_server.cli", "run", "--config", config, "--listen", ep, "--no-nav", "--tiles", "2x1"],
                   tmp_path / "ccd.log"),
             start(["sensor_nodes.cli", "run", "--config", config, "--nodes", "2", "--connect", ep], tmp_path / "nodes.log")]
    session = plain_session(ep)

    def status():
        raw = query(session, "wsn/ccd/status")
        return json.loads(raw) if raw else None

    try:
        def warm():
            st = status()
            return st if (st and st["sensors_alive"] == 1600 and st["readings_applied"] > 40 * 1600
                          and [t["alive"] for t in st["tiles"]] == [True, True]) else None

        st = wait_for_sync(warm, timeout_s=120, interval_s=0.3, what="tiled CCD with 1600 live sensors")
        assert [t["id"] for t in st["tiles"]] == ["r0c0", "r0c1"]
        # a box across the tile border (x = 2.5 m) in the free row of cells 190/191
        cx, cy = grid.width_m / 2, grid.cell_center(190)[1]
        r, c = grid.point_index(cx, cy)
        add = subprocess.run([sys.executable, "-m", "sensor_nodes.cli", "world", "add", "box1", "--rect",
                              f"{cx - 0.06},{cy - 0.06},{cx + 0.06},{cy + 0.06}", "--connect", ep],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert add.returncode == 0, add.stderr

        def blocked():
            m = np.load(io.BytesIO(query(session, "wsn/ccd/map")))
            box = m["S"][r - 1:r + 2, c - 2:c + 2]  # both sides of the border
            return m if m["truth"][r, c - 1:c + 1].all() and box.max() < cfg.planner.safe_threshold else None

        m = wait_for_sync(blocked, timeout_s=10, interval_s=0.2, what="the border box in the stitched map")
        free = m["S"][r - 12:r + 13, c - 12:c + 12][m["truth"][r - 12:r + 13, c - 12:c + 12] == 0]
        assert (free >= 0).all() and m["S"].shape == grid.shape
        # SIGKILL the right tile's worker: its tile goes indeterminate, the pool restarts it
        workers = subprocess.run(["pgrep", "-P", str(procs[0].pid), "-f", "tile-worker.*--tile r0c1"],
                                 capture_output=True, text=True).stdout.split()  # this CCD's only
        assert len(workers) == 1, workers
        os.kill(int(workers[0]), signal.SIGKILL)
        t_kill = time.monotonic()
        st = wait_for_sync(lambda: (s := status()) and not s["tiles"][1]["alive"] and s, timeout_s=5,
                           interval_s=0.05, what="the killed worker declared gone")
        assert time.monotonic() - t_kill <= 2.0
        m = np.load(io.BytesIO(query(session, "wsn/ccd/map")))  # a restart takes over a second
        half = grid.shape[1] // 2
        assert (m["I"][:, half:] == 1.0).all() and m["I"][:, :half].mean() < 0.5
        wait_for_sync(lambda: (s := status()) and s["tiles"][1]["alive"] and s["tiles"][1]["readings_applied"] > 0,
                      timeout_s=60, interval_s=0.3, what="the restarted worker back with readings")
    finally:
        session.close()
        codes = stop(procs)
    log = (tmp_path / "ccd.log").read_text()
    assert codes == [0, 0], log[-3000:]
    assert "restart 1 of" in log
    left = subprocess.run(["pgrep", "-f", f"tile-worker.*{ep}"], capture_output=True, text=True).stdout.split()
    assert not left, f"tile workers left behind: {left}"


def test_paper_dynamic_demo_global_reroutes_early_local_only_backtracks(tmp_path):
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "ccd_server.tools.demo", "--config", "configs/paper_dynamic.toml",
                          "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    data = json.loads((out / "paper_dynamic_comparison.json").read_text())
    rows = {row["mode"]: row for row in data["table"]}
    g, loc = rows["global"], rows["local_only"]
    grid = Grid.from_config(load_config(ROOT / "configs" / "paper_dynamic.toml").area)
    row_of = lambda cell: int(grid.cell_row_col(cell)[0])  # noqa: E731
    assert g["arrived"] and g["reached_goal_cell"] and not g["entered_obstacle"]
    assert g["reroute_cell"] is not None and row_of(g["reroute_cell"]) < row_of(101)
    assert loc["arrived"] and not loc["entered_obstacle"]
    assert loc["distance_m"] > g["distance_m"]
    assert (out / "paper_dynamic.png").stat().st_size > 10_000


def test_paper_dynamic_demo_on_a_ccd_sharded_into_four_tiles():
    """The headline demonstration with the map cut across the pocket's wall (tile borders at
    y = 1.25, 2.5 and 3.75 m): the stitched map reroutes the robot as early as one process.
    Run as a user would, with the default output folder: it lands in the ignored out/ and
    leaves the published figures (and the repository root) as they were."""
    out = ROOT / "out" / "demo_tiles_1x4"
    comparison = out / "paper_dynamic_comparison.json"
    comparison.unlink(missing_ok=True)
    before = published_state()
    run = subprocess.run([sys.executable, "-m", "ccd_server.tools.demo", "--config", "configs/paper_dynamic.toml",
                          "--modes", "global", "--tiles", "1x4"], cwd=ROOT,
                         capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert published_state() == before, "the demo wrote published or root files"
    assert comparison.exists() and (out / "paper_dynamic.png").exists()
    g = json.loads((out / "paper_dynamic_comparison.json").read_text())["table"][0]
    grid = Grid.from_config(load_config(ROOT / "configs" / "paper_dynamic.toml").area)
    assert g["arrived"] and g["reached_goal_cell"] and not g["entered_obstacle"]
    assert g["reroute_cell"] is not None and grid.cell_row_col(g["reroute_cell"])[0] < grid.cell_row_col(101)[0]
    status = json.loads((out / "paper_dynamic_comparison.json").read_text())["runs"]["global"]["final_status"]
    assert [t["id"] for t in status["tiles"]] == ["r0c0", "r1c0", "r2c0", "r3c0"]
    assert all(t["alive"] and t["readings_applied"] > 0 for t in status["tiles"])
