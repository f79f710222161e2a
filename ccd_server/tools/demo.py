"""The headline demonstration (``make demo``): the paper's second experiment, both ways.

For each mode (``global``: the robot follows the CCD's plans on the fuzzy global map;
``local_only``: the robot plans from its own 0.5 m sensing) this starts the real processes on
loopback (``ccd-server run``, ``sensor-nodes run``, ``robot-client run``), waits for the map to
warm up, sends the robot from cell 1 to cell 121, and records when the obstacles appeared
(the nodes' world events) and every plan the robot received. It then prints and saves the
comparison and draws both trajectories over the final fuzzy map, into ``out/demo`` (ignored
by git; ``make publish-figures`` passes ``--out docs/figures`` to refresh the published ones).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from wsn_common.config import ScenarioConfig, load_config
from wsn_common.errors import WsnError
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.io.cli import describe, exit_on_config_error, identity_overlays, setup_logging
from wsn_common.io.endpoints import free_endpoint, tls_endpoint
from wsn_common.io.supervisor import Supervisor
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import CcdStatus, Keys, WorldEvent
from wsn_common.security import OPERATOR_IDENTITY

DEFAULT_OUT = Path("out") / "demo"  # ignored by git; docs/figures holds the published run


class DemoFailed(WsnError):
    """A demo run did not get as far as a result (no warm map, no robot trace)."""


def _say(text: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {text}", flush=True)


def _status(bus: Bus, cfg: ScenarioConfig) -> CcdStatus | None:
    try:
        replies = bus.get(Keys(cfg.network.prefix).ccd_status, timeout_s=cfg.network.query_timeout_s)
        return CcdStatus.model_validate_json(replies[0][1]) if replies else None
    except Exception:
        return None


def _start_viewer(procs: Supervisor, config: str, ep: str, port: int, log_path: Path, secure: list[str]) -> None:
    """Start ``ccd-server view --http`` beside the run without waiting for it: a thread says
    when its page is up or, when it exits instead, why (its log's last line). The demo goes on
    either way; the port is the same for every mode, so an open page follows the next run."""
    url = f"http://127.0.0.1:{port}/"
    try:
        procs.start("viewer", [sys.executable, "-m", "ccd_server.cli", "view", "--config", config, "--connect", ep,
                               "--http", f"127.0.0.1:{port}", "--no-foxglove", *secure], log_path=log_path)
    except OSError as err:
        _say(f"viewer: could not start ({err}); going on without it")
        return

    def watch() -> None:
        deadline = time.time() + 60.0
        while time.time() < deadline:
            text = log_path.read_text(errors="replace") if log_path.exists() else ""
            code = procs.returncode("viewer")
            if code is not None:
                last = text.strip().splitlines()[-1:] or ["(no output)"]
                _say(f"viewer: exited with {code}: {last[0]}; the demo goes on without it")
                return
            if "\nweb view: http" in "\n" + text:  # the line `view` prints once it serves
                _say(f"viewer: live at {url}")
                return
            time.sleep(0.5)

    threading.Thread(target=watch, name="demo-viewer", daemon=True).start()


def run_mode(config: str, mode: str, workdir: Path, timeout_s: float, tiles: str | None = None, *,
             warmup_timeout_s: float = 120.0, stop_grace_s: float = 8.0,
             secure_dir: Path | None = None, viewer_port: int | None = None) -> dict:
    """One mode's run; ``stop_grace_s`` must exceed the CCD's own ``ccd.worker_stop_grace_s``
    so a tiled CCD can stop its workers before it is killed. ``secure_dir`` (``secure init``
    output): every process runs secured over TLS, and the demo watches as the operator."""
    cfg = load_config(config)
    keys = Keys(cfg.network.prefix)
    ep = free_endpoint()
    secure = ["--secure", str(secure_dir)] if secure_dir is not None else []
    overlays = []
    if secure_dir is not None:
        ep = tls_endpoint(ep)
        overlays = identity_overlays(cfg.network, secure_dir, OPERATOR_IDENTITY)
    epoch = time.time()
    procs = Supervisor(stop_grace_s=stop_grace_s, kind="demo process")
    events: list[WorldEvent] = []
    lock = threading.Lock()
    n_sensors = len(scenario_sensors(cfg))
    try:
        _say(f"{mode}: starting ccd-server on {ep}{f' with {tiles} tile workers' if tiles else ''} "
             f"and {cfg.nodes.count} sensor-node processes")
        procs.start("ccd", [sys.executable, "-m", "ccd_server.cli", "run", "--config", config, "--listen", ep,
                            "--no-baselines", "--report-s", "5", *(["--tiles", tiles] if tiles else []), *secure],
                    log_path=workdir / f"{mode}_ccd.log")
        procs.start("nodes", [sys.executable, "-m", "sensor_nodes.cli", "run", "--config", config,
                              "--connect", ep, "--epoch", repr(epoch), *secure],
                   log_path=workdir / f"{mode}_nodes.log")
        if viewer_port is not None:
            _start_viewer(procs, config, ep, viewer_port, workdir / f"{mode}_viewer.log", secure)
        with Bus.open(cfg.network, listen=[] if secure else None, connect=[ep], overlays=overlays,
                      secure=bool(secure)) as bus:
            bus.subscribe(keys.world_events_all, lambda k, p: (lock.acquire(), events.append(WorldEvent.model_validate_json(p)), lock.release()))
            deadline = time.time() + warmup_timeout_s
            st = None
            while time.time() < deadline:
                st = _status(bus, cfg)
                if st and st.sensors_alive == n_sensors and st.readings_applied >= 2 * cfg.aggregation.window_readings * n_sensors:
                    break
                time.sleep(0.3)
            else:
                raise DemoFailed(f"map did not warm up within {warmup_timeout_s} s (last status: {st})")
            _say(f"{mode}: map warm ({st.sensors_alive} sensors, {st.readings_applied} readings); starting the robot")
            trace = workdir / f"{mode}_trace.json"
            robot_args = [sys.executable, "-m", "robot_client.cli", "run", "--config", config, "--robot-id", "r1", "--connect", ep,
                          "--trace", str(trace), "--duration", str(timeout_s), "--epoch", repr(epoch), *secure]
            if mode == "local_only":
                robot_args.append("--local-only")
            procs.start("robot", robot_args, log_path=workdir / f"{mode}_robot.log")
            t_report = time.time()
            while procs.returncode("robot") is None:
                time.sleep(0.2)
                if time.time() - t_report >= 2.0:
                    st = _status(bus, cfg)
                    with lock:
                        n_ev = len(events)
                    _say(f"{mode}: robot driving... map v{st.map_version if st else '?'}, "
                         f"{n_ev} world events so far")
                    t_report = time.time()
            final_map = None
            # the CCD may take up to ccd.query_reply_timeout_s to build the map reply
            replies = bus.get(keys.ccd_map, timeout_s=cfg.ccd.query_reply_timeout_s)
            if replies:
                with np.load(io.BytesIO(replies[0][1])) as z:
                    final_map = {k: z[k] for k in z.files}
            final_status = _status(bus, cfg)
        if not trace.exists():
            raise DemoFailed(f"{mode}: the robot wrote no trace; see {workdir / (mode + '_robot.log')}")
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
    ap = argparse.ArgumentParser(prog="python -m ccd_server.tools.demo", description=describe(__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--config", default="configs/paper_dynamic.toml", help="the scenario")
    ap.add_argument("--out", default=None,
                    help=f"folder for the comparison JSON and PNG (default: {DEFAULT_OUT}, "
                         f"or {DEFAULT_OUT}_tiles_COLSxROWS with --tiles)")
    ap.add_argument("--modes", default="global,local_only", help="comma-separated: global, local_only")
    ap.add_argument("--timeout", type=float, default=40.0, help="seconds each robot may drive")
    ap.add_argument("--warmup-timeout-s", type=float, default=120.0,
                    help="seconds the map may take to warm up (a cold machine first compiles the kernels)")
    ap.add_argument("--logs", default=None, help="keep the processes' logs in this folder")
    ap.add_argument("--tiles", default=None, metavar="COLSxROWS",
                    help="run the CCD sharded over tile workers (ccd-server run --tiles)")
    ap.add_argument("--secure", action="store_true",
                    help="run every process secured over TLS (identities from secure init in a temporary folder)")
    ap.add_argument("--viewer-port", type=int, default=None,
                    help="port of the live web view on 127.0.0.1 (default: a free one)")
    ap.add_argument("--no-viewer", action="store_true", help="do not start the live web view")
    args = ap.parse_args(argv)
    setup_logging("WARNING")
    from wsn_common.io.endpoints import free_port

    viewer_port = None if args.no_viewer else (args.viewer_port or free_port())
    if viewer_port is not None:
        _say(f"live view: http://127.0.0.1:{viewer_port}/ (open it in a browser while the demo runs)")
    with exit_on_config_error():
        cfg = load_config(args.config)
    grid = Grid.from_config(cfg.area)
    out = Path(args.out) if args.out else (
        DEFAULT_OUT.with_name(f"{DEFAULT_OUT.name}_tiles_{args.tiles}") if args.tiles else DEFAULT_OUT)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    results, maps = {}, {}
    with tempfile.TemporaryDirectory(prefix="wsn-demo-") as tmp:
        if args.logs:
            tmp = args.logs
            Path(tmp).mkdir(parents=True, exist_ok=True)
        secure_dir = None
        if args.secure:
            from ccd_server.tools.secure_init import secure_init

            # its own temporary folder (``--logs`` may be reused); removed when the demo exits
            secure_tmp = tempfile.TemporaryDirectory(prefix="wsn-secure-")
            secure_dir = Path(secure_tmp.name) / "identities"
            with exit_on_config_error():
                secure_init(cfg, secure_dir, nodes=cfg.nodes.count, robots=["r1"])
            _say(f"secured: identities in {secure_dir}; every link is mutual TLS with the CCD's access control")
        for mode in args.modes.split(","):
            try:
                r = run_mode(args.config, mode, Path(tmp), args.timeout, args.tiles,
                             warmup_timeout_s=args.warmup_timeout_s, secure_dir=secure_dir,
                             viewer_port=viewer_port)
            except DemoFailed as err:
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
