"""``ccd-server view`` and ``ccd-server replay``: watch, record and replay a deployment.

::

    ccd-server view --connect EP [--foxglove HOST:PORT] [--record FILE.mcap] [--http HOST:PORT]
    ccd-server replay FILE.mcap [--speed X] (--connect EP | --foxglove HOST:PORT)

``view`` is a plain Zenoh participant beside the CCD (it needs only the protocol, so it works
against a CCD it did not start). The heavy packages (foxglove-sdk, mcap) are imported only when
a command runs, so ``ccd-server --help`` works without the ``viewer`` extra.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

from wsn_common.errors import ConfigError
from wsn_common.io.cli import (
    add_command, add_common_options, install_stop_signals, load_scenario, session_spec,
)
from wsn_common.security import OPERATOR_IDENTITY

log = logging.getLogger("ccd_server.viewer")

NEEDS_EXTRA = "the viewer needs the optional 'viewer' extra: pip install 'fuzzy-wsn-nav[viewer]'"


def host_port(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too); ``ConfigError`` naming the option otherwise."""
    host, sep, port = str(text).rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what}: {text!r} is not HOST:PORT (e.g. 127.0.0.1:8765)")
    return host, int(port)


def _import_viewer_deps() -> None:
    try:
        import foxglove  # noqa: F401
        import mcap  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"{NEEDS_EXTRA} ({err.name} is missing)") from None


def _scenario(args):
    cfg = load_scenario(args)
    if getattr(args, "prefix", None):
        cfg = cfg.model_copy(update={"network": cfg.network.model_copy(update={"prefix": args.prefix})})
    return cfg


def cmd_view(args) -> int:
    cfg = _scenario(args)
    spec = session_spec(cfg, args, OPERATOR_IDENTITY)  # --secure: the operator's identity by default
    fox = None if args.no_foxglove else host_port(args.foxglove or cfg.viewer.foxglove, "--foxglove")
    http = host_port(args.http, "--http") if args.http else None
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration must be > 0")
    _import_viewer_deps()
    from ccd_server.viewer.bridge import FoxgloveSink, SceneBridge
    from ccd_server.viewer.client import ViewerClient
    from ccd_server.viewer.recorder import McapRecorder

    recorder = (McapRecorder(args.record, cfg.network.prefix, map_interval_s=cfg.viewer.record_map_interval_s)
                if args.record else None)
    bus = spec.open(cfg.network)
    sinks: list = []
    web = None
    try:
        if fox is not None:
            sinks.append(FoxgloveSink(*fox, map_interval_s=cfg.viewer.map_publish_interval_s))
        if recorder is not None:
            sinks.append(recorder)
        client = ViewerClient(cfg, bus, recorder=recorder, readings=recorder is not None and not args.no_readings)
        if sinks:
            bridge = SceneBridge(client.state, sinks, grid_max_points=cfg.viewer.grid_max_points,
                                 repeat_s=cfg.viewer.scene_repeat_s, map_max_duty=cfg.viewer.map_max_duty)
            client.outputs.append(bridge.publish)
        if http is not None:
            operator = not spec.secure or str(spec.identity).startswith(OPERATOR_IDENTITY)
            web = _web_viewer(client, cfg, bus, http, operator)
            client.outputs.append(web.push)
        client.start()
        for s in sinks:
            if isinstance(s, FoxgloveSink):
                print(f"foxglove: ws://{s.host}:{s.port} (open it in Foxglove: Open connection, "
                      "Foxglove WebSocket; layout docs/foxglove_layout.json)", flush=True)
        if web is not None:
            print(f"web view: {web.url}", flush=True)
        if recorder is not None:
            print(f"recording to {recorder.path}", flush=True)
        stop = threading.Event()
        install_stop_signals(stop)
        client.run(stop, args.duration)
        client.close()
    finally:
        if web is not None:
            web.stop()
        for s in sinks:
            s.close()
        bus.close()
    return 0


def _web_viewer(client, cfg, bus, http, can_operate: bool):
    try:
        from ccd_server.viewer.web import WebViewer
    except ImportError as err:
        raise ConfigError(f"--http: the web view is not available in this build ({err})") from None
    web = WebViewer(client.state, bus, client.keys, http[0], http[1], can_operate=can_operate, config=cfg.viewer)
    web.start()
    return web


def cmd_replay(args) -> int:
    cfg = _scenario(args)
    _import_viewer_deps()
    from ccd_server.viewer.replay import BusTarget, play, raw_samples, recording_prefix

    if args.speed < 0:
        raise ConfigError("--speed must be >= 0 (0 = as fast as possible)")
    if not args.connect and not args.foxglove:
        raise ConfigError("replay needs --connect EP (onto a bus) or --foxglove HOST:PORT (into the viewer)")
    prefix = recording_prefix(args.file)
    stop = threading.Event()
    install_stop_signals(stop)
    t0 = time.monotonic()
    if args.foxglove:
        n = _replay_into_viewer(cfg, args, prefix, stop)
    else:
        with session_spec(cfg, args, OPERATOR_IDENTITY).open(cfg.network) as bus:
            n = play(raw_samples(args.file), BusTarget(bus), speed=args.speed, should_stop=stop.is_set)
    print(f"replayed {n} messages of {args.file} (prefix {prefix}) in {time.monotonic() - t0:.1f} s", flush=True)
    return 0


def _replay_into_viewer(cfg, args, prefix: str, stop: threading.Event) -> int:
    from ccd_server.viewer.bridge import FoxgloveSink, SceneBridge
    from ccd_server.viewer.replay import play, raw_samples
    from ccd_server.viewer.state import ViewerState

    host, port = host_port(args.foxglove, "--foxglove")
    state = ViewerState(prefix=prefix, default_radius_m=cfg.robot.radius_m, update_buffer=cfg.viewer.update_buffer)
    sink = FoxgloveSink(host, port, map_interval_s=cfg.viewer.map_publish_interval_s)
    print(f"foxglove: ws://{sink.host}:{sink.port}", flush=True)
    bridge = SceneBridge(state, [sink], grid_max_points=cfg.viewer.grid_max_points,
                                 repeat_s=cfg.viewer.scene_repeat_s, map_max_duty=cfg.viewer.map_max_duty)

    def deliver(s) -> None:
        changed = (state.on_liveliness(s.key, s.alive, s.t_s) if s.is_liveliness
                   else state.on_message(s.key, s.payload, s.t_s))
        bridge.publish(changed, time.time())

    try:
        n = play(raw_samples(args.file), deliver, speed=args.speed, should_stop=stop.is_set)
        bridge.publish({"map"}, time.time() + cfg.viewer.map_publish_interval_s)
        if args.hold_s > 0:
            stop.wait(args.hold_s)  # keep serving the last state for a client to look at
    finally:
        sink.close()
    return n


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``view`` and ``replay`` on ``ccd-server``'s subcommands."""
    v = add_command(sub, "view", "watch a running deployment: Foxglove bridge, MCAP recording, web page")
    add_common_options(v, config_required=False)
    v.add_argument("--prefix", default=None, help="deployment key prefix (default: network.prefix, 'wsn')")
    v.add_argument("--foxglove", default=None, metavar="HOST:PORT",
                   help="Foxglove WebSocket server address (default: viewer.foxglove, 127.0.0.1:8765)")
    v.add_argument("--no-foxglove", action="store_true", help="no Foxglove server")
    v.add_argument("--record", default=None, metavar="FILE.mcap",
                   help="also write the viewer topics and the raw protocol messages to this MCAP file")
    v.add_argument("--no-readings", action="store_true",
                   help="with --record: leave the readings batches (most of the traffic) out")
    v.add_argument("--http", default=None, metavar="HOST:PORT", help="serve the built-in web page here")
    v.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: run until Ctrl-C)")
    v.set_defaults(func=cmd_view)
    r = add_command(sub, "replay", "play an MCAP recording back onto the bus or into the viewer")
    add_common_options(r, config_required=False)
    r.add_argument("file", metavar="FILE.mcap", help="a recording of 'ccd-server view --record'")
    r.add_argument("--prefix", default=None, help=argparse.SUPPRESS)
    r.add_argument("--speed", type=float, default=1.0, help="playback speed factor (0 = as fast as possible)")
    r.add_argument("--foxglove", default=None, metavar="HOST:PORT",
                   help="replay into a Foxglove server here instead of onto the bus (default: none)")
    r.add_argument("--hold-s", type=float, default=0.0,
                   help="with --foxglove: keep serving the final state this many seconds (default: 0, stop at the end)")
    r.set_defaults(func=cmd_replay)


__all__ = ["add_commands", "host_port"]
