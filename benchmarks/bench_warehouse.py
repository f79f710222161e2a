"""Warehouse, live: ``configs/warehouse.toml`` (50 m x 50 m, 10,000 sonars, tiled CCD, 20 robots).

Runs ``ccd_server.tools.warehouse_run`` (see its docstring for every step): the real
``ccd-server run --config configs/warehouse.toml --listen EP`` and ``sensor-nodes run --config
configs/warehouse.toml --nodes 2 --connect EP`` with nothing else on their command lines, a
map-only steady window, then 20 robots cycling through pick goals (one process) while boxes are
put on moving robots' plans. Measured: readings applied and dropped in steady state (from
``ccd/status``), reroute delay (the nodes' event stamp -> an avoiding plan received), ``ccd/status``
latency, CPU share and memory (RSS and PSS) of every process. The figure of the floor goes to
``out/bench_warehouse/warehouse_live.png``.
"""

from __future__ import annotations

import sys

from common import ROOT, percentile, say, table, target

NAME = "bench_warehouse"
CONFIG = "configs/warehouse.toml"
OUT = ROOT / "out" / "bench_warehouse"


def run(quick: bool) -> dict:
    from ccd_server.tools.warehouse_run import TARGETS, run as run_warehouse, summary_rows
    from wsn_common.config import load_config

    cfg = load_config(ROOT / CONFIG)
    duration, steady = (30.0, 10.0) if quick else (120.0, 20.0)
    say(NAME, f"{CONFIG}: map-only window {steady:g} s, then 20 robots for {duration:g} s")
    res = run_warehouse(str(ROOT / CONFIG), cfg, 20, duration, steady, 0, OUT, OUT / "warehouse_live.png", 180.0)
    st, dr = res["steady"], res["drive"]
    rows = [list(r) for r in summary_rows(res)]
    tables = [table("Warehouse live: 10,000 sonars (tiled CCD, 2 node processes), 20 robots, one run",
                    ["metric", "measured", "target"], rows,
                    [f"load average at the end of the run (1, 5, 15 min): "
                     f"{', '.join(f'{x:.1f}' for x in res['load_avg'])} on {__import__('os').cpu_count()} cores",
                     "CPU = share of one core over the window (user + system, /proc); PSS counts shared pages once",
                     f"figure: {res['figure']}"])]
    targets = [
        target("readings dropped, map-only steady window", st["dropped"], "<=", TARGETS["dropped_steady"]),
        target("readings dropped, robots driving", dr["dropped"], "<=", TARGETS["dropped_steady"]),
        target("reroute p95 (event -> avoiding plan)", percentile(dr["reroute_ms"], 95), "<=",
               TARGETS["reroute_p95_ms"], "ms"),
        target("ccd/status p99, robots driving", percentile(dr["status_ms"], 99), "<=", TARGETS["status_p99_ms"], "ms"),
    ]
    return {"name": NAME, "title": "Warehouse (configs/warehouse.toml live, 20 robots)", "tables": tables,
            "targets": targets, "data": res}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__))
