"""The warehouse, live: the CCD, its sensor nodes and 20 robots on ``configs/warehouse.toml``, measured.

::

    python -m ccd_server.tools.warehouse_run [--config configs/warehouse.toml] [--robots 20]
        [--duration-s 120] [--steady-s 20] [--seed 0] [--out out/warehouse] [--figure FILE]

What it starts is what a deployment runs, with nothing on the command line but the file and the
endpoint (the tiling, rate and everything else are in the file)::

    ccd-server run --config configs/warehouse.toml --listen EP
    sensor-nodes run --config configs/warehouse.toml --nodes 2 --connect EP

plus ``ccd_server.tools.warehouse_robots`` (20 robots in one process, cycling through pick
goals between the depot and the dock). This process is one more Zenoh peer that measures:

1. **Map only** (``--steady-s``, after the map is warm): ``ccd/status`` counters at both ends
   (readings applied and dropped in steady state), CPU seconds of every process over the window.
2. **With the robots** (``--duration-s``): ``ccd/status`` asked every ``PROBE_S`` by its own
   session (p50 / p99; no reply within ``PROBE_TIMEOUT_S`` counts as that long); reroutes as in
   ``benchmarks/bench_e2e.py``: a ``BOX_M`` box put on a moving robot's plan ``AHEAD_M`` ahead of
   it (``WorldCommand``), delay = the first plan of that robot that keeps ``radius - resolution``
   clear of the box, received here, minus the world-event stamp of the nodes whose sensors see
   the box (the round whose readings first see it); each box is removed after its reroute, and
   the next comes ``RECOVER_S`` later, on another robot. The scenario's own people and pallets
   appear on the timeline meanwhile.
3. Throughout: resident memory of every process (RSS, and PSS, which counts shared pages once),
   sampled every ``SAMPLE_S``, peak of the sum.

At the end the CCD's map (``ccd/map``) is fetched while the robots still drive and drawn with the
robots, their recent trails, their current plans and the obstacles present: the figure.
Outputs under ``--out``: ``warehouse_run.json`` (every number), ``logs/``, the robots' trace.
Exit 0 when the run completed (targets met or not: the table says), 1 with one ``error:`` line
when it could not run, 2 for a bad config. Linux only (``/proc`` for CPU and memory).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ccd_server.tools.warehouse_trips import DEPOT_XY, DOCK_XY
from sensor_nodes.routing import nodes_seeing_box
from wsn_common.polylines import path_clearance, point_ahead
from wsn_common.config import CircleShape, ScenarioConfig, load_config
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.io.endpoints import free_endpoint
from wsn_common.io.supervisor import Supervisor
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import CcdStatus, Keys, WorldCommand
from wsn_common.shapes import shape_outline

PROBE_S = 0.05
PROBE_TIMEOUT_S = 2.0
SAMPLE_S = 2.0
BOX_M = 0.3            # a box the size of a standing person or a dropped carton
AHEAD_M = 1.5          # 1.5 s ahead of a robot at 1 m/s
TAIL_M = 1.0           # ... with at least this much plan left behind the box
EVENT_TIMEOUT_S = 3.0
RECOVER_S = 1.5
ROBOT_KEEPOUT_M = 0.5  # a box is not put within radius + this of any robot
N_NODES = 2
STOP_GRACE_S = 10.0
TRAIL_S = 30.0         # the figure draws each robot's last TRAIL_S of poses
DRIVING_REASONS = ("new_goal", "map_changed", "cheaper_path", "refresh")  # plans a robot drives to its goal
TARGETS = {"reroute_p95_ms": 100.0, "status_p99_ms": 50.0, "dropped_steady": 0}


def say(text: str) -> None:
    print(f"[warehouse {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def percentile(xs, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")


class RunFailed(Exception):
    pass


# ---- processes: CPU and memory from /proc ----------------------------------------------------------
def process_tree(root: int) -> list[int]:
    """``root`` and all its descendants (by the ppid field of /proc/*/stat)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far (0 when it is gone)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def memory_kb(pid: int) -> tuple[int, int]:
    """(RSS, PSS) of ``pid`` in KiB from /proc/PID/smaps_rollup ((0, 0) when it is gone)."""
    rss = pss = 0
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Rss:"):
                rss = int(line.split()[1])
            elif line.startswith("Pss:"):
                pss = int(line.split()[1])
    except OSError:
        pass
    return rss, pss


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def role(cmd: str) -> str:
    """A short name for one of the run's processes."""
    if "tile-worker" in cmd:
        return "tile worker " + cmd.split("--tile ", 1)[1].split()[0] if "--tile " in cmd else "tile worker"
    if "ccd_server.cli run" in cmd:
        return "ccd (coordinator)"
    if "--node-index" in cmd:
        return "sensor node " + cmd.split("--node-index ", 1)[1].split()[0]
    if "sensor_nodes.cli run" in cmd:
        return "sensor-nodes (parent)"
    if "warehouse_robots" in cmd:
        return "robots (20 in one process)" if "--robots 20" in cmd else "robots"
    return cmd[:40]


class Sampler:
    """Every ``SAMPLE_S``: the processes of the run, their CPU seconds and memory."""

    def __init__(self, roots: list[int]) -> None:
        self.roots = roots
        self.samples: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)

    def snapshot(self) -> dict:
        procs = {}
        for r in self.roots:
            for pid in process_tree(r):
                rss, pss = memory_kb(pid)
                procs[pid] = {"role": role(cmdline(pid)), "cpu_s": cpu_s(pid), "rss_kb": rss, "pss_kb": pss}
        return {"t": time.time(), "procs": procs}

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append(self.snapshot())
            self._stop.wait(SAMPLE_S)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def cpu_between(a: dict, b: dict) -> dict[str, float]:
    """CPU share of one core by role between two snapshots."""
    dt = b["t"] - a["t"]
    out: dict[str, float] = {}
    for pid, p in b["procs"].items():
        before = a["procs"].get(pid, {}).get("cpu_s", 0.0)
        out[p["role"]] = out.get(p["role"], 0.0) + (p["cpu_s"] - before) / dt
    return out


# ---- the observer session ---------------------------------------------------------------------------
class Observer:
    """Plans and poses of every robot, world events, and ``ccd/status`` probes (own session)."""

    def __init__(self, cfg: ScenarioConfig, endpoint: str) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.network.prefix)
        self.bus = Bus.open(cfg.network, connect=[endpoint])
        self.lock = threading.Lock()
        self.plans: dict[str, list[tuple[float, dict]]] = {}
        self.poses: dict[str, list[tuple[float, float, float]]] = {}
        self.events: list[dict] = []
        self.status_ms: list[float] = []
        self.status_timeouts = 0
        self._probe_stop = threading.Event()
        self._probe_thread: threading.Thread | None = None
        self.bus.subscribe(self.keys.robot_path_all, self._on_path)
        self.bus.subscribe(self.keys.robot_pose_all, self._on_pose)
        self.bus.subscribe(self.keys.world_events_all, self._on_event)

    @staticmethod
    def _rid(key: str) -> str:
        return key.split("/robots/", 1)[1].split("/", 1)[0]

    def _on_path(self, key: str, payload: bytes) -> None:
        now = time.time()
        msg = json.loads(payload)
        with self.lock:
            self.plans.setdefault(self._rid(key), []).append((now, msg))

    def _on_pose(self, key: str, payload: bytes) -> None:
        p = json.loads(payload)
        with self.lock:
            self.poses.setdefault(self._rid(key), []).append((time.time(), float(p["x"]), float(p["y"])))

    def _on_event(self, key: str, payload: bytes) -> None:
        e = json.loads(payload)
        e["recv"] = time.time()
        with self.lock:
            self.events.append(e)

    def status(self) -> CcdStatus | None:
        replies = self.bus.get(self.keys.ccd_status, timeout_s=PROBE_TIMEOUT_S)
        return CcdStatus.model_validate_json(replies[0][1]) if replies else None

    def start_probe(self) -> None:
        self._probe_thread = threading.Thread(target=self._probe, name="status-probe", daemon=True)
        self._probe_thread.start()

    def _probe(self) -> None:
        while not self._probe_stop.is_set():
            t = time.perf_counter()
            replies = self.bus.get(self.keys.ccd_status, timeout_s=PROBE_TIMEOUT_S)
            dt = time.perf_counter() - t
            self.status_ms.append((dt if replies else PROBE_TIMEOUT_S) * 1e3)
            self.status_timeouts += not replies
            self._probe_stop.wait(PROBE_S)

    def stop_probe(self) -> None:
        self._probe_stop.set()
        if self._probe_thread is not None:
            self._probe_thread.join(timeout=PROBE_TIMEOUT_S + 2)

    def latest(self) -> tuple[dict[str, dict], dict[str, tuple[float, float, float]]]:
        with self.lock:
            return ({r: v[-1][1] for r, v in self.plans.items() if v},
                    {r: v[-1] for r, v in self.poses.items() if v})

    def plans_since(self, rid: str, t: float) -> list[tuple[float, dict]]:
        with self.lock:
            return [p for p in self.plans.get(rid, []) if p[0] > t]

    def events_of(self, oid: str, op: str) -> list[dict]:
        with self.lock:
            return [e for e in self.events if e["obstacle_id"] == oid and e["op"] == op]

    def command(self, op: str, oid: str, shape: dict | None = None) -> None:
        cmd = WorldCommand.model_validate({"op": op, "id": oid, **({"shape": shape} if shape else {})})
        self.bus.put(self.keys.world_commands, cmd.to_bytes(), command=True)

    def fetch_map(self) -> dict[str, np.ndarray] | None:
        replies = self.bus.get(self.keys.ccd_map, timeout_s=self.cfg.ccd.query_reply_timeout_s + 5)
        if not replies:
            return None
        with np.load(io.BytesIO(replies[0][1])) as z:
            return {k: z[k] for k in z.files}

    def close(self) -> None:
        self.stop_probe()
        self.bus.close()


# ---- reroutes ---------------------------------------------------------------------------------------------
def reroutes(cfg: ScenarioConfig, obs: Observer, until: float, rng: np.random.Generator,
             check: "callable") -> tuple[list[dict], int]:
    """Boxes on moving robots' plans until ``until``; one record per avoiding plan received."""
    clear_m = cfg.robot.radius_m - cfg.area.resolution_m
    records: list[dict] = []
    timeouts = 0
    k = 0
    while time.time() < until:
        check()
        plans, poses = obs.latest()
        now = time.time()
        moving = []
        for rid, msg in plans.items():
            pose = poses.get(rid)
            if pose is None or now - pose[0] > 0.5 or msg.get("reason") not in DRIVING_REASONS:
                continue
            wps = np.asarray(msg.get("waypoints", []), dtype=float).reshape(-1, 2)
            if len(wps) < 2 or not msg.get("final", True):
                continue
            p, left = point_ahead(wps, np.array(pose[1:]), AHEAD_M)
            if p is None or left < AHEAD_M + TAIL_M:
                continue
            others = [v for r, v in poses.items() if r != rid]
            if any(np.hypot(p[0] - o[1], p[1] - o[2]) < cfg.robot.radius_m + BOX_M + ROBOT_KEEPOUT_M for o in others):
                continue
            moving.append((rid, p))
        if not moving:
            time.sleep(0.1)
            continue
        rid, p = moving[int(rng.integers(len(moving)))]
        lo, hi = p - BOX_M / 2, p + BOX_M / 2
        oid = f"box{k}"
        k += 1
        # which nodes see the box is found after its plan: the first call compiles a kernel
        # (1.8 s on a cold numba cache), and the robot drove on meanwhile, past the box's point
        t_cmd = time.time()
        obs.command("add", oid, {"type": "rect", "min": lo.tolist(), "max": hi.tolist()})
        found = None
        while found is None and time.time() < t_cmd + EVENT_TIMEOUT_S:
            for t_recv, msg in obs.plans_since(rid, t_cmd):
                w = np.asarray(msg.get("waypoints", []), dtype=float).reshape(-1, 2)
                if len(w) >= 2 and path_clearance(w, lo, hi) >= clear_m:
                    found = (t_recv, msg)
                    break
            time.sleep(0.005)
        evs = obs.events_of(oid, "added")
        obs.command("remove", oid)
        seeing = nodes_seeing_box(cfg, lo, hi, N_NODES)
        if found is None or not evs:
            timeouts += 1
            say(f"{oid} on {rid}'s plan: no avoiding plan within {EVENT_TIMEOUT_S:g} s")
        else:
            by_node = {e["node_id"]: e["stamp"] for e in evs}
            t_ev = min([by_node[n] for n in seeing if n in by_node] or list(by_node.values()))
            t_recv, msg = found
            records.append({"id": oid, "robot": rid, "box": [lo.tolist(), hi.tolist()], "t_cmd": t_cmd,
                            "t_event": t_ev, "t_plan_recv": t_recv, "reason": msg.get("reason"),
                            "delay_ms": (t_recv - t_ev) * 1e3})
        time.sleep(RECOVER_S)
    return records, timeouts


# ---- the figure -----------------------------------------------------------------------------------------
def plot_floor(cfg: ScenarioConfig, arrays: dict[str, np.ndarray] | None, poses: dict, plans: dict,
               active_ids: set[str], t_now: float, title: str, path: Path) -> None:
    """The floor live: S (light = safe), obstacles present (red; dashed = people and pallets),
    robots (discs), their last ``TRAIL_S`` of poses and their current plans, depot and dock."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Polygon

    w, h = cfg.area.width_m, cfg.area.height_m
    fig = Figure(figsize=(10.0, 10.6), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 1)
    if arrays is not None and "S" in arrays:
        s = np.ma.masked_invalid(np.asarray(arrays["S"], dtype=float))
        ax.imshow(s, cmap="gray", vmin=0.0, vmax=1.0, extent=(0.0, w, 0.0, h), origin="upper",
                  interpolation="nearest", zorder=1)
    for ob in cfg.world.obstacles:
        timed = ob.appear_s is not None or ob.disappear_s is not None
        if timed and ob.id not in active_ids:
            continue
        style = {"fill": False, "ec": "tab:red", "lw": 0.9, "ls": "--" if timed else "-", "zorder": 4}
        if isinstance(ob.shape, CircleShape):
            ax.add_patch(Circle(ob.shape.center, ob.shape.radius, **style))
        else:
            ax.add_patch(Polygon(shape_outline(ob.shape), closed=True, **style))
    cmap = __import__("matplotlib").colormaps["tab20"]
    for k, rid in enumerate(sorted(poses, key=lambda r: int(r[1:]) if r[1:].isdigit() else 0)):
        color = cmap(k % 20)
        tr = np.asarray([(x, y) for t, x, y in poses[rid] if t >= t_now - TRAIL_S], dtype=float).reshape(-1, 2)
        if len(tr):
            ax.plot(tr[:, 0], tr[:, 1], color=color, lw=1.0, alpha=0.8, zorder=5)
            ax.add_patch(Circle(tuple(tr[-1]), cfg.robot.radius_m, fc=color, ec="black", lw=0.6, zorder=8))
            ax.text(tr[-1, 0], tr[-1, 1] + cfg.robot.radius_m + 0.25, rid, fontsize=6, ha="center", zorder=9)
        msg = plans.get(rid)
        if msg:
            wps = np.asarray(msg.get("waypoints", []), dtype=float).reshape(-1, 2)
            if len(wps) >= 2:
                ax.plot(wps[:, 0], wps[:, 1], color=color, lw=0.8, ls=":", zorder=6)
    for name, xy in (("depot", DEPOT_XY), ("dock", DOCK_XY)):
        ax.plot(*xy, marker="P", ms=11, color="tab:green", mec="black", zorder=10)
        ax.text(xy[0], xy[1] - 1.2, name, fontsize=8, ha="center", color="tab:green", zorder=10)
    ax.set_xlim(0.0, w)
    ax.set_ylim(0.0, h)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    handles = [Line2D([], [], color="tab:red", label="rack (solid), person / pallet present (dashed)"),
               Line2D([], [], ls="none", marker="o", color="tab:blue", mec="black",
                      label=f"robot (r = {cfg.robot.radius_m:g} m), trail = last {TRAIL_S:g} s"),
               Line2D([], [], ls=":", color="grey", label="current plan"),
               Line2D([], [], ls="none", marker="P", color="tab:green", mec="black", label="depot / dock")]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)


# ---- the run ---------------------------------------------------------------------------------------------
def _alive(procs: Supervisor, names: list[str], logs: Path) -> None:
    for n in names:
        code = procs.returncode(n)
        if code is not None:
            raise RunFailed(f"{n} exited with status {code} (see {logs / (n + '.log')})")


def run(config: str, cfg: ScenarioConfig, n_robots: int, duration_s: float, steady_s: float, seed: int,
        out: Path, figure: Path, warmup_timeout_s: float) -> dict:
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    ep = free_endpoint()
    n_sensors = len(scenario_sensors(cfg))
    procs = Supervisor(stop_grace_s=STOP_GRACE_S, kind="warehouse process")
    obs: Observer | None = None
    sampler: Sampler | None = None
    trace = out / "robots_trace.json"
    trace.unlink(missing_ok=True)
    try:
        ccd_cmd = ["ccd-server", "run", "--config", config, "--listen", ep]
        nodes_cmd = ["sensor-nodes", "run", "--config", config, "--nodes", str(N_NODES), "--connect", ep]
        say("starting: " + " ".join(ccd_cmd))
        procs.start("ccd", [sys.executable, "-m", "ccd_server.cli", *ccd_cmd[1:]], log_path=logs / "ccd.log")
        say("starting: " + " ".join(nodes_cmd))
        procs.start("nodes", [sys.executable, "-m", "sensor_nodes.cli", *nodes_cmd[1:]], log_path=logs / "nodes.log")
        sampler = Sampler([procs.pid("ccd"), procs.pid("nodes")])
        sampler.start()
        obs = Observer(cfg, ep)
        t_start = time.time()
        need = 2 * cfg.aggregation.window_readings * n_sensors
        st = None
        while time.time() < t_start + warmup_timeout_s:
            _alive(procs, ["ccd", "nodes"], logs)
            st = obs.status()
            if st and st.sensors_alive == n_sensors and st.readings_applied >= need and all(
                    t.readings_applied >= need / (2 * len(st.tiles)) for t in st.tiles):
                break  # every tile too: a tile that never took the nodes' announcements applies nothing
            time.sleep(0.5)
        else:
            tiles = "" if st is None else "; tiles: " + ", ".join(
                f"{t.id} applied {t.readings_applied:,} rejected {t.readings_rejected:,}" for t in st.tiles)
            raise RunFailed(f"the map did not warm up within {warmup_timeout_s:g} s (last status: "
                            f"{'none' if st is None else f'{st.sensors_alive} sensors alive, {st.readings_applied:,} applied, rejected {st.rejected_reasons}'}{tiles})")
        warm_s = time.time() - t_start
        say(f"map warm after {warm_s:.1f} s: {st.sensors_alive} sensors, {st.readings_applied:,} readings applied, "
            f"{st.readings_dropped:,} dropped, {st.readings_rejected:,} rejected during start-up")
        time.sleep(2.0)  # past the warm-up's last bursts
        s0, c0 = obs.status(), sampler.snapshot()
        obs.start_probe()
        time.sleep(steady_s)
        s1, c1 = obs.status(), sampler.snapshot()
        if s0 is None or s1 is None:
            raise RunFailed("no ccd/status reply around the steady window")
        steady = {"seconds": c1["t"] - c0["t"], "applied": s1.readings_applied - s0.readings_applied,
                  "received": s1.readings_received - s0.readings_received,
                  "dropped": s1.readings_dropped - s0.readings_dropped,
                  "rejected": s1.readings_rejected - s0.readings_rejected,
                  "lost": s1.readings_lost - s0.readings_lost, "cpu": cpu_between(c0, c1),
                  "status_ms": list(obs.status_ms)}
        say(f"steady, map only ({steady['seconds']:.0f} s): {steady['applied'] / steady['seconds']:,.0f} readings/s "
            f"applied, {steady['dropped']} dropped, {steady['rejected']} rejected, {steady['lost']} lost")
        warm_map = obs.fetch_map()  # the figure falls back on it when a busy CCD misses the last one
        say(f"starting {n_robots} robots")
        n_probe0 = len(obs.status_ms)
        procs.start("robots", [sys.executable, "-m", "ccd_server.tools.warehouse_robots", "--config", config,
                               "--connect", ep, "--robots", str(n_robots), "--seed", str(seed),
                               "--duration-s", str(duration_s + 120), "--trace", str(trace)],
                    log_path=logs / "robots.log")
        sampler.roots.append(procs.pid("robots"))
        t_r = time.time()
        while len(obs.latest()[0]) < n_robots and time.time() < t_r + 60:
            _alive(procs, ["ccd", "nodes", "robots"], logs)
            time.sleep(0.5)
        say(f"{len(obs.latest()[0])}/{n_robots} robots have plans after {time.time() - t_r:.1f} s")
        s2, c2 = obs.status(), sampler.snapshot()
        rng = np.random.default_rng(seed)
        records, timeouts = reroutes(cfg, obs, time.time() + duration_s, rng,
                                     lambda: _alive(procs, ["ccd", "nodes", "robots"], logs))
        s3, c3 = obs.status(), sampler.snapshot()
        plans, _ = obs.latest()
        with obs.lock:
            poses = {r: list(v) for r, v in obs.poses.items()}
            active = set()
            for e in sorted(obs.events, key=lambda e: e["recv"]):
                if e["node_id"] != "node0":
                    continue
                if e["op"] in ("appeared", "added"):
                    active.add(e["obstacle_id"])
                elif e["op"] in ("disappeared", "removed"):
                    active.discard(e["obstacle_id"])
        t_fig = time.time()
        arrays = None
        for _ in range(3):  # a busy coordinator may miss one reply's deadline
            arrays = obs.fetch_map()
            if arrays is not None:
                break
        fetch_s = time.time() - t_fig
        map_when = "map fetched at the end"
        if arrays is None and warm_map is not None:
            arrays, map_when = warm_map, "no reply to ccd/map at the end: the map shown is the warm one"
        if arrays is not None:
            np.savez_compressed(out / "live_map.npz", **arrays)
        obs.stop_probe()
        driving_status = obs.status_ms[n_probe0:]
        delays = [r["delay_ms"] for r in records]
        if s2 is None or s3 is None:
            raise RunFailed("no ccd/status reply around the driving window")
        drive = {"seconds": c3["t"] - c2["t"], "applied": s3.readings_applied - s2.readings_applied,
                 "dropped": s3.readings_dropped - s2.readings_dropped,
                 "rejected": s3.readings_rejected - s2.readings_rejected,
                 "filtered": s3.readings_filtered - s2.readings_filtered,
                 "lost": s3.readings_lost - s2.readings_lost, "cpu": cpu_between(c2, c3),
                 "reroute_ms": delays, "reroute_timeouts": timeouts, "records": records,
                 "status_ms": driving_status, "status_timeouts": obs.status_timeouts,
                 "robots_seen": sorted(s3.robots)}
        say(f"driving ({drive['seconds']:.0f} s): reroute p50 {percentile(delays, 50):.0f} ms p95 "
            f"{percentile(delays, 95):.0f} ms ({len(delays)} events, {timeouts} without a plan); status p99 "
            f"{percentile(driving_status, 99):.0f} ms; {drive['dropped']} readings dropped")
        procs.stop()  # SIGTERM: the robots leave and write their trace, then the CCD and the nodes stop
        sampler.close()
        peak = max(sampler.samples, key=lambda s: sum(p["pss_kb"] for p in s["procs"].values()))
        mem = {}
        for p in peak["procs"].values():
            m = mem.setdefault(p["role"], {"rss_mb": 0.0, "pss_mb": 0.0})
            m["rss_mb"] += p["rss_kb"] / 1024
            m["pss_mb"] += p["pss_kb"] / 1024
        robots = json.loads(trace.read_text())["robots"] if trace.exists() else {}
        legs = [leg for r in robots.values() for leg in r["legs"]]
        title = (f"warehouse live: {n_sensors:,} sonars ({cfg.sensor_model.max_range_m:g} m, "
                 f"{cfg.nodes.rate_hz:g} Hz), {cfg.area.resolution_m * 100:g} cm raster, tiles {cfg.ccd.tiles}, "
                 f"{n_robots} robots; t = {t_fig - t_r:.0f} s after the robots started; load average "
                 f"{os.getloadavg()[0]:.0f}\n"
                 f"reroute p95 {percentile(delays, 95):.0f} ms ({len(delays)} boxes), status p99 "
                 f"{percentile(driving_status, 99):.0f} ms, {drive['dropped']} readings dropped while driving, "
                 f"{steady['dropped']} in the map-only window\n{map_when if arrays is not None else 'no map reply'}")
        plot_floor(cfg, arrays, poses, plans, active, t_fig, title, figure)
        say(f"figure: {figure}")
        return {"config": config, "robots": n_robots, "sensors": n_sensors, "seed": seed, "warm_s": warm_s,
                "startup_status": st.model_dump() if st else None, "steady": steady, "drive": drive,
                "memory_peak": mem, "memory_peak_total": {
                    "rss_mb": sum(m["rss_mb"] for m in mem.values()), "pss_mb": sum(m["pss_mb"] for m in mem.values())},
                "legs": {"done": len(legs), "arrived": sum(leg["arrived"] for leg in legs),
                         "by_kind": {k: sum(leg["arrived"] for leg in legs if leg["kind"] == k)
                                     for k in ("pick", "dock", "depot")},
                         "distance_m": sum(r["distance_m"] for r in robots.values())},
                "map_fetch_s": fetch_s, "load_avg": os.getloadavg(), "figure": str(figure),
                "memory_samples": len(sampler.samples)}
    finally:
        if obs is not None:
            obs.close()
        if sampler is not None:
            sampler.close()
        procs.stop()


def summary_rows(res: dict) -> list[tuple[str, str, str]]:
    """(metric, measured, target) lines of the report."""
    st, dr = res["steady"], res["drive"]
    rows = [
        ("readings/s applied, map only", f"{st['applied'] / st['seconds']:,.0f}", ""),
        ("readings dropped / rejected / lost, map only", f"{st['dropped']} / {st['rejected']} / {st['lost']}", "0"),
        ("readings/s applied, robots driving", f"{dr['applied'] / dr['seconds']:,.0f}", ""),
        ("readings dropped / rejected / lost, robots driving", f"{dr['dropped']} / {dr['rejected']} / {dr['lost']}",
         "0"),
        ("readings filtered (robots' own echoes)", f"{dr['filtered']:,}", ""),
        ("reroute p50 / p95 / max ms", f"{percentile(dr['reroute_ms'], 50):.0f} / "
                                      f"{percentile(dr['reroute_ms'], 95):.0f} / "
                                      f"{max(dr['reroute_ms']) if dr['reroute_ms'] else float('nan'):.0f}",
         f"p95 <= {TARGETS['reroute_p95_ms']:g}"),
        ("reroutes measured / without a plan in 3 s", f"{len(dr['reroute_ms'])} / {dr['reroute_timeouts']}", ""),
        ("status p50 / p99 / max ms (robots driving)", f"{percentile(dr['status_ms'], 50):.0f} / "
                                                       f"{percentile(dr['status_ms'], 99):.0f} / "
                                                       f"{max(dr['status_ms']) if dr['status_ms'] else float('nan'):.0f}",
         f"p99 <= {TARGETS['status_p99_ms']:g}"),
        ("status p99 ms (map only)", f"{percentile(st['status_ms'], 99):.0f}", ""),
        ("legs arrived / ended (pick, dock, depot arrived)",
         f"{res['legs']['arrived']} / {res['legs']['done']} ({res['legs']['by_kind']['pick']}, "
         f"{res['legs']['by_kind']['dock']}, {res['legs']['by_kind']['depot']})", ""),
        ("memory peak, all processes: RSS / PSS MB", f"{res['memory_peak_total']['rss_mb']:.0f} / "
                                                     f"{res['memory_peak_total']['pss_mb']:.0f}", ""),
    ]
    for name, cpu in sorted(dr["cpu"].items()):
        mem = res["memory_peak"].get(name, {})
        rows.append((f"{name}: CPU (share of a core, driving / map only), PSS MB",
                     f"{cpu:.2f} / {st['cpu'].get(name, 0.0):.2f}, {mem.get('pss_mb', 0.0):.0f}", ""))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/warehouse.toml")
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--duration-s", type=float, default=120.0, help="robots driving, with reroute events")
    ap.add_argument("--steady-s", type=float, default=20.0, help="map-only steady window before the robots")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/warehouse")
    ap.add_argument("--figure", default=None, help="default: OUT/warehouse_live.png")
    ap.add_argument("--warmup-timeout-s", type=float, default=120.0)
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        if args.robots < 1 or args.duration_s <= 0 or args.steady_s <= 0:
            raise ConfigError("--robots, --duration-s and --steady-s must be positive")
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    figure = Path(args.figure) if args.figure else out / "warehouse_live.png"
    try:
        res = run(args.config, cfg, args.robots, args.duration_s, args.steady_s, args.seed, out, figure,
                  args.warmup_timeout_s)
    except RunFailed as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    (out / "warehouse_run.json").write_text(json.dumps(res, indent=1, default=float), encoding="utf-8")
    print("| metric | measured | target |\n|---|---|---|")
    for name, value, goal in summary_rows(res):
        print(f"| {name} | {value} | {goal} |")
    print(f"\nload average during the run: {', '.join(f'{x:.1f}' for x in res['load_avg'])}; "
          f"results: {out / 'warehouse_run.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
