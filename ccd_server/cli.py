"""``ccd-server``: the central control device.

::

    ccd-server build-map --config FILE --rounds N [--out out/maps/NAME.npz] [--png map.png]
    ccd-server run --config FILE [--listen EP] [--connect EP] [--no-nav] [--tiles COLSxROWS]
    ccd-server tile-worker --config FILE --tiles COLSxROWS --tile ID --connect EP

``build-map`` is the paper's first experiment offline (one process, no network; it writes under
``out/`` unless told otherwise, so the published ``docs/figures`` change only on purpose). ``run`` is the
live asyncio service: the fuzzy global map from the sensor network, and robot navigation on it.
With ``--tiles`` the map is sharded over one worker process per tile (``tile-worker``, started
and supervised by ``run``) and the main process stitches, serves and plans (``tiled_service``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from wsn_common.io.cli import (
    add_command,
    add_common_options,
    load_scenario,
    make_parser,
    run_cli,
    session_spec,
)
from wsn_common.security import CCD_IDENTITY
from wsn_common.io.endpoints import concrete_endpoint
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.tiling import TileLayout

log = logging.getLogger("ccd_server")

DEFAULT_MAP_DIR = Path("out") / "maps"  # build-map without --out: ignored by git


def cmd_build_map(args) -> int:
    from ccd_server.tools.offline import build_map

    cfg = load_scenario(args)
    if args.rounds < 1:
        raise ConfigError("--rounds must be >= 1")
    if args.out is None:
        out = DEFAULT_MAP_DIR / (re.sub(r"[^A-Za-z0-9_.-]+", "_", cfg.name) + ".npz")
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        out = Path(args.out)
    if not out.parent.exists():
        raise ConfigError(f"--out: folder {out.parent} does not exist")
    if args.png and not Path(args.png).parent.exists():
        raise ConfigError(f"--png: folder {Path(args.png).parent} does not exist")
    step = max(1, args.rounds // 10)

    def progress(k: int, n: int) -> None:
        if k % step == 0 or k == n:
            print(f"round {k}/{n}", file=sys.stderr, flush=True)

    arrays, timings = build_map(cfg, args.rounds, progress=progress)
    np.savez_compressed(out, **arrays)
    summary = {"out": str(out), **{k: round(v, 4) for k, v in timings.items()},
               "readings_per_s": round(timings["readings"] / max(timings["map_update_s"], 1e-9))}
    if args.png:
        from ccd_server.tools.figures import plot_static_map

        plot_static_map(arrays, Path(args.png), title=cfg.name)
        summary["png"] = args.png
    print(json.dumps(summary))
    return 0


def _stop_on_signals() -> asyncio.Event:
    """An event SIGINT and SIGTERM set, so the service loop ends and the sessions close."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    return stop


async def _serve(cfg, args) -> int:
    from wsn_common.io.zenoh_bus import Bus
    from ccd_server.service.map_service import MapService

    spec = session_spec(cfg, args, CCD_IDENTITY)  # --secure: the CCD is the router with the ACL
    listen, connect = spec.listen, spec.connect
    tiles = args.tiles or cfg.ccd.tiles
    layout = TileLayout.of(Grid.from_config(cfg.area), tiles) if tiles else None
    if cfg.planner.map.kind != "fuzzy" and (layout is not None or args.no_baselines):
        raise ConfigError(f"planner.map.kind = {cfg.planner.map.kind!r} needs the log-odds grid: not with --tiles "
                          "or --no-baselines")
    stop = _stop_on_signals()
    if layout is not None:
        listen = [concrete_endpoint(ep) for ep in listen]  # the workers connect to it
    # open first: a busy port is reported at once, not after the kernels compiled
    bus = Bus.open(cfg.network, listen=listen, connect=connect, overlays=spec.overlays, secure=spec.secure)
    pool = None
    try:
        t0 = time.monotonic()
        from ccd_server.tools.warmup import compile_kernels

        compile_kernels(cfg)  # before going live: a compile mid-service would stall the loop
        log.info("kernels ready in %.1f s", time.monotonic() - t0)
        if layout is None:
            maps = MapService(cfg, bus, with_baselines=not args.no_baselines)
        else:
            from ccd_server.service.coordinator import TiledMapService
            from ccd_server.service.worker_pool import WorkerPool

            maps = TiledMapService(cfg, bus, layout)
            pool = WorkerPool(cfg, layout, listen + connect, log_level=args.log_level,
                              session_options=spec.child_options)
        await maps.start()
        if pool is not None:
            pool.start()
        nav = None
        if not args.no_nav:
            from ccd_server.service.nav_service import NavService

            nav = NavService(cfg, bus, maps)
            await nav.start()
        log.info("ccd-server running (listen %s, connect %s); Ctrl-C to stop", listen, connect)
        started = time.monotonic()
        last_report = started
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=cfg.ccd.worker_watch_interval_s)
            except asyncio.TimeoutError:
                pass
            if pool is not None:
                pool.check()
            now = time.monotonic()
            if now - last_report >= args.report_s:
                last_report = now
                st = maps.status()
                log.info("up %.0fs: map v%d, %d nodes, %d sensors alive, readings applied %d "
                         "filtered %d rejected %d dropped %d lost %d",
                         now - started, st.map_version, st.nodes_alive, st.sensors_alive,
                         st.readings_applied, st.readings_filtered, st.readings_rejected,
                         st.readings_dropped, st.readings_lost)
            if args.duration is not None and now - started >= args.duration:
                break
        if nav is not None:
            await nav.stop()
        await maps.stop()
    finally:
        if pool is not None:
            pool.stop()
        bus.close()
    log.info("ccd-server stopped")
    return 0


def _exit_if_orphaned_before(started: threading.Event, parent_pid: int, interval_s: float, tile_id: str) -> None:
    """While a worker builds its tile (the event loop blocked, signals waiting for it), end the
    process at once if its coordinator is gone: a killed CCD must not leave workers behind."""
    while not started.wait(interval_s):
        if os.getppid() != parent_pid:
            log.warning("tile worker %s: the coordinator is gone while starting, exiting", tile_id)
            os._exit(1)


async def _serve_tile(cfg, args) -> int:
    from wsn_common.io.zenoh_bus import Bus
    from ccd_server.service.tile_worker import TileWorkerService
    from ccd_server.tools.warmup import compile_kernels

    tiles = args.tiles or cfg.ccd.tiles
    if not tiles:
        raise ConfigError("tile-worker needs --tiles COLSxROWS (or ccd.tiles)")
    tile = TileLayout.of(Grid.from_config(cfg.area), tiles).tile(args.tile)
    spec = session_spec(cfg, args, CCD_IDENTITY, client_of_ccd=True)
    stop = _stop_on_signals()
    bus = spec.open(cfg.network)  # first: a bad endpoint fails fast
    started = threading.Event()
    if args.parent_pid is not None:  # the loop's own watch below starts only after the build
        threading.Thread(target=_exit_if_orphaned_before, daemon=True, name="parent-watch",
                         args=(started, args.parent_pid, cfg.ccd.worker_watch_interval_s, tile.id)).start()
    try:
        compile_kernels(cfg)
        maps = TileWorkerService(cfg, bus, tile)  # seconds of CPU (cones); minutes on a loaded machine
        await maps.start()
        started.set()
        log.info("tile worker %s running", tile.id)
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=cfg.ccd.worker_watch_interval_s)
            except asyncio.TimeoutError:
                if args.parent_pid is not None and os.getppid() != args.parent_pid:
                    log.warning("tile worker %s: the coordinator is gone, stopping", tile.id)
                    break
        await maps.stop()
    finally:
        bus.close()
    return 0


def cmd_tile_worker(args) -> int:
    cfg = load_scenario(args)
    return asyncio.run(_serve_tile(cfg, args))


def cmd_run(args) -> int:
    cfg = load_scenario(args)
    return asyncio.run(_serve(cfg, args))


def build_parser() -> argparse.ArgumentParser:
    ap, sub = make_parser("ccd-server", __doc__)
    b = add_command(sub, "build-map", "simulate N rounds offline and write the maps")
    add_common_options(b, network=False)
    b.add_argument("--rounds", type=int, required=True, help="rounds of every sensor to simulate")
    b.add_argument("--out", default=None, metavar="FILE.npz",
                   help=f"output .npz (default: {DEFAULT_MAP_DIR}/<scenario name>.npz)")
    b.add_argument("--png", default=None, metavar="FILE.png",
                   help="also draw the fuzzy map and the occupancy grid")
    b.set_defaults(func=cmd_build_map)
    from ccd_server.tools.calibrate import register as register_calibrate

    register_calibrate(sub)  # ccd-server calibrate: sweep the safe threshold (tools/calibrate.py)
    from ccd_server.tools.secure_init import register as register_secure

    register_secure(sub)  # ccd-server secure init: CA, identities, Zenoh configs (tools/secure_init.py)
    from ccd_server.tools.experiment2_report import register as register_experiment2

    register_experiment2(sub)  # ccd-server experiment2: the second experiment as statistics
    r = add_command(sub, "run", "run the live CCD service")
    add_common_options(r)
    r.add_argument("--no-nav", action="store_true", help="map only, no robot navigation")
    r.add_argument("--no-baselines", action="store_true", help="skip the log-odds baseline (faster)")
    r.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    r.add_argument("--report-s", type=float, default=10.0, help="status log period, seconds")
    r.add_argument("--tiles", default=None, metavar="COLSxROWS",
                   help="shard the map over this many worker processes, e.g. 2x1 (default: ccd.tiles)")
    r.set_defaults(func=cmd_run)
    w = add_command(sub, "tile-worker", "one tile of a tiled CCD (run --tiles starts these)")
    add_common_options(w)
    w.add_argument("--tiles", default=None, metavar="COLSxROWS", help="the layout (default: ccd.tiles)")
    w.add_argument("--tile", required=True, help="which tile, e.g. r0c1")
    w.add_argument("--parent-pid", type=int, default=None, help="stop when this process is gone")
    w.set_defaults(func=cmd_tile_worker)
    from ccd_server.viewer.cli import add_commands as add_viewer_commands

    add_viewer_commands(sub)  # view, replay
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
