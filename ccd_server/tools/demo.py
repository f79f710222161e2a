"""The headline demonstration (``make demo``): the paper's second experiment, both ways.

For each mode (``global``: the robot follows the CCD's plans on the fuzzy global map;
``local_only``: the robot plans from its own 0.5 m sensing) this starts the real processes on
loopback (``ccd-server run``, ``sensor-nodes run``, ``robot-client run``), waits for the map to
warm up, sends the robot from cell 1 to cell 121, and records when the obstacles appeared
(the nodes' world events) and every plan the robot received. It then prints and saves the
comparison and draws both trajectories over the final fuzzy map.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from wsn_common.io.zenoh_bus import Bus
from wsn_common.io.cli import exit_on_config_error, setup_logging
from wsn_common.config import load_config
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.protocol import CcdStatus, Keys, WorldEvent

WARMUP_TIMEOUT_S = 120.0  # a cold machine first compiles the numba kernels (tens of seconds)


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _say(text: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {text}", flush=True)


class Processes:
    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], log_path: Path) -> subprocess.Popen:
        log = open(log_path, "wb")
        p = subprocess.Popen([sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env=os.environ.copy())
        self.procs.append(p)
        return p

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs.clear()


def _status(bus: Bus, keys: Keys) -> CcdStatus | None:
    try:
        replies = bus.get(keys.ccd_status, timeout_s=1.0)
        return CcdStatus.model_validate_json(replies[0][1]) if replies else None
    except Exception:
        return None


def run_mode(config: str, mode: str, workdir: Path, timeout_s: float, tiles: str | None = None) -> dict:
    cfg = load_config(config)
    keys = Keys(cfg.network.prefix)
    ep = _free_endpoint()
    epoch = time.time()
    procs = Processes()
    events: list[WorldEvent] = []
    lock = threading.Lock()
    n_sensors = len(scenario_sensors(cfg))
    try:
        _say(f"{mode}: starting ccd-server on {ep}{f' with {tiles} tile workers' if tiles else ''} "
             f"and {cfg.nodes.count} sensor-node processes")
        procs.start(["ccd_server.cli", "run", "--config", config, "--listen", ep, "--no-baselines",
                     "--report-s", "5", *(["--tiles", tiles] if tiles else [])], workdir / f"{mode}_ccd.log")
        procs.start(["sensor_nodes.cli", "run", "--config", config, "--connect", ep,
                     "--epoch", repr(epoch)], workdir / f"{mode}_nodes.log")
        with Bus.open(cfg.network, connect=[ep]) as bus:
            bus.subscribe(keys.world_events_all, lambda k, p: (lock.acquire(), events.append(WorldEvent.model_validate_json(p)), lock.release()))
            deadline = time.time() + WARMUP_TIMEOUT_S
            st = None
            while time.time() < deadline:
                st = _status(bus, keys)
                if st and st.sensors_alive == n_sensors and st.readings_applied >= 2 * cfg.aggregation.window_readings * n_sensors:
                    break
                time.sleep(0.3)
            else:
                raise RuntimeError(f"map did not warm up within {WARMUP_TIMEOUT_S} s (last status: {st})")
            _say(f"{mode}: map warm ({st.sensors_alive} sensors, {st.readings_applied} readings); starting the robot")
            trace = workdir / f"{mode}_trace.json"
            robot_args = ["robot_client.cli", "run", "--config", config, "--robot-id", "r1", "--connect", ep,
                          "--trace", str(trace), "--duration", str(timeout_s), "--epoch", repr(epoch)]
            if mode == "local_only":
                robot_args.append("--local-only")
            robot = procs.start(robot_args, workdir / f"{mode}_robot.log")
            t_report = time.time()
            while robot.poll() is None:
                time.sleep(0.2)
                if time.time() - t_report >= 2.0:
                    st = _status(bus, keys)
                    with lock:
                        n_ev = len(events)
                    _say(f"{mode}: robot driving... map v{st.map_version if st else '?'}, "
                         f"{n_ev} world events so far")
                    t_report = time.time()
            final_map = None
            replies = bus.get(keys.ccd_map, timeout_s=3.0)
            if replies:
                with np.load(io.BytesIO(replies[0][1])) as z:
                    final_map = {k: z[k] for k in z.files}
            final_status = _status(bus, keys)
        if not trace.exists():
            raise RuntimeError(f"{mode}: the robot wrote no trace; see {workdir / (mode + '_robot.log')}")
        run = json.loads(trace.read_text())
        run["world_events"] = [e.model_dump() for e in events]
        run["final_status"] = final_status.model_dump() if final_status else None
        return {"run": run, "map": final_map}
    finally:
        procs.stop()


def summarise(run: dict, grid: Grid, truth: np.ndarray | None, goal_cell: int) -> dict:
    traj = np.asarray(run["trajectory"], dtype=float).reshape(-1, 4)
    appeared = [e for e in run.get("world_events", []) if e["op"] in ("appeared", "added")]
    t_appear_abs = min(e["stamp"] for e in appeared) if appeared else None
    out = {
        "mode": run["mode"],
        "arrived": bool(run["arrived"]),
        "reached_goal_cell": bool(traj.size and int(traj[-1, 3]) == goal_cell),
        "distance_m": round(run["distance_m"], 3),
        "time_to_goal_s": None if run["time_to_goal_s"] is None else round(run["time_to_goal_s"], 2),
        "plans_received": len(run["plans"]),
        "obstacles_appeared_at_cell": None,
        "reroute_cell": None,
        "reroute_delay_s": None,
        "entered_obstacle": False,
    }
    if t_appear_abs is not None and traj.size:
        t_rel = t_appear_abs - run["start_t"]
        k = int(np.searchsorted(traj[:, 0], t_rel))
        out["obstacles_appeared_at_cell"] = int(traj[min(k, len(traj) - 1), 3])
        after = [p for p in run["plans"] if p[0] >= t_rel and p[2] not in ("refresh", "new_goal")]
        if after:
            first = after[0]
            out["reroute_cell"] = int(first[6])
            out["reroute_delay_s"] = round(first[0] - t_rel, 3)
    if truth is not None and traj.size:
        r, c = grid.point_index(traj[:, 1], traj[:, 2])
        out["entered_obstacle"] = bool(truth[r, c].any())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ccd_server.tools.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/paper_dynamic.toml")
    ap.add_argument("--out", default="docs/figures", help="folder for the comparison JSON and PNG")
    ap.add_argument("--modes", default="global,local_only")
    ap.add_argument("--timeout", type=float, default=40.0, help="seconds each robot may drive")
    ap.add_argument("--logs", default=None, help="keep the processes' logs in this folder")
    ap.add_argument("--tiles", default=None, metavar="COLSxROWS",
                    help="run the CCD sharded over tile workers (ccd-server run --tiles)")
    args = ap.parse_args(argv)
    setup_logging("WARNING")
    with exit_on_config_error():
        cfg = load_config(args.config)
    grid = Grid.from_config(cfg.area)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    results, maps = {}, {}
    with tempfile.TemporaryDirectory(prefix="wsn-demo-") as tmp:
        if args.logs:
            tmp = args.logs
            Path(tmp).mkdir(parents=True, exist_ok=True)
        for mode in args.modes.split(","):
            try:
                r = run_mode(args.config, mode, Path(tmp), args.timeout, args.tiles)
            except RuntimeError as err:
                print(f"error: {err}", file=sys.stderr)
                for f in sorted(Path(tmp).glob(f"{mode}_*.log")):
                    print(f"--- {f.name} (last lines)", file=sys.stderr)
                    print("\n".join(f.read_text(errors="replace").splitlines()[-15:]), file=sys.stderr)
                return 1
            results[mode] = r["run"]
            maps[mode] = r["map"]
            _say(f"{mode}: robot finished: {'arrived' if r['run']['arrived'] else r['run']['status']}")
    final = maps.get("global") or next((m for m in maps.values() if m is not None), None)
    truth = final["truth"] if final is not None else None
    goal = cfg.robot.goal_cell
    table = [summarise(results[m], grid, truth, goal) for m in results]
    cols = ["mode", "arrived", "distance_m", "time_to_goal_s", "plans_received",
            "obstacles_appeared_at_cell", "reroute_cell", "reroute_delay_s", "entered_obstacle"]
    print()
    print(" | ".join(cols))
    print(" | ".join("---" for _ in cols))
    for row in table:
        print(" | ".join(str(row[c]) for c in cols))
    (out / "paper_dynamic_comparison.json").write_text(json.dumps({"table": table, "runs": results}, indent=1))
    if final is not None:
        from ccd_server.tools.figures import plot_trajectories

        plot_trajectories(final, list(results.values()), out / "paper_dynamic.png",
                          title="cell 1 -> cell 121; obstacles appear at cell 41")
        _say(f"figure: {out / 'paper_dynamic.png'}")
    _say(f"done in {time.time() - t0:.1f} s; comparison in {out / 'paper_dynamic_comparison.json'}")
    return 0 if all(r["arrived"] for r in table) else 1


if __name__ == "__main__":
    sys.exit(main())
