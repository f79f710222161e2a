"""``wsn-router``: a Zenoh router as one Python process, for deployments that want one.

::

    python -m wsn_common.io.router --listen tcp/127.0.0.1:7447 [--connect EP ...]

There is no ``zenohd`` on PyPI or in Debian, but a zenoh-python session opened with
``mode: "router"`` routes like one. It relays between its Zenoh **clients** (robots or viewers
written in any language) and the peers connected to it, and, unlike a peer, over several hops
of routers linked with ``--connect`` (one router per site). Peers that reach the router do not
hear each other through it: they must also link directly, which the project's defaults do
(gossip on, every process listens). docs/ZENOH_MODES.md has what was measured. Multicast
scouting stays off (``network.multicast_scouting``), so the router is found only at the
endpoints it prints. It runs until SIGINT or SIGTERM and then closes its session. A bad
endpoint, a busy port or a bad ``--zenoh-config`` prints one ``error: ...`` line and exits with
status 2.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Sequence

from wsn_common.config import NetworkConfig, load_config
from wsn_common.io.cli import (
    HelpFormatter,
    describe,
    install_stop_signals,
    package_version,
    read_json5,
    run_cli,
)
from wsn_common.io.endpoints import check_endpoints, concrete_endpoint

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"  # Zenoh's usual router port, on loopback
PROG = "wsn-router"


def open_router(net: NetworkConfig, listen: Sequence[str], connect: Sequence[str] = (),
                overlays: Sequence[tuple[str, dict]] = ()):
    """A ``Bus`` whose session is a Zenoh router listening on ``listen`` (port 0 is replaced
    by a free port first, so the caller can say where it is: ``Bus.open`` raises
    ``TransportError`` for a bad endpoint or a busy port). Returns ``(bus, listen)``, the
    concrete endpoints. Close the bus: an open session keeps the process from exiting."""
    from wsn_common.io.zenoh_bus import Bus  # --help must not load Zenoh

    check_endpoints(list(listen), list(connect))  # before concrete_endpoint parses them
    concrete = [concrete_endpoint(ep) for ep in listen]
    bus = Bus.open(net, listen=concrete, connect=list(connect), mode="router", overlays=overlays)
    return bus, concrete


def _endpoints_of(tree: dict | None, section: str) -> list[str]:
    block = tree.get(section) if tree else None
    eps = block.get("endpoints") if isinstance(block, dict) else None
    return [str(e) for e in eps] if isinstance(eps, list) else []


def _pick(given: list[str] | None, option: str, from_file: list[str],
          default: list[str]) -> tuple[list[str], str]:
    """The endpoints to use and what to call them in an error: the option, else the file's."""
    if given:
        return given, option
    if from_file:
        return from_file, f"--zenoh-config {option[2:]}"
    return default, option


def _run(args: argparse.Namespace) -> int:
    net = load_config(args.config, args.overrides).network
    overlays: list[tuple[str, dict]] = []
    tree = None
    if args.zenoh_config is not None:
        tree = read_json5(args.zenoh_config, "--zenoh-config")
        overlays.append((f"--zenoh-config {args.zenoh_config}", tree))
    # the options win over the file's endpoints; the scenario's network.listen/connect are the
    # CCD's business, not the router's
    listen, listen_what = _pick(args.listen, "--listen", _endpoints_of(tree, "listen"), [DEFAULT_LISTEN])
    connect, connect_what = _pick(args.connect, "--connect", _endpoints_of(tree, "connect"), [])
    check_endpoints(listen, connect, listen_what=listen_what, connect_what=connect_what)
    bus, where = open_router(net, listen, connect, overlays)
    with bus:
        stop = threading.Event()
        install_stop_signals(stop)
        extra = f"; connecting to {', '.join(connect)}" if connect else ""
        print(f"router listening on {', '.join(where)}{extra}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=describe(__doc__), formatter_class=HelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help=f"endpoint to listen on, repeatable; port 0 = any free port, printed "
                         f"(default: {DEFAULT_LISTEN})")
    ap.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="another router or peer to link to, repeatable")
    ap.add_argument("--config", default=None, metavar="FILE",
                    help="scenario TOML file; only its [network] settings are used (lease, "
                         "keep-alives, gossip); default: built-in defaults")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="SECTION.FIELD=VALUE", help="override one config field, repeatable")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE",
                    help="a Zenoh JSON5 config merged over the defaults (e.g. access_control)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                    help="log verbosity (stderr)")
    ap.set_defaults(func=_run)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
