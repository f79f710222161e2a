"""What the three command-line tools share: parsers, scenario options, logging, signals, error exit.

A bad scenario file, option or endpoint (and a port that is already in use) prints one
``error: ...`` line naming the field or endpoint and exits with status 2, never a traceback.
``session_spec`` resolves a process's Zenoh session from the common options, including
``--secure DIR`` (this process's identity from a ``ccd-server secure init`` folder) and
``--zenoh-config FILE`` (any Zenoh JSON5 config merged over the defaults).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
import signal
import sys
import threading
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from wsn_common.config import NetworkConfig, ScenarioConfig, config_from_json, load_config
from wsn_common.errors import ConfigError, TransportError
from wsn_common.io.endpoints import check_endpoints, tls_endpoint
from wsn_common.security import IDENTITY_PATTERN, OPERATOR_IDENTITY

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
        p.add_argument("--secure", default=None, metavar="DIR",
                       help="run secured with this process's identity from DIR (ccd-server secure "
                            "init): mutual TLS, user/password, the CCD's access control; "
                            "endpoints become tls/HOST:PORT")
        p.add_argument("--identity", default=None, metavar="NAME",
                       help="with --secure: use this identity of DIR instead of this process's own")
        p.add_argument("--zenoh-config", default=None, metavar="FILE",
                       help="a Zenoh JSON5 config merged over the defaults (and over --secure's)")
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


@dataclass(frozen=True)
class SessionSpec:
    """How a CLI opens its Zenoh session: endpoints, overlays (``--secure`` identity's config,
    then ``--zenoh-config``) and the identity used (None: not secured)."""

    listen: list[str]
    connect: list[str]
    overlays: tuple[tuple[str, dict], ...] = ()
    identity: str | None = None
    child_options: tuple[str, ...] = ()  # the same settings for a child (which picks its identity)

    @property
    def secure(self) -> bool:
        return self.identity is not None

    def open(self, net: NetworkConfig):
        """The ``Bus`` (imported here: ``--help`` must not load Zenoh)."""
        from wsn_common.io.zenoh_bus import Bus

        return Bus.open(net, listen=self.listen, connect=self.connect, overlays=self.overlays,
                        secure=self.secure)


def read_json5(path: str | Path, what: str) -> dict:
    """A JSON5 (or JSON) object from ``path``; any problem is a ``ConfigError`` naming ``what``.
    JSON5 needs the ``json5`` package; plain JSON (with ``//`` comment lines, as
    ``secure init`` writes them) does without."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise ConfigError(f"{what} {path}: cannot read it: {reason}") from None
    try:
        import json5  # type: ignore[import-untyped]
    except ImportError:
        json5 = None
    try:
        if json5 is not None:
            tree = json5.loads(text)
        else:
            tree = json.loads("\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//")))
    except ValueError as err:
        hint = "" if json5 is not None else " (plain JSON only: install json5 for JSON5 syntax)"
        raise ConfigError(f"{what} {path}: not valid JSON5{hint}: {' '.join(str(err).split())}") from None
    if not isinstance(tree, dict):
        raise ConfigError(f"{what} {path}: must hold one JSON5 object, got {type(tree).__name__}")
    return tree


def secure_identity_config(folder: str | Path, identity: str) -> tuple[str, dict]:
    """(what, tree) of ``identity``'s Zenoh config in a ``secure init`` folder, checked: the
    folder exists and holds that identity with its certificate, key and CA."""
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError(f"--secure {folder}: not a folder (create one with ccd-server secure init)")
    if not re.match(IDENTITY_PATTERN, identity):
        raise ConfigError(f"--identity {identity!r} must match {IDENTITY_PATTERN}")
    conf_file = root / identity / "zenoh.json5"
    if not conf_file.is_file():
        known = secure_identities(root)
        raise ConfigError(f"--secure {folder}: no identity {identity!r} "
                          f"(it has: {', '.join(known) or 'none; run ccd-server secure init'})")
    for name in ("cert.pem", "key.pem", "ca.pem"):
        if not (root / identity / name).is_file():
            raise ConfigError(f"--secure {folder}: identity {identity!r} has no {name}")
    return (f"--secure {folder} ({identity})", read_json5(conf_file, f"--secure {folder}: identity {identity!r}:"))


def secure_identities(folder: str | Path) -> list[str]:
    """The identities a ``secure init`` folder holds."""
    return sorted(p.parent.name for p in Path(folder).glob("*/zenoh.json5"))


def default_operator(folder: str | Path) -> str:
    """``operator``, or ``operator0`` when ``secure init --operators N`` made several."""
    root = Path(folder)
    if not (root / OPERATOR_IDENTITY).is_dir() and (root / f"{OPERATOR_IDENTITY}0").is_dir():
        return f"{OPERATOR_IDENTITY}0"
    return OPERATOR_IDENTITY


def identity_overlays(net: NetworkConfig, folder: str | Path, identity: str, *,
                      client_of_ccd: bool = False) -> list[tuple[str, dict]]:
    """The overlays that make a session ``identity`` of a ``secure init`` folder: its
    ``zenoh.json5``, then (a Zenoh client) ``network.secure_connect_timeout_s`` as its wait for
    the CCD; the last overlay's ``mode`` says which. ``client_of_ccd``: the CCD's identity as a
    client of the CCD router (a tile worker, with no rules of its own)."""
    what, tree = secure_identity_config(folder, identity)
    out = [(what, tree)]
    if client_of_ccd:
        out.append(("tile worker", {"mode": "client", "access_control": {"enabled": False}}))
    mode = "client" if client_of_ccd else str(tree.get("mode", "client"))
    tail: dict = {"mode": mode}
    if mode == "client":  # the scenario's tunable wins over the value secure init wrote
        tail["connect"] = {"timeout_ms": {"router": -1, "peer": -1,
                                          "client": int(net.secure_connect_timeout_s * 1000)},
                           "exit_on_failure": {"router": False, "peer": False, "client": True}}
    out.append(("network.secure_connect_timeout_s", tail))
    return out


def session_spec(cfg: ScenarioConfig, args, identity: str | None = None, *,
                 client_of_ccd: bool = False) -> SessionSpec:
    """This process's session: ``network_overrides``' endpoints, plus with ``--secure DIR`` the
    identity ``args.identity or identity`` from DIR (endpoints become ``tls/...``; a Zenoh
    client listens nowhere), plus ``--zenoh-config``. ``client_of_ccd``: the CCD's identity
    used by a tile worker, a client of the CCD router (no rules of its own). Every problem is a
    ``ConfigError``/``TransportError`` raised here, before anything slow starts."""
    listen, connect = network_overrides(cfg, args)
    overlays: list[tuple[str, dict]] = []
    child: list[str] = []
    zfile = getattr(args, "zenoh_config", None)
    ztree = read_json5(zfile, "--zenoh-config") if zfile is not None else None
    if ztree is not None:  # the file's endpoints replace the scenario's; --listen / --connect win
        for section, given in (("listen", args.listen), ("connect", args.connect)):
            eps = ztree[section].get("endpoints") if isinstance(ztree.get(section), dict) else None
            if isinstance(eps, list) and not given:
                if section == "listen":
                    listen = [str(e) for e in eps]
                else:
                    connect = [str(e) for e in eps]
    used = None
    secure_dir = getattr(args, "secure", None)
    if secure_dir is not None:
        used = getattr(args, "identity", None) or identity
        if used is None:
            raise ConfigError("--secure: this command needs --identity NAME")
        ident_overlays = identity_overlays(cfg.network, secure_dir, used, client_of_ccd=client_of_ccd)
        overlays += ident_overlays
        is_client = ident_overlays[-1][1].get("mode") == "client"
        if is_client and args.listen:
            raise ConfigError("--listen: with --secure only the CCD listens (the others are its "
                              "Zenoh clients)")
        listen = [] if is_client else [tls_endpoint(ep, what="--listen") for ep in listen]
        connect = [tls_endpoint(ep, what="--connect") for ep in connect]
        if is_client and not connect:
            raise ConfigError("--secure: give the CCD's endpoint with --connect tls/HOST:PORT")
        child += ["--secure", str(Path(secure_dir).resolve())]
    if ztree is not None:
        overlays.append((f"--zenoh-config {zfile}", ztree))
        child += ["--zenoh-config", str(Path(zfile).resolve())]
    if overlays:
        _check_overlays(cfg, overlays)
    return SessionSpec(listen, connect, tuple(overlays), used, tuple(child))


def _check_overlays(cfg: ScenarioConfig, overlays: list[tuple[str, dict]]) -> None:
    """Build the Zenoh config once now, so a bad key is one error line before anything starts."""
    from wsn_common.io.zenoh_bus import zenoh_config

    zenoh_config(cfg.network, overlays=overlays)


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
