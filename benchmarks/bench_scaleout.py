"""Scale-out: ingest of a tiled CCD (``run --tiles``) with one and with two worker processes.

Per run, one CCD configuration is started as the real CLI on a free loopback port: the
single-process CCD (``run``), one worker owning the whole map (``run --tiles 1x1``) or two
workers side by side (``run --tiles 2x1``); always ``--no-nav --no-baselines``. This process
then plays the sensor node with the real ``SensorNode`` (announcement, liveliness token, and the
routing it learns from ``ccd/tiling``): it simulates ``ROUNDS`` rounds of the paper's 1600
sensors beforehand, encodes them per tile exactly as a node would (800 readings per batch), and
then publishes them all as fast as Zenoh takes them. Publishing costs this process little
next to applying, so the CCD's workers are what is measured.

- **rate** = distinct readings / (time the last worker had applied all its readings - first
  put), so the backlog each worker drains counts against it.
- **map equality**: after each run the ``ccd/map`` reply (E, O, S, U...) is compared bit for
  bit with the single-process CCD's map of the same readings.
- **CPU**: user+system seconds of the CCD's processes (coordinator and workers) during the run.

Accounting: every worker must have received exactly the readings routed to it, applied all of
them (none rejected or shed: the CCD is given room for the whole run's backlog), and applied +
filtered + rejected + dropped == received.
"""

from __future__ import annotations

import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import Processes, ROOT, free_endpoint, median, say, spread, table, target, wait_until

NAME = "bench_scaleout"
CONFIG = ROOT / "configs" / "paper_static.toml"
MODES = [("single process", None), ("1 worker (--tiles 1x1)", "1x1"), ("2 workers (--tiles 2x1)", "2x1")]
BATCH = 800            # readings per sample, as a node of the paper's 2-node set-up sends
PHYSICS_ROUNDS = 50    # distinct simulated rounds, cycled with fresh sequence numbers
POLL_S = 0.02
DONE_TIMEOUT_S = 120.0
MAX_PENDING = 10_000_000


def _simulate(cfg, rounds: int):
    """(ids, ranges) of ``rounds`` simulated rounds of every sensor (sent readings only)."""
    from wsn_common.geometry import Grid, scenario_sensors
    from sensor_nodes.sonar import SonarSimulator
    from wsn_common.world import World

    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    world = World(cfg.world, grid)
    sonar = SonarSimulator(sensors, cfg.sensor_model, cfg.world.seed)
    out = []
    for k in range(rounds):
        world.advance(k / cfg.nodes.rate_hz)
        r = sonar.read(world.geometry(), k / cfg.nodes.rate_hz)
        sent = np.flatnonzero(r.sent)
        out.append((sent, r.ranges[sent]))
    return out


def _payloads(node, physics, rounds: int, t0: float) -> tuple[list[tuple[object, bytes]], dict[str, int]]:
    """Every batch of the run, in publishing order, routed and batched by the node itself
    (``SensorNode.batches``, as in its ``tick``), each with a publisher on its key; and readings
    per route (tile id, or 'untiled')."""
    period = 1.0 / node.cfg.nodes.rate_hz
    out, per_route, publishers = [], {}, {}
    for k in range(rounds):
        sent, ranges = physics[k % len(physics)]
        seq = np.full(sent.size, k, dtype=np.int64)
        stamps = np.full(sent.size, t0 + k * period)
        for batch in node.batches(node.sensors.ids[sent], seq, stamps, ranges, sent):
            if batch.key not in publishers:
                publishers[batch.key] = node.bus.publisher(batch.key)
            out.append((publishers[batch.key], batch.payload))
            per_route[batch.route] = per_route.get(batch.route, 0) + batch.n_readings
    return out, per_route


def _statuses(bus, tiled: bool) -> dict[str, dict]:
    """Each worker's own status (tiled), or the single CCD's, by id."""
    key = "wsn/ccd/tiles/*/status" if tiled else "wsn/ccd/status"
    out = {}
    for k, payload in bus.get(key, 2.0):
        st = json.loads(payload)
        out[k.split("/")[-2] if tiled else "untiled"] = st
    return out


def _cpu_s(pids: list[int]) -> float:
    import psutil

    total = 0.0
    for pid in pids:
        try:
            p = psutil.Process(pid)
            procs = [p] + p.children(recursive=True)
            for q in procs:
                t = q.cpu_times()
                total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


def one_run(mode: str | None, rounds: int, physics, workdir: Path, tag: str) -> dict:
    from wsn_common.io.zenoh_bus import Bus
    from wsn_common.config import load_config
    from wsn_common.geometry import scenario_sensors
    from sensor_nodes.node import SensorNode

    cfg = load_config(CONFIG)
    n_sensors = len(scenario_sensors(cfg))
    ep = free_endpoint()
    tiled = mode is not None
    with Processes() as procs:
        args = ["ccd_server.cli", "run", "--config", str(CONFIG), "--listen", ep, "--no-nav", "--no-baselines",
                "--report-s", "3600", "--log-level", "WARNING",
                # the whole run arrives at once: room for all of it, so nothing is shed (not by
                # count, not by age, not as superseded by a newer round: this measures capacity)
                "--set", f"ccd.max_pending_readings={MAX_PENDING}", "--set", "ccd.max_backlog_age_s=1e6",
                "--set", "ccd.backlog_latest_first=false",
                # the run's rounds are stamped from 1 s ahead on (none expires while it is applied):
                # a CCD refuses stamps beyond ccd.future_stamp_tolerance_s, so the bench widens it
                "--set", "ccd.future_stamp_tolerance_s=1e6"]
        if tiled:
            args += ["--tiles", mode]
        ccd = procs.start(args, workdir / f"{tag}_ccd.log")
        bus = Bus.open(cfg.network, connect=[ep])
        try:
            n_workers = 0 if not tiled else int(mode.split("x")[0]) * int(mode.split("x")[1])

            def up():
                st = _statuses(bus, tiled)
                return len(st) == max(n_workers, 1)
            if not wait_until(up, timeout_s=60, interval_s=0.2):
                raise RuntimeError(f"the CCD ({mode or 'single'}) did not come up; see {workdir / (tag + '_ccd.log')}")
            node = SensorNode(cfg, "node0", np.arange(n_sensors), bus, epoch=time.time(), batch_size=BATCH)
            node.start()

            def routed():
                node.apply_inbox()
                return node.routing.tiled == tiled

            if not wait_until(routed, timeout_s=10, interval_s=0.05):
                raise RuntimeError("the node did not learn the CCD's routing")

            def placed():
                st = _statuses(bus, tiled)
                return len(st) == max(n_workers, 1) and all(s["sensors_alive"] == n_sensors for s in st.values())
            if not wait_until(placed, timeout_s=30, interval_s=0.1):
                raise RuntimeError("the CCD did not accept the node's placements")
            t_base = time.time() + 1.0
            batches, per_route = _payloads(node, physics, rounds, t_base)
            distinct = sum(p[0].size for p in (physics[k % len(physics)] for k in range(rounds)))
            cpu0 = _cpu_s([ccd.pid])
            t0 = time.time()
            for pub, payload in batches:
                pub.put(payload)
            t_put = time.time()
            done_at, st = None, {}
            deadline = t0 + DONE_TIMEOUT_S
            while time.time() < deadline:
                st = _statuses(bus, tiled)
                now = time.time()
                if len(st) == max(n_workers, 1) and set(per_route) <= set(st) and all(
                        st[r]["readings_received"] >= per_route[r] and st[r]["readings_pending"] == 0
                        for r in per_route):
                    done_at = now
                    break
                time.sleep(POLL_S)
            if done_at is None:
                raise RuntimeError(f"{mode or 'single'}: not all readings applied within {DONE_TIMEOUT_S:.0f} s: {st}")
            cpu = _cpu_s([ccd.pid]) - cpu0

            def fresh_map():  # the coordinator holds the workers' last sums (tile_publish_interval)
                replies = bus.get("wsn/ccd/map", 5.0)
                if not replies:
                    return None
                with np.load(io.BytesIO(replies[0][1])) as z:
                    return {k: z[k].copy() for k in "EOAISU"}
            time.sleep(0.3)
            arrays = fresh_map()
            ok = all(s["readings_applied"] + s["readings_filtered"] + s["readings_rejected"]
                     + s["readings_dropped"] == s["readings_received"] and s["readings_dropped"] == 0
                     and s["readings_rejected"] == 0 for s in st.values())
            exact = all(st[r]["readings_received"] == per_route[r] for r in per_route)
            return {"mode": mode or "single", "distinct": distinct, "deliveries": sum(per_route.values()),
                    "per_route": per_route, "rate": distinct / max(done_at - t0, 1e-9),
                    "publish_s": t_put - t0, "total_s": done_at - t0, "ccd_cpu_s": cpu,
                    "accounted_ok": ok and exact, "arrays": arrays,
                    "rejected": sum(s["readings_rejected"] for s in st.values()),
                    "dropped": sum(s["readings_dropped"] for s in st.values())}
        finally:
            bus.close()


def run(quick: bool) -> dict:
    from wsn_common.config import load_config

    cfg = load_config(CONFIG)
    repeats = 1 if quick else 5
    rounds = 600 if quick else 1500
    say(NAME, f"simulating {PHYSICS_ROUNDS} rounds of the paper's sensors")
    physics = _simulate(cfg, PHYSICS_ROUNDS)
    results: dict[str, list[dict]] = {label: [] for label, _ in MODES}
    with tempfile.TemporaryDirectory(prefix="wsn-bench-scaleout-") as tmp:
        for rep in range(repeats):
            # interleaved, and in alternating order, so slow phases of the machine hit every mode
            for label, mode in (MODES if rep % 2 == 0 else MODES[::-1]):
                r = one_run(mode, rounds, physics, Path(tmp), f"{mode or 'single'}_r{rep}")
                say(NAME, f"run {rep + 1}/{repeats}, {label}: {r['rate']:,.0f} readings/s "
                          f"({r['distinct']:,} readings, {r['deliveries']:,} deliveries, {r['total_s']:.2f} s, "
                          f"CCD CPU {r['ccd_cpu_s']:.2f} s); accounting {'ok' if r['accounted_ok'] else 'BROKEN'}")
                results[label].append(r)
    ref = results[MODES[0][0]]
    equal = {label: sum(all(np.array_equal(r["arrays"][k], ref[i]["arrays"][k]) for k in "EOAISU")
                        for i, r in enumerate(rs)) for label, rs in results.items()}
    one = median([r["rate"] for r in results[MODES[1][0]]])
    rows = []
    for label, _mode in MODES:
        rs = results[label]
        rates = [r["rate"] for r in rs]
        rows.append([label, len(rs), median(rates), spread(rates), median(rates) / one if one else 0.0,
                     median([r["deliveries"] / r["distinct"] for r in rs]),
                     median([r["ccd_cpu_s"] for r in rs]), median([r["total_s"] for r in rs]),
                     median([r["publish_s"] for r in rs]),
                     f"{equal[label]}/{len(rs)}", sum(r["rejected"] + r["dropped"] for r in rs),
                     f"{sum(r['accounted_ok'] for r in rs)}/{len(rs)}"])
    two = median([r["rate"] for r in results[MODES[2][0]]])
    # each repetition's two runs are neighbours in time: their ratio sees the same machine load
    paired = [b["rate"] / a["rate"] for a, b in zip(results[MODES[1][0]], results[MODES[2][0]])]
    n_runs = sum(len(rs) for rs in results.values())
    targets = [
        target("2 workers / 1 worker, ingest (median of per-repetition ratios)", median(paired), ">=", 1.7, "x"),
        target("runs whose map equals the single process's, bit for bit", sum(equal.values()), "==", n_runs),
        target("runs where every worker received and applied exactly its routed readings",
               sum(r["accounted_ok"] for rs in results.values() for r in rs), "==", n_runs),
    ]
    notes = [f"2 workers / 1 worker: {median(paired):.2f}x as the median of each repetition's ratio "
             f"({', '.join(f'{x:.2f}' for x in paired)}), {two / one if one else 0.0:.2f}x as the ratio of "
             "the medians",
             f"{CONFIG.name}: 1600 sensors, 200 x 200 raster; {rounds} rounds ({rounds * 1600:,} readings less "
             f"simulated dropouts) per run, {BATCH} readings per sample, {repeats} runs per mode, interleaved in alternating order",
             "'deliveries per reading': a sensor whose cone crosses the tile border is sent to, and applied by, "
             "both tiles",
             "'about twice' is read as >= 1.7x: the machine's 2 cores also run the coordinator (stitching "
             f"{cfg.ccd.tile_publish_interval_s:g}-s tile updates), this publisher and Zenoh's threads",
             "CCD CPU: user + system seconds of the CCD's processes (coordinator and workers) over the run"]
    tables = [table("Ingest of the CCD sharded into tile workers (same readings in every run)",
                    ["CCD", "runs", "readings/s (median)", "min..max", "vs 1 worker", "deliveries per reading",
                     "CCD CPU s", "until applied s", "publishing s", "map == single process", "rejected+dropped",
                     "accounting ok"], rows, notes)]
    for rs in results.values():
        for r in rs:
            r.pop("arrays")
    return {"name": NAME, "title": "Scale-out (tiled CCD over Zenoh)", "tables": tables, "targets": targets,
            "data": results}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
