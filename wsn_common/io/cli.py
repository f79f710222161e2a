"""What the three command-line tools share: parsers, scenario options, logging, signals, error exit.

A bad scenario file, option or endpoint (and a port that is already in use) prints one
``error: ...`` line naming the field or endpoint and exits with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from importlib.metadata import PackageNotFoundError, version

from wsn_common.config import ScenarioConfig, config_from_json, load_config
from wsn_common.errors import ConfigError, TransportError
from wsn_common.io.endpoints import check_endpoints

EXIT_CONFIG_ERROR = 2
DISTRIBUTION = "fuzzy-wsn-nav"


def package_version() -> str:
    """The installed distribution's version (``--version``)."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def describe(doc: str | None) -> str:
    """A module docstring's first paragraph as plain text for ``--help`` (no reST markup)."""
    return (doc or "").split("\n\n")[0].replace("``", "").strip()


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows each option's default (when it has a meaningful one) and ``--config`` as required
    in the usage line where the subcommand needs it (argparse itself must not require it: the
    check lives in ``load_scenario`` so the hidden ``--config-json`` can stand in for it)."""

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 32,
                 width: int | None = None) -> None:
        super().__init__(prog, indent_increment, max_help_position, width)  # subcommands on one line

    def add_argument(self, action: argparse.Action) -> None:
        super().add_argument(action)
        if isinstance(action, argparse._SubParsersAction) and action.help is not argparse.SUPPRESS:
            # argparse measures subcommands one indent short: make room so none wraps
            longest = max((len(self._format_action_invocation(a)) for a in action._get_subactions()), default=0)
            self._action_max_length = max(self._action_max_length,
                                          longest + self._current_indent + 2 * self._indent_increment)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (text and "%(default)" not in text and "default" not in text
                and default not in (None, False, argparse.SUPPRESS, [])
                and action.option_strings):
            text += " (default: %(default)s)"
        if getattr(action, "shown_required", False):
            text += " (required)"
        return text

    def _format_usage(self, usage, actions, groups, prefix):
        shown = [a for a in actions if getattr(a, "shown_required", False) and not a.required]
        for a in shown:
            a.required = True  # drop the brackets for display only
        try:
            return super()._format_usage(usage, actions, groups, prefix)
        finally:
            for a in shown:
                a.required = False


def make_parser(prog: str, doc: str | None) -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """A tool's top-level parser (``--version``, described by its module ``doc``) and its
    subcommands (one line each in ``--help``)."""
    ap = argparse.ArgumentParser(prog=prog, description=describe(doc), formatter_class=HelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND", title="commands")
    return ap, sub


def add_command(sub: argparse._SubParsersAction, name: str, help_text: str, **kwargs) -> argparse.ArgumentParser:
    """A subcommand whose own ``--help`` starts with the same one-line description."""
    return sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter, **kwargs)


def add_common_options(p: argparse.ArgumentParser, *, config_required: bool = True,
                       network: bool = True) -> None:
    """``--config``, ``--set``, ``--log-level`` and (``network``) ``--connect``/``--listen``."""
    cfg_action = p.add_argument(
        "--config", required=False, default=None, metavar="FILE",
        help="scenario TOML file (configs/...)" + ("" if config_required else "; default: built-in defaults"))
    cfg_action.shown_required = config_required  # type: ignore[attr-defined]
    p.add_argument("--config-json", default=None, help=argparse.SUPPRESS)  # '-' = resolved config on stdin
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one config field (value parsed as JSON), repeatable")
    if network:
        p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                            "default: network.connect)")
        p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on (repeatable; default: network.listen)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="log verbosity (stderr)")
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
    """(listen, connect) endpoints: the CLI's where given, else the scenario's; each checked
    (``TransportError`` names a malformed one) before anything slow or networked starts."""
    listen = args.listen if args.listen else list(cfg.network.listen)
    connect = args.connect if args.connect else list(cfg.network.connect)
    check_endpoints(listen, connect, listen_what="--listen" if args.listen else "network.listen",
                    connect_what="--connect" if args.connect else "network.connect")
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
    """A ``ConfigError`` or ``TransportError`` becomes ``error: ...`` lines and exit status 2."""
    try:
        yield
    except (ConfigError, TransportError) as err:
        for line in str(err).splitlines():
            print(f"error: {line}", file=sys.stderr)
        sys.exit(EXIT_CONFIG_ERROR)


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, set up logging, run the chosen subcommand; configuration errors exit with 2."""
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    with exit_on_config_error():
        return args.func(args)
