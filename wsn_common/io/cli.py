"""What the three command-line tools share: scenario options, logging, signals, error exit.

A bad scenario file or option prints one ``error: ...`` line naming the field and exits with
status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading

from wsn_common.config import ScenarioConfig, config_from_json, load_config
from wsn_common.errors import ConfigError

EXIT_CONFIG_ERROR = 2


def add_common_options(p: argparse.ArgumentParser, *, config_required: bool = True) -> None:
    p.add_argument("--config", required=False, default=None,
                   help="scenario TOML file (configs/...)" + ("" if config_required else "; default: built-in defaults"))
    p.add_argument("--config-json", default=None, help=argparse.SUPPRESS)  # '-' = resolved config on stdin
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one config field (value parsed as JSON), repeatable")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(_config_required=config_required)


def load_scenario(args) -> ScenarioConfig:
    if getattr(args, "_resolved_cfg", None) is not None:
        return args._resolved_cfg
    if args.config_json is not None:
        text = sys.stdin.read() if args.config_json == "-" else args.config_json
        cfg = config_from_json(text)
    else:
        if args.config is None and getattr(args, "_config_required", True):
            raise ConfigError("--config FILE is required")
        cfg = load_config(args.config, args.overrides)
    args._resolved_cfg = cfg
    return cfg


def network_overrides(cfg: ScenarioConfig, args) -> tuple[list[str], list[str]]:
    """(listen, connect) endpoints: the CLI's where given, else the scenario's."""
    listen = args.listen if args.listen else list(cfg.network.listen)
    connect = args.connect if args.connect else list(cfg.network.connect)
    return listen, connect


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def install_stop_signals(stop: threading.Event, extra=None) -> None:
    """SIGINT and SIGTERM set ``stop`` (and call ``extra``) so loops end and sessions close."""

    def handler(signum, frame):
        stop.set()
        if extra is not None:
            extra()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


@contextlib.contextmanager
def exit_on_config_error():
    try:
        yield
    except ConfigError as err:
        for line in str(err).splitlines():
            print(f"error: {line}", file=sys.stderr)
        sys.exit(EXIT_CONFIG_ERROR)


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, set up logging, run the chosen subcommand; configuration errors exit with 2."""
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    with exit_on_config_error():
        return args.func(args)
