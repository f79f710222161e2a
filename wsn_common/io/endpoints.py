"""Zenoh endpoints: check their form before a session sees them, and find free loopback ports.

An endpoint is ``<protocol>/<address>[?<metadata>][#<config>]``; for the IP protocols the
address is ``HOST:PORT`` (an IPv6 host in brackets). Zenoh reports a malformed endpoint as a
Rust error with source paths, and a malformed *connect* endpoint not at all (it retries it
forever), so the CLIs check the form here first and name the endpoint in one line.

Port 0 (``tcp/127.0.0.1:0``) means "any free port" when listening; a peer that others must
connect to needs the concrete port first (``concrete_endpoint``). The free-port helpers bind a
socket, read its port and close it: the port was free a moment ago, which is all tests, the
demo and the benchmarks need on a loopback machine.
"""

from __future__ import annotations

import re
import socket

from wsn_common.errors import TransportError

IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z][A-Za-z0-9+-]*)/(?P<addr>[^?#]+)(?P<rest>[?#].*)?$")
_HOST_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^:\[\]]+):(?P<port>[0-9]+)$")
MAX_PORT = 65535


def check_endpoint(endpoint: str, *, listen: bool, what: str | None = None) -> str:
    """Return ``endpoint`` unchanged if its form is valid, else raise ``TransportError``.

    ``listen``: port 0 (any free port) is allowed only for listening. ``what`` names the
    option in the message (default ``--listen`` / ``--connect``).
    """
    what = what or ("--listen" if listen else "--connect")
    m = _ENDPOINT.match(endpoint.strip())
    if not m:
        raise TransportError(f"{what} {endpoint!r}: not an endpoint; expected PROTOCOL/ADDRESS, "
                             f"e.g. tcp/127.0.0.1:7447")
    if m.group("proto").lower() not in IP_PROTOCOLS:
        return endpoint  # serial, unixsock-stream, ...: Zenoh checks those itself
    hp = _HOST_PORT.match(m.group("addr"))
    if not hp:
        raise TransportError(f"{what} {endpoint!r}: the address must be HOST:PORT, "
                             f"e.g. {m.group('proto')}/127.0.0.1:7447")
    port = int(hp.group("port"))
    if port > MAX_PORT:
        raise TransportError(f"{what} {endpoint!r}: port {port} is not in 0..{MAX_PORT}")
    if port == 0 and not listen:
        raise TransportError(f"{what} {endpoint!r}: port 0 (any free port) only makes sense for --listen")
    return endpoint


def check_endpoints(listen: list[str], connect: list[str], *, listen_what: str = "--listen",
                    connect_what: str = "--connect") -> None:
    """Check every endpoint of a session (``check_endpoint``); the first bad one raises,
    named as ``listen_what`` / ``connect_what`` (the option or config field it came from)."""
    for ep in listen:
        check_endpoint(ep, listen=True, what=listen_what)
    for ep in connect:
        check_endpoint(ep, listen=False, what=connect_what)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A loopback TCP endpoint (``tcp/127.0.0.1:PORT``) on a port that was free a moment ago."""
    shown = f"[{host}]" if ":" in host else host
    return f"tcp/{shown}:{free_port(host)}"


def tls_endpoint(endpoint: str, *, what: str = "endpoint") -> str:
    """The endpoint a secured process uses: ``tcp/HOST:PORT`` becomes ``tls/HOST:PORT`` (same
    host and port, so the plain commands work with ``--secure`` added); ``tls/...`` stays;
    anything else raises ``TransportError`` (a secured deployment links over TLS only)."""
    m = _ENDPOINT.match(endpoint.strip())
    proto = m.group("proto").lower() if m else ""
    if proto == "tls":
        return endpoint.strip()
    if proto == "tcp" and m is not None:
        return f"tls/{m.group('addr')}{m.group('rest') or ''}"
    raise TransportError(f"{what} {endpoint!r}: --secure links only over TLS; use tls/HOST:PORT "
                         f"(or tcp/HOST:PORT, which becomes tls/HOST:PORT)")


def concrete_endpoint(endpoint: str) -> str:
    """``tcp/HOST:0`` with a free port filled in (others must connect to it); others as given."""
    m = re.match(r"^(tcp|udp|tls)/(.+):0$", endpoint)
    if not m:
        return endpoint
    return f"{m.group(1)}/{m.group(2)}:{free_port(m.group(2).strip('[]'))}"


__all__ = ["check_endpoint", "check_endpoints", "concrete_endpoint", "free_endpoint", "free_port",
           "tls_endpoint"]
