"""Recovery with the real CLI processes on loopback (issue 12, cases 1-3), and its timings.

A small scenario (2 m x 2 m, 64 cells, 256 corner sensors, two node processes) so a trial takes
seconds on a loaded 2-core machine. Every process is started here (``subprocess``) and ended by
its own pid; the observer is a plain Zenoh session connected to the CCD's endpoint.

- ``ccd_restart``: kill -9 the CCD while the robot drives, start it again on the same endpoint:
  the robot re-sends its goal to the new epoch, has a plan of it within 2 s of the map being
  full again (every sensor alive in ``ccd/status``) and arrives.
- ``ccd_pause``: SIGSTOP the CCD for 3 s while the robot drives, then SIGCONT: the robot has a
  plan again soon after, and arrives; a ``no_path`` meanwhile is not sticky.
- ``node_kill``: kill -9 one child of ``sensor-nodes run --nodes 2``: it is restarted and its
  sensors are alive again in ``ccd/status``.

``python tests/test_recovery_processes.py --trials N`` runs each N times and prints p50/max.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import io  # noqa: E402

import numpy as np  # noqa: E402

from ccd_server.planning.navigation import Navigator  # noqa: E402
from conftest import wait_for_sync  # noqa: E402
from wsn_common.config import load_config  # noqa: E402
from wsn_common.geometry import Grid  # noqa: E402
from wsn_common.io.endpoints import free_endpoint  # noqa: E402
from wsn_common.protocol import Goal, PathMsg, PlanReason, Pose  # noqa: E402
from wsn_common.regions import DirtyRegion  # noqa: E402

pytestmark = pytest.mark.e2e

N_SENSORS = 256
SCENARIO = """\
name = "recovery"
[area]
width_m = 2.0
height_m = 2.0
cell_m = 0.25
resolution_m = 0.025
[sensors]
kind = "cell_corners"
[sensor_model]
aperture_deg = 90.0
max_range_m = 0.3
[aggregation]
window_s = 1.5
[robot]
radius_m = 0.08
start_cell = 1
goal_cell = 64
[nodes]
rate_hz = 20.0
count = 2
"""


def observer(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def status(session: zenoh.Session) -> dict | None:
    for reply in session.get("wsn/ccd/status", timeout=1.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


@dataclass
class Plans:
    """Every plan message the robot gets, with its receive time (``time.monotonic()``)."""

    got: list[tuple[float, PathMsg]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on(self, sample) -> None:
        msg = PathMsg.from_bytes(sample.payload.to_bytes())
        with self.lock:
            self.got.append((time.monotonic(), msg))

    def after(self, t: float) -> list[tuple[float, PathMsg]]:
        with self.lock:
            return [(ts, m) for ts, m in self.got if ts >= t]


class Deployment:
    """CCD, nodes and one robot as CLI processes; every one ended by its pid."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.config = tmp / "recovery.toml"
        self.config.write_text(SCENARIO)
        self.ep = free_endpoint()
        self.procs: dict[str, subprocess.Popen] = {}
        self.session: zenoh.Session | None = None
        self.plans = Plans()
        self.pose: Pose | None = None

    def _on_pose(self, sample) -> None:
        self.pose = Pose.from_bytes(sample.payload.to_bytes())

    def path_exists(self) -> bool:
        """Whether the CCD's current map (``ccd/map``) has a path for the robot from its last
        pose: planned here, independently of the CCD's navigator state."""
        assert self.session is not None and self.pose is not None
        cfg = load_config(self.config)
        grid = Grid.from_config(cfg.area)
        for reply in self.session.get("wsn/ccd/map", timeout=2.0):
            if reply.ok is None:
                continue
            with np.load(io.BytesIO(reply.ok.payload.to_bytes())) as z:
                S, U = z["S"], z["U"]
            np.save(self.tmp / "S.npy", S)  # for the post-mortem
            nav = Navigator(cfg, grid)
            nav.map_changed(DirtyRegion.full(grid.shape), S, U)
            nav.set_pose("r1", self.pose)
            nav.set_goal("r1", Goal(cell=cfg.robot.goal_cell))
            return any(m.waypoints for _, m in nav.due(0.0, 0))
        raise AssertionError("no ccd/map reply")

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "ab")
        p = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env=os.environ.copy())
        log.close()
        self.procs[name] = p
        return p

    def start_ccd(self) -> subprocess.Popen:
        return self.start("ccd", ["ccd_server.cli", "run", "--config", str(self.config), "--listen", self.ep,
                                  "--no-baselines"])

    def up(self, *, robot: bool = True) -> None:
        self.start_ccd()
        self.start("nodes", ["sensor_nodes.cli", "run", "--config", str(self.config), "--connect", self.ep])
        self.session = observer(self.ep)
        self.session.declare_subscriber("wsn/robots/r1/path", self.plans.on)
        self.session.declare_subscriber("wsn/robots/r1/pose", self._on_pose)
        self.wait_full(60.0)
        if robot:
            self.start("robot", ["robot_client.cli", "run", "--config", str(self.config), "--robot-id", "r1",
                                 "--connect", self.ep, "--duration", "60", "--trace", str(self.tmp / "r1.json")])

    def full(self) -> bool:
        assert self.session is not None
        st = status(self.session)
        return bool(st and st["sensors_alive"] == N_SENSORS and st["nodes_alive"] == 2)

    def wait_full(self, timeout_s: float) -> float:
        wait_for_sync(self.full, timeout_s, what="every sensor alive in ccd/status", interval_s=0.02)
        return time.monotonic()

    def wait_driving(self) -> None:
        """Until the robot has had a plan with waypoints for a while (it is moving)."""
        t_plan = wait_for_sync(lambda: next((t for t, m in self.plans.after(0) if m.waypoints), None), 60.0,
                               what="a first plan")
        wait_for_sync(lambda: time.monotonic() > t_plan + 1.0, 5.0, what="a second of driving")

    def robot_result(self, timeout_s: float = 60.0) -> dict:
        rc = self.procs["robot"].wait(timeout_s)
        trace = json.loads((self.tmp / "r1.json").read_text())
        trace["rc"] = rc
        return trace

    def down(self) -> None:
        if self.session is not None:
            self.session.close()
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def log_tail(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.tmp.glob("*.log")))


def ccd_restart(tmp: Path) -> dict:
    """kill -9 the CCD while the robot drives; restart it on the same endpoint."""
    d = Deployment(tmp)
    try:
        d.up()
        d.wait_driving()
        old_epoch = d.plans.after(0)[-1][1].ccd_epoch
        d.procs["ccd"].kill()  # SIGKILL to our own child's pid
        d.procs["ccd"].wait()
        t_kill = time.monotonic()
        d.start_ccd()
        t_full = d.wait_full(30.0)

        def new_plan():
            return next((t for t, m in d.plans.after(t_kill) if m.ccd_epoch != old_epoch and m.waypoints), None)

        try:
            t_plan = wait_for_sync(new_plan, 5.0, what="a plan of the restarted CCD")
        except AssertionError:  # sticky, or boxed in by the map itself (as in ccd_pause)
            boxed = not d.path_exists()
            return {"kill_to_full_s": t_full - t_kill, "kill_to_plan_s": None, "full_to_plan_s": None,
                    "arrived": False, "boxed_by_map": boxed, "sticky": not boxed, "log": d.log_tail()}
        res = d.robot_result()
        return {"kill_to_full_s": t_full - t_kill, "kill_to_plan_s": t_plan - t_kill,
                "full_to_plan_s": t_plan - t_full, "arrived": res["arrived"] and res["rc"] == 0,
                "boxed_by_map": False, "sticky": False, "log": d.log_tail()}
    finally:
        d.down()


def ccd_pause(tmp: Path, pause_s: float = 3.0) -> dict:
    """SIGSTOP the CCD for ``pause_s`` while the robot drives, then SIGCONT."""
    d = Deployment(tmp)
    try:
        d.up()
        d.wait_driving()
        ccd = d.procs["ccd"]
        os.kill(ccd.pid, signal.SIGSTOP)
        time.sleep(pause_s)
        os.kill(ccd.pid, signal.SIGCONT)
        t_cont = time.monotonic()

        def plan_again():
            after = d.plans.after(t_cont)
            last_no_path = max((i for i, (_, m) in enumerate(after) if m.reason == PlanReason.NO_PATH), default=-1)
            return next((t for t, m in after[last_no_path + 1:] if m.waypoints and m.reason != PlanReason.REFRESH),
                        None)

        t_full = d.wait_full(30.0)
        try:
            t_plan = wait_for_sync(plan_again, 5.0, what="a plan after SIGCONT")
        except AssertionError:
            # on no_path with a full map: sticky (a path exists in the CCD's own map), or boxed
            # in by the map itself (docs/PROTOCOL.md §7, "Recovery", limitation)
            boxed = not d.path_exists()
            return {"cont_to_plan_s": None, "cont_to_full_s": t_full - t_cont, "had_no_path": True,
                    "arrived": False, "boxed_by_map": boxed, "sticky": not boxed, "log": d.log_tail()}
        no_path = any(m.reason == PlanReason.NO_PATH for _, m in d.plans.after(t_cont))
        res = d.robot_result()
        return {"cont_to_plan_s": t_plan - t_cont, "cont_to_full_s": t_full - t_cont, "had_no_path": no_path,
                "arrived": res["arrived"] and res["rc"] == 0, "boxed_by_map": False, "sticky": False,
                "log": d.log_tail()}
    finally:
        d.down()


def node_kill(tmp: Path) -> dict:
    """kill -9 one child of ``sensor-nodes run --nodes 2``."""
    d = Deployment(tmp)
    try:
        d.up(robot=False)
        nodes = d.procs["nodes"]
        children = subprocess.run(["pgrep", "-P", str(nodes.pid)], capture_output=True, text=True).stdout.split()
        assert len(children) == 2, children
        os.kill(int(children[0]), signal.SIGKILL)  # a child of our own child
        t_kill = time.monotonic()
        wait_for_sync(lambda: not d.full(), 10.0, what="the killed node's sensors gone", interval_s=0.02)
        t_gone = time.monotonic()
        t_back = d.wait_full(30.0)
        now = subprocess.run(["pgrep", "-P", str(nodes.pid)], capture_output=True, text=True).stdout.split()
        assert len(now) == 2 and children[0] not in now, (children, now)
        return {"kill_to_gone_s": t_gone - t_kill, "kill_to_alive_s": t_back - t_kill, "log": d.log_tail()}
    finally:
        d.down()


def test_a_restarted_ccd_plans_for_the_robot_within_2_s_of_a_full_map_and_it_arrives(tmp_path):
    r = ccd_restart(tmp_path)
    assert not r["sticky"], "no plan with a full map that has a path:\n" + r["log"]
    assert not r["boxed_by_map"], "boxed in by its own echoes in the new CCD's map:\n" + r["log"]
    assert r["arrived"], r["log"]
    assert r["full_to_plan_s"] <= 2.0, r


def test_a_paused_ccd_gives_the_robot_a_plan_again_and_it_arrives(tmp_path):
    r = ccd_pause(tmp_path)
    assert not r["sticky"], "no_path with a full map that has a path:\n" + r["log"]
    assert not r["boxed_by_map"], "boxed in by its own held echo evidence in the CCD's map:\n" + r["log"]
    assert r["arrived"], r["log"]
    assert r["cont_to_plan_s"] <= 5.0, r


def test_a_killed_node_process_is_restarted_and_its_sensors_come_back(tmp_path):
    r = node_kill(tmp_path)
    assert r["kill_to_alive_s"] <= 10.0, r


def _table(trials: int, out: Path) -> None:
    """Run every case ``trials`` times (logs kept under ``out``) and print p50/max as Markdown."""
    cases = {"ccd_restart": (ccd_restart, ["kill_to_full_s", "full_to_plan_s", "kill_to_plan_s"]),
             "ccd_pause": (ccd_pause, ["cont_to_plan_s", "cont_to_full_s"]),
             "node_kill": (node_kill, ["kill_to_gone_s", "kill_to_alive_s"])}
    print("| case | measure | p50 s | max s | ok/trials | notes |\n|---|---|---|---|---|---|", flush=True)
    for name, (fn, keys) in cases.items():
        runs, failed = [], []
        for i in range(trials):
            tmp = out / f"{name}-{i}"
            tmp.mkdir(parents=True, exist_ok=True)
            try:
                runs.append(fn(tmp))
            except AssertionError as err:
                failed.append(f"{tmp.name}: {err}")
        notes = list(failed)
        if runs and "arrived" in runs[0]:
            notes.append(f"arrived {sum(r['arrived'] for r in runs)}/{len(runs)}")
        if runs and "had_no_path" in runs[0]:
            notes.append(f"no_path seen {sum(r['had_no_path'] for r in runs)}/{len(runs)}")
        if runs and "sticky" in runs[0]:
            notes.append(f"sticky {sum(r['sticky'] for r in runs)}, boxed by the map "
                         f"{sum(r['boxed_by_map'] for r in runs)}")
        for k in keys:
            vals = [r[k] for r in runs if r[k] is not None] or [float("nan")]
            print(f"| {name} | {k} | {statistics.median(vals):.2f} | {max(vals):.2f} | {len(runs)}/{trials} "
                  f"| {'; '.join(notes)} |", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="keep the trials' logs here (default: a temp dir)")
    a = ap.parse_args()
    if a.out is not None:
        _table(a.trials, a.out)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            _table(a.trials, Path(tmp))
