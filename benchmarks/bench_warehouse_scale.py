"""The paper's own layout on a 50 m x 50 m warehouse (160,000 sensors) as tile workers on Zenoh.

``configs/warehouse_paper.toml``: 0.25 m cells (40,000), the paper's 0.3 m sonars at every
cell's corners, racks, a 2000 x 2000 raster. One machine cannot run it at the paper's 20 Hz, so
this benchmark runs it at a reduced rate and *measures* what 20 Hz would need.

1. **One tile, offline** (this process, CPU time): the readings of one interior tile's sensors
   from the sonar simulator on the racks, windows filled first, then rounds at 20 Hz stamps.
   Per round: the kernel's CPU per reading; the update the worker sends -- bytes of the old
   dirty-rectangle format (the whole tile, int64) and of the changed-points format
   (``tile_update``), the worker's CPU to build it and the coordinator's to decode and stitch
   it; and the coordinator's ``ccd/map/updates`` (every ``ccd.update_publish_interval_s``):
   before, over the bounding box of the changes, which at 20 Hz is the whole raster; now over
   the changed points only (``map_feed.map_update_at``).
2. **Live**: ``ccd-server run --tiles 4x4 --no-nav --no-baselines`` and ``sensor-nodes run
   --nodes 4 --rate R`` on a free loopback port. CPU seconds (user + system, psutil) of every
   process over an idle window and then over a measuring window at rate ``R``; readings per
   tile from each worker's ``ccd/tiles/{id}/status``; update bytes by subscribing to
   ``ccd/tiles/*/sums``; resident memory per process. "Kept up": nothing dropped in the measuring
   window and less than a second's readings pending at its end (what the workers shed before it,
   while the nodes start and 16 workers load their placements on a loaded machine, is reported
   apart).

Cores at 20 Hz, term by term, each a measured cost times its 20 Hz rate: workers = the
kernel's CPU per reading (offline) x deliveries per round (routing: every sensor, to each tile
its cone reaches) x 20, + updates per second x CPU per full-round update (offline), + their
fixed cost (live, idle); coordinator = update bytes per second x its live CPU per byte received
(all of it: an upper bound) + ``ccd/map/updates`` (offline: the scan for changed points + a cost
per changed point); nodes (the simulation, listed apart from the CCD) = deliveries x their live
CPU per delivery. The live all-inclusive CPU per applied reading is printed as an upper bound:
at a reduced rate the workers' fixed costs dominate it. ``--from-json FILE`` rebuilds the tables
from an earlier run's ``--json-out``.

    .venv/bin/python benchmarks/bench_warehouse_scale.py [--quick] [--tiles 4x4] [--rate 1] [--nodes 4]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import Processes, ROOT, free_endpoint, median, say, table, target, wait_until

NAME = "bench_warehouse_scale"
CONFIG = ROOT / "configs" / "warehouse_paper.toml"
TILES = "4x4"
TILE_OFFLINE = "r1c1"      # an interior tile: its border sensors are shared on four sides
RATE_HZ = 1.0              # the live run's node rate (the paper's is 20 Hz)
NODES = 4
TARGET_HZ = 20.0
OFFLINE_ROUNDS = 10
UP_TIMEOUT_S = 600.0       # 16 workers each build their tile's cones (~4 CPU-s each)
STOP_GRACE_S = 30.0        # the CCD stops its workers (SIGTERM, SIGKILL after 5 s) before it exits
LEASE_S = 5.0              # Zenoh lease of every process: 17 processes starting on 2 shared cores can
                           # starve a session's keep-alives for more than the default 1 s
IDLE_S = 5.0
# the dirty-rectangle tile format the changed-points one replaced (WSNT, removed from the protocol):
# a 40-byte header ("<4sBBHQdIIII": magic, version, flags, map version, scale, the rectangle) and
# 16 bytes per point of the rectangle (two int64 sums); kept here only as the comparison's baseline
OLD_FORMAT_HEADER_BYTES = 40
WARM_S = 8.0
MEASURE_S = 30.0


# ---- 1. one tile, offline ---------------------------------------------------------------------
def offline(cfg, tiles: str, rounds: int) -> dict:
    from ccd_server.mapping.fuzzy_map import FuzzyMap
    from ccd_server.mapping.stitched_map import StitchedMap
    from ccd_server.mapping.tile_update import changed_points
    from wsn_common.tile_updates import TileUpdate, decode_tile_update, encode_tile_update
    from ccd_server.service.map_feed import map_update, map_update_at, quantise_safe
    from sensor_nodes.sonar import SonarSimulator
    from wsn_common.cone_footprints import ConeFootprints
    from wsn_common.geometry import Grid, scenario_sensors
    from wsn_common.regions import DirtyRegion
    from wsn_common.tiling import TileLayout, bbox_meets
    from wsn_common.world import World

    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    whole = ConeFootprints.of(grid, sensors, cfg.sensor_model)
    layout = TileLayout.of(grid, tiles)
    tile = layout.tile(TILE_OFFLINE if TILE_OFFLINE in layout.ids else layout.ids[0])
    mine = np.flatnonzero(bbox_meets(whole.bbox, tile.region)).astype(np.int64)
    fmap = FuzzyMap(grid, sensors, cfg.sensor_model, cfg.aggregation, window=tile.region, max_cover=whole.max_cover)
    sim = SonarSimulator(sensors, cfg.sensor_model, cfg.world.seed)
    geo = World(cfg.world, grid).geometry()
    period = 1.0 / TARGET_HZ
    warm = cfg.aggregation.window_readings
    say(NAME, f"offline: tile {tile.id} {tile.region.as_list()}, {mine.size:,} sensors reach it; "
              f"{warm} rounds to fill the windows, {rounds} measured")
    pool = [sim.read(geo, k * period).ranges[mine] for k in range(warm + rounds)]
    for k in range(warm):
        fmap.apply(mine, pool[k], np.full(mine.size, k * period))
    sent = np.zeros_like(fmap.sums())  # the worker's first update is full: against zeros
    stitched = StitchedMap(grid.shape, cfg.aggregation)
    seq = 1
    first = encode_tile_update(TileUpdate(1, seq, 0, fmap.scale, tile.region, True, *changed_points(fmap.sums(), sent)))
    full_snapshot = _full_bytes(fmap, tile)
    stitched.apply(decode_tile_update(first))
    stitched.take_changed_points()  # the full update: from here on point by point
    levels = quantise_safe(stitched.sets(DirtyRegion.full(grid.shape)).S)
    rows = []
    for k in range(warm, warm + rounds):
        t0 = time.process_time()
        dirty = fmap.apply(mine, pool[k], np.full(mine.size, k * period))
        t1 = time.process_time()
        index, values = changed_points(fmap.sums(), sent, dirty)
        seq += 1
        payload = encode_tile_update(TileUpdate(1, seq, seq - 1, fmap.scale, tile.region, False, index, values))
        t2 = time.process_time()
        stitched.apply(decode_tile_update(payload))
        t3 = time.process_time()
        flat = stitched.take_changed_points()  # once per ccd/map/updates: a scan of the raster
        t4 = time.process_time()
        map_update_at(seq, seq - 1, flat, grid, stitched.safe_at(flat), levels,
                      block_points=cfg.ccd.update_block_points, compress=cfg.ccd.update_compress)
        t5 = time.process_time()
        rows.append({"kernel_s": t1 - t0, "encode_s": t2 - t1, "stitch_s": t3 - t2, "take_s": t4 - t3,
                     "map_update_s_per_point": (t5 - t4) / max(flat.size, 1),
                     "bytes": len(payload),
                     "old_bytes": OLD_FORMAT_HEADER_BYTES + 16 * dirty.size, "changed_values": int(index[0].size + index[1].size),
                     "changed_points": int(np.union1d(index[0], index[1]).size)})
    exact = bool(np.array_equal(stitched.sums(tile.region), fmap.sums()))
    # before: the coordinator's ccd/map/updates over the bounding box of the changes, which at
    # 20 Hz is the whole raster every time
    full = DirtyRegion.full(grid.shape)
    costs = []
    for _ in range(3):
        t0 = time.process_time()
        levels[...] = 0  # as if every block changed
        map_update(2, 1, full, grid, stitched.sets(full).S, levels, block_points=cfg.ccd.update_block_points,
                   compress=cfg.ccd.update_compress)
        costs.append(time.process_time() - t0)
    n_points = tile.region.size
    # every sensor reads every round; a reading goes to each tile its cone reaches
    routed = int(sum(bbox_meets(whole.bbox, t.region).sum() for t in layout.tiles))
    out = {"tile": tile.id, "deliveries_per_round": routed, "tile_points": n_points, "tile_sensors": int(mine.size),
           "kernel_s_per_reading": median([r["kernel_s"] for r in rows]) / mine.size,
           "encode_s": median([r["encode_s"] for r in rows]), "stitch_s": median([r["stitch_s"] for r in rows]),
           "bytes": median([r["bytes"] for r in rows]), "old_bytes": median([r["old_bytes"] for r in rows]),
           "changed_points": median([r["changed_points"] for r in rows]),
           "changed_values": median([r["changed_values"] for r in rows]),
           "first_update_bytes": len(first), "snapshot_bytes": full_snapshot,
           "map_updates_full_s": median(costs), "map_update_take_s": median([r["take_s"] for r in rows]),
           "map_update_s_per_point": median([r["map_update_s_per_point"] for r in rows]),
           "stitched_exact": exact, "rounds": rows}
    del fmap, stitched
    gc.collect()
    return out


def _full_bytes(fmap, tile) -> int:
    from ccd_server.mapping.tile_update import nonzero_points
    from wsn_common.tile_updates import TileUpdate, encode_tile_update

    index, values = nonzero_points(fmap.sums())
    return len(encode_tile_update(TileUpdate(1, 1, 1, fmap.scale, tile.region, True, index, values)))


# ---- 2. live ----------------------------------------------------------------------------------
@contextlib.contextmanager
def _reaped(pids: set[int]):
    """On the way out, kill the tile workers of ours still alive (by pid): a worker still
    building its cones does not watch its parent yet, so it would outlive a killed CCD."""
    import psutil

    try:
        yield
    finally:
        for pid in pids:
            try:
                p = psutil.Process(pid)
                if "tile-worker" in " ".join(p.cmdline()):
                    p.kill()
            except psutil.NoSuchProcess:
                pass

def _tree(pid: int):
    import psutil

    try:
        p = psutil.Process(pid)
        return [p] + p.children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _cpu(procs) -> dict[int, float]:
    import psutil

    out = {}
    for p in procs:
        try:
            t = p.cpu_times()
            out[p.pid] = t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return out


def _rss_mb(procs) -> dict[int, float]:
    import psutil

    out = {}
    for p in procs:
        try:
            out[p.pid] = p.memory_info().rss / 2**20
        except psutil.NoSuchProcess:
            pass
    return out


def _tile_statuses(bus) -> dict[str, dict]:
    return {k.split("/")[-2]: json.loads(p) for k, p in bus.get("wsn/ccd/tiles/*/status", 3.0)}


def live(tiles: str, rate_hz: float, nodes: int, measure_s: float, workdir: Path) -> dict:
    from wsn_common.tile_updates import decode_tile_update
    from wsn_common.config import load_config
    from wsn_common.io.zenoh_bus import Bus

    cfg = load_config(CONFIG)
    n_tiles = int(tiles.split("x")[0]) * int(tiles.split("x")[1])
    ep = free_endpoint()
    seen_workers: set[int] = set()
    with Processes(stop_grace_s=STOP_GRACE_S) as procs, _reaped(seen_workers):
        ccd = procs.start(["ccd_server.cli", "run", "--config", str(CONFIG), "--listen", ep, "--tiles", tiles,
                           "--no-nav", "--no-baselines", "--report-s", "3600", "--log-level", "WARNING",
                           "--set", f"network.lease_s={LEASE_S}"],
                          workdir / "ccd.log")
        bus = Bus.open(cfg.network, connect=[ep])
        try:
            say(NAME, f"live: waiting for {n_tiles} tile workers (each builds its cones)")
            t_start = time.monotonic()
            def up():
                seen_workers.update(p.pid for p in _tree(ccd.pid)[1:])
                return len(_tile_statuses(bus)) == n_tiles
            if not wait_until(up, timeout_s=UP_TIMEOUT_S, interval_s=1.0):
                raise RuntimeError(f"the tile workers did not come up in {UP_TIMEOUT_S:.0f} s; see {workdir / 'ccd.log'}")
            up_s = time.monotonic() - t_start
            worker_pids = {p.pid for p in _tree(ccd.pid)[1:]}
            say(NAME, f"live: {n_tiles} workers up in {up_s:.0f} s; idle window {IDLE_S:.0f} s")
            ccd_procs = _tree(ccd.pid)
            c0 = _cpu(ccd_procs)
            time.sleep(IDLE_S)
            c1 = _cpu(ccd_procs)
            idle = {pid: (c1[pid] - c0[pid]) / IDLE_S for pid in c1 if pid in c0}
            node = procs.start(["sensor_nodes.cli", "run", "--config", str(CONFIG), "--connect", ep,
                                "--nodes", str(nodes), "--rate", str(rate_hz), "--log-level", "WARNING",
                                "--set", f"network.lease_s={LEASE_S}"],
                               workdir / "nodes.log")
            n_sensors = 160_000

            def placed():
                st = _tile_statuses(bus)
                return len(st) == n_tiles and all(s["sensors_alive"] == n_sensors for s in st.values())
            if not wait_until(placed, timeout_s=UP_TIMEOUT_S, interval_s=1.0):
                raise RuntimeError("the workers did not accept the nodes' placements")
            sums = {"bytes": 0, "updates": 0, "values": 0}
            lock = threading.Lock()

            def on_sums(key, payload):
                u = decode_tile_update(payload)
                with lock:
                    sums["bytes"] += len(payload)
                    sums["updates"] += 1
                    sums["values"] += u.n_changed
            bus.subscribe("wsn/ccd/tiles/*/sums", on_sums)
            say(NAME, f"live: {nodes} nodes at {rate_hz:g} Hz; warming {WARM_S:.0f} s, measuring {measure_s:.0f} s")
            time.sleep(WARM_S)
            all_procs = _tree(ccd.pid) + _tree(node.pid)
            st0, cpu0 = _tile_statuses(bus), _cpu(all_procs)
            with lock:
                s0 = dict(sums)
            t0 = time.monotonic()
            time.sleep(measure_s)
            st1, cpu1 = _tile_statuses(bus), _cpu(all_procs)
            dt = time.monotonic() - t0
            with lock:
                s1 = dict(sums)
            rss = _rss_mb(all_procs)
        finally:
            bus.close()
    node_pids = {p.pid for p in all_procs} - {p.pid for p in ccd_procs}
    cpu = {pid: cpu1[pid] - cpu0[pid] for pid in cpu1 if pid in cpu0}
    per_tile = {}
    for tid in st1:
        a, b = st0.get(tid, {}), st1[tid]
        # dropped: in the measuring window; dropped_before: while the nodes started and the
        # windows filled (the workers still loading their placements), before it
        per_tile[tid] = {"received": b["readings_received"] - a.get("readings_received", 0),
                         "applied": b["readings_applied"] - a.get("readings_applied", 0),
                         "dropped": b["readings_dropped"] - a.get("readings_dropped", 0),
                         "dropped_before": a.get("readings_dropped", 0), "pending": b["readings_pending"]}
    workers = [pid for pid in cpu if pid in worker_pids]
    w_cpu = sum(cpu[p] for p in workers)
    w_idle = sum(idle.get(p, 0.0) for p in workers)
    received = sum(t["received"] for t in per_tile.values())
    applied = sum(t["applied"] for t in per_tile.values())
    coord_cpu = cpu.get(ccd.pid, 0.0)
    node_cpu = sum(cpu[p] for p in cpu if p in node_pids)
    return {"tiles": tiles, "rate_hz": rate_hz, "nodes": nodes, "up_s": up_s, "measure_s": dt,
            "per_tile": per_tile, "received": received, "applied": applied,
            "worker_cpu_s": w_cpu, "worker_idle_cpu_per_s": w_idle, "coordinator_cpu_s": coord_cpu,
            "coordinator_idle_cpu_per_s": idle.get(ccd.pid, 0.0), "node_cpu_s": node_cpu,
            "update_bytes": s1["bytes"] - s0["bytes"], "updates": s1["updates"] - s0["updates"],
            "update_values": s1["values"] - s0["values"],
            "worker_rss_mb": [rss[p] for p in workers if p in rss], "coordinator_rss_mb": rss.get(ccd.pid, 0.0),
            "node_rss_mb": sum(rss[p] for p in node_pids if p in rss),
            "dropped": sum(t["dropped"] for t in per_tile.values()),
            "dropped_before": sum(t["dropped_before"] for t in per_tile.values()),
            "pending": sum(t["pending"] for t in per_tile.values()),
            "worker_cpu_s_each": sorted(cpu[p] for p in workers)}


# ---- the estimate -----------------------------------------------------------------------------
def cores_at(off: dict, lv: dict, n_tiles: int, hz: float) -> dict:
    """The cores ``hz`` would need, term by term (see the module docstring).

    Readings: the kernel's CPU per reading (offline, this floor's cones) times the deliveries,
    plus the workers' fixed cost (live, idle: status, expiry sweeps, the update loop). At a
    reduced rate on a shared machine the live marginal cost per reading is lost in that fixed
    cost, so the live all-inclusive figure (every CPU second of the workers over the readings
    they applied) is reported beside it as an upper bound, not used."""
    dt = lv["measure_s"]
    deliveries_per_s = off["deliveries_per_round"] * hz  # not the live count: nodes lag under load
    all_in_w = lv["worker_cpu_s"] / max(lv["applied"], 1)
    updates_per_s = n_tiles * min(hz, 1.0 / off["publish_interval_s"])
    w_readings = deliveries_per_s * off["kernel_s_per_reading"]
    w_updates = updates_per_s * off["encode_s"]
    workers = lv["worker_idle_cpu_per_s"] + w_readings + w_updates
    bytes_per_s = updates_per_s * off["bytes"]
    # the coordinator's every CPU second over the bytes it received (its idle cost included)
    per_byte_c = lv["coordinator_cpu_s"] / max(lv["update_bytes"], 1)
    # ccd/map/updates every update_publish_interval_s over the points changed meanwhile: at most
    # the sum of each tile's changes over the rounds in between (the same points mostly recur)
    rounds_between = max(1.0, hz * off["update_publish_interval_s"])
    points_per_map_update = min(n_tiles * rounds_between * off["changed_points"], n_tiles * off["tile_points"])
    map_updates = ((off["map_update_take_s"] + points_per_map_update * off["map_update_s_per_point"])
                   / off["update_publish_interval_s"])
    map_updates_before = off["map_updates_full_s"] / off["update_publish_interval_s"]
    c_updates = bytes_per_s * per_byte_c
    coordinator = c_updates + map_updates
    per_delivery_n = lv["node_cpu_s"] / max(lv["received"], 1)
    nodes = deliveries_per_s * per_delivery_n
    return {"hz": hz, "deliveries_per_s": deliveries_per_s, "worker_all_in_us_per_reading": all_in_w * 1e6,
            "workers_readings": w_readings, "workers_readings_all_in": deliveries_per_s * all_in_w,
            "workers_updates": w_updates, "workers": workers,
            "updates_per_s": updates_per_s, "update_mb_per_s": bytes_per_s / 2**20,
            "coordinator_ns_per_byte": per_byte_c * 1e9, "coordinator_updates": c_updates,
            "coordinator_map_updates": map_updates, "points_per_map_update": points_per_map_update, "coordinator_map_updates_before": map_updates_before,
            "coordinator": coordinator, "node_us_per_delivery": per_delivery_n * 1e6, "nodes": nodes,
            "ccd": workers + coordinator, "total": workers + coordinator + nodes}


def run(quick: bool, tiles: str = TILES, rate_hz: float = RATE_HZ, measure_s: float | None = None,
        nodes: int = NODES) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    measure = measure_s if measure_s is not None else (10.0 if quick else MEASURE_S)
    off = offline(cfg, tiles, 4 if quick else OFFLINE_ROUNDS)
    off["publish_interval_s"] = cfg.ccd.tile_publish_interval_s
    off["update_publish_interval_s"] = cfg.ccd.update_publish_interval_s
    say(NAME, f"offline: update {off['bytes'] / 1e3:,.0f} kB (dirty rectangle {off['old_bytes'] / 1e6:.1f} MB), "
              f"{off['changed_points']:,.0f} of {off['tile_points']:,} points changed; kernel "
              f"{off['kernel_s_per_reading'] * 1e6:.2f} us/reading; stitched exact: {off['stitched_exact']}")
    with tempfile.TemporaryDirectory(prefix="wsn-bench-warehouse-") as tmp:
        lv = live(tiles, rate_hz, nodes, measure, Path(tmp))
    return result(off, lv)


def result(off: dict, lv: dict) -> dict:
    """Tables and targets from the measurements (also ``--from-json`` of an earlier run's file)."""
    tiles, rate_hz, nodes = lv["tiles"], lv["rate_hz"], lv["nodes"]
    n_tiles = int(tiles.split("x")[0]) * int(tiles.split("x")[1])
    est = cores_at(off, lv, n_tiles, TARGET_HZ)
    dt = lv["measure_s"]
    kept_up = lv["dropped"] == 0 and lv["pending"] < lv["received"] / dt  # under a second's backlog
    if "dropped_before" in lv:  # the window's drops (an earlier run's file counted the start-up's too)
        dropped_note = f"dropped {lv['dropped']:,} in the window ({lv['dropped_before']:,} before it, while the nodes started)"
    else:
        dropped_note = f"dropped {lv['dropped']:,} in all"
    per_reading_us = est["worker_all_in_us_per_reading"]
    node_us = est["node_us_per_delivery"]
    say(NAME, f"live: {lv['received'] / dt:,.0f} deliveries/s, workers {lv['worker_cpu_s'] / dt:.2f} cores, "
              f"coordinator {lv['coordinator_cpu_s'] / dt:.2f}, nodes {lv['node_cpu_s'] / dt:.2f}; "
              f"20 Hz would need {est['ccd']:.1f} CCD cores + {est['nodes']:.1f} for the simulated nodes")
    tables = [
        table(f"One {tiles} tile of the 160,000-sensor floor, offline, per 20 Hz round (tile {off['tile']}, "
              f"{off['tile_sensors']:,} sensors reach it)",
              ["quantity", "value"],
              [["kernel CPU per reading (us)", off["kernel_s_per_reading"] * 1e6],
               ["points changed per round", f"{off['changed_points']:,.0f} of {off['tile_points']:,} "
                                            f"({off['changed_points'] / off['tile_points']:.1%})"],
               ["update before: the dirty rectangle's int64 sums (bytes)", off["old_bytes"]],
               ["update now: the changed points (bytes)", off["bytes"]],
               ["  reduction", f"{off['old_bytes'] / off['bytes']:.1f}x"],
               ["first (full) update / snapshot reply (bytes)", f"{off['first_update_bytes']:,} / {off['snapshot_bytes']:,}"],
               ["worker CPU to build an update (ms)", off["encode_s"] * 1e3],
               ["coordinator CPU to decode and stitch it (ms)", off["stitch_s"] * 1e3],
               ["coordinator ccd/map/updates before: the whole raster (ms)", off["map_updates_full_s"] * 1e3],
               ["coordinator ccd/map/updates now: scan for the changed points (ms, once per update)",
                off["map_update_take_s"] * 1e3],
               ["  + per changed point (ns)", off["map_update_s_per_point"] * 1e9],
               ["stitched tile == worker's sums, bit for bit", "yes" if off["stitched_exact"] else "NO"]],
              ["CPU time (process_time) of this process; sonar simulator on the racks, 1 cm noise, windows full",
               "changed points: per channel the points whose int64 sum differs from what was last sent "
               "(delta-coded zlib indices + exact values): lossless"]),
        table(f"Live: {tiles} tile workers on Zenoh, {nodes} node processes at {rate_hz:g} Hz "
              f"(measured over {dt:.0f} s)",
              ["process", "count", "CPU cores used", "CPU per reading (us)", "RSS MB (each)"],
              [["tile workers", len(lv["worker_rss_mb"]), lv["worker_cpu_s"] / dt, f"{per_reading_us:.2f} per applied (all-in)",
                f"{median(lv['worker_rss_mb']):.0f} (max {max(lv['worker_rss_mb'], default=0):.0f})"],
               ["coordinator", 1, lv["coordinator_cpu_s"] / dt, "-", f"{lv['coordinator_rss_mb']:.0f}"],
               ["sensor nodes (simulated)", nodes, lv["node_cpu_s"] / dt, f"{node_us:.2f} per delivery",
                f"{lv['node_rss_mb'] / max(nodes, 1):.0f}"]],
              [f"{lv['received'] / dt:,.0f} readings/s delivered to tiles, {lv['applied'] / dt:,.0f} applied; "
               f"kept up: {'yes' if kept_up else 'NO'} ({dropped_note}, pending {lv['pending']:,} at the end)",
               f"idle (before the nodes started): workers {lv['worker_idle_cpu_per_s']:.2f} cores together, "
               f"coordinator {lv['coordinator_idle_cpu_per_s']:.2f}; the workers were up {lv['up_s']:.0f} s after the start",
               f"tile updates: {lv['updates'] / dt:.1f}/s, {lv['update_bytes'] / dt / 2**20:.2f} MB/s; a delivery is one "
               "reading to one tile (a border sensor's reading goes to each tile its cone reaches)"]),
        table(f"Cores needed at {TARGET_HZ:g} Hz ({tiles} tiles; every cost measured, scaled linearly)",
              ["term", "rate at 20 Hz", "cost (measured)", "cores"],
              [["tile workers: readings", f"{est['deliveries_per_s']:,.0f} deliveries/s",
                f"{off['kernel_s_per_reading'] * 1e6:.2f} us per reading (kernel, offline)", est["workers_readings"]],
               ["tile workers: updates", f"{est['updates_per_s']:.0f} updates/s", f"{off['encode_s'] * 1e3:.1f} ms each (offline)",
                est["workers_updates"]],
               ["tile workers: idle", "-", "live", lv["worker_idle_cpu_per_s"]],
               ["coordinator: updates in", f"{est['update_mb_per_s']:.1f} MB/s", f"{est['coordinator_ns_per_byte']:.1f} ns/byte (live)",
                est["coordinator_updates"]],
               ["coordinator: ccd/map/updates", f"{1 / off['update_publish_interval_s']:.0f}/s, "
                f"<= {est['points_per_map_update']:,.0f} changed points each",
                f"{off['map_update_take_s'] * 1e3:.1f} ms + {off['map_update_s_per_point'] * 1e9:.0f} ns/point (offline)",
                est["coordinator_map_updates"]],
               ["**CCD (workers + coordinator)**", "", "", est["ccd"]],
               ["sensor nodes (simulation, not the CCD)", f"{est['deliveries_per_s']:,.0f} deliveries/s",
                f"{node_us:.2f} us each (live)", est["nodes"]],
               ["**total on one machine**", "", "", est["total"]]],
              [f"deliveries at 20 Hz: every sensor every round, to each tile its cone reaches "
               f"({off['deliveries_per_round']:,} per round); the live nodes delivered "
               f"{lv['received'] / dt / rate_hz:,.0f} per round at {rate_hz:g} Hz",
               f"measured live at {rate_hz:g} Hz: {(lv['worker_cpu_s'] + lv['coordinator_cpu_s'] + lv['node_cpu_s']) / dt:.2f} "
               "cores in all",
               f"updates at 20 Hz: one per tile per ccd.tile_publish_interval_s = {off['publish_interval_s']:g} s, "
               "each carrying one round's changes (the offline figure); ccd/map/updates before this change "
               f"(whole raster each time): {est['coordinator_map_updates_before']:.2f} cores",
               "the coordinator's live CPU per byte is all its CPU over the bytes it received: Zenoh's receive "
               "threads, decoding, stitching, its idle cost and its map/updates at the live rate (an upper bound)",
               f"upper bound for the workers' readings, the live all-inclusive {per_reading_us:.1f} us per applied "
               f"reading (fixed costs at the low rate included): {est['workers_readings_all_in']:.1f} cores",
               "no navigation (--no-nav): its cost field and replanning over the changes come on top"]),
    ]
    targets = [
        target("stitched tile == worker's sums (offline, bit for bit)", int(off["stitched_exact"]), "==", 1),
        target("update size vs the dirty-rectangle format", off["old_bytes"] / off["bytes"], ">=", 5, "x"),
        target(f"live run at {rate_hz:g} Hz kept up (nothing dropped)", int(kept_up), "==", 1),
    ]
    return {"name": NAME, "title": "Warehouse floor in the paper's layout (160,000 sensors, tile workers)",
            "tables": tables, "targets": targets,
            "data": {"offline": off, "live": lv, "cores_20hz": est}}


if __name__ == "__main__":
    from common import main, markdown

    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--tiles", default=TILES, help=f"tile layout of the live run (default {TILES})")
    ap.add_argument("--rate", type=float, default=RATE_HZ, help=f"the nodes' rate, Hz (default {RATE_HZ:g})")
    ap.add_argument("--nodes", type=int, default=NODES, help=f"node processes (default {NODES})")
    ap.add_argument("--from-json", default=None, help="rebuild the tables from an earlier run's --json-out")
    ap.add_argument("--measure-s", type=float, default=None, help=f"measuring window (default {MEASURE_S:g} s)")
    own, rest = ap.parse_known_args()
    if own.from_json:
        data = json.loads(Path(own.from_json).read_text())["data"]
        print(markdown(result(data["offline"], data["live"])))
        sys.exit(0)
    sys.argv = [sys.argv[0], *rest]
    sys.exit(main(lambda quick: run(quick, own.tiles, own.rate, own.measure_s, own.nodes), __doc__))
