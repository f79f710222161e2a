"""The Zenoh transport: the ``Transport`` interface (``wsn_common.io.transport``) over one session.

zenoh-python 1.x has no asyncio API; callbacks run on Zenoh's own threads (``docs/ZENOH.md``);
``wsn_common.io.inbox.AsyncInbox`` is the bridge into asyncio.

Topology: every process is a peer that listens on loopback (any free port) and connects to the
endpoints it is given; gossip over those links lets peers that share a hub (usually the CCD)
connect directly. Multicast scouting is off, so sessions meet only through explicit endpoints
and tests on loopback never cross-talk. Close every ``Bus`` (it is a context manager): a process
with an open callback subscriber hangs at exit.

Overlays: a secured process (``--secure DIR``) and ``--zenoh-config FILE`` add Zenoh JSON trees
that are merged over these defaults, key by key (``merge_overlay``): a secured deployment runs
the CCD as a router holding the access-control rules and every other process as its client
(``wsn_common/security.py`` says why).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from wsn_common.config import NetworkConfig
from wsn_common.errors import ConfigError, TransportError
from wsn_common.io.endpoints import check_endpoints

_RUST_SOURCE = re.compile(r"\s+at \S+\.rs:\d+\.?")  # " at /root/.cargo/.../tcp.rs:61."

OCTET_STREAM = zenoh.Encoding.APPLICATION_OCTET_STREAM
JSON = zenoh.Encoding.APPLICATION_JSON


def _known_key(conf: zenoh.Config, path: str) -> bool:
    try:
        conf.get_json(path)
    except zenoh.ZError:
        return False
    return True


def _deep_merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def merge_overlay(conf: zenoh.Config, tree: dict, what: str = "overlay", _path: str = "") -> None:
    """Insert a (parsed JSON5) Zenoh config tree into ``conf`` key by key, so that
    ``{"transport": {"link": {"tls": {...}}}}`` changes those fields and keeps the rest
    (``transport/link/tx/lease`` ...). A key whose current value is an object is merged into;
    anything else (a value, a list, a null field such as ``access_control/rules``) is replaced
    whole. An unknown key or a bad value raises ``ConfigError`` naming it and ``what``."""
    for key, value in tree.items():
        path = f"{_path}{key}"
        try:
            current = json.loads(conf.get_json(path))
        except zenoh.ZError:
            raise ConfigError(f"{what}: unknown Zenoh config key {path!r}") from None
        if isinstance(value, dict) and value and isinstance(current, dict):
            if all(_known_key(conf, f"{path}/{k}") for k in value):
                merge_overlay(conf, value, what, path + "/")
                continue
            # a map-like value (e.g. mode-dependent ``connect/timeout_ms``): merge, set it whole
            value = _deep_merge(current, value)
        try:
            conf.insert_json5(path, json.dumps(value))
        except zenoh.ZError as err:
            text = " ".join(_RUST_SOURCE.sub("", str(err)).split())
            raise ConfigError(f"{what}: bad value for Zenoh config key {path!r}: {text}") from None


def zenoh_config(
    net: NetworkConfig,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str = "peer",
    overlays: Sequence[tuple[str, dict]] = (),
) -> zenoh.Config:
    """A Zenoh config from our ``NetworkConfig``; ``listen``/``connect`` override its lists.

    ``overlays``: ``(what, tree)`` pairs merged over the defaults in order (``merge_overlay``),
    then the endpoints (``listen``/``connect`` as resolved by the caller) win over all of them."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(net.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(net.gossip_scouting))
    retry_ms = int(net.connect_retry_max_s * 1000)
    conf.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": min(100, retry_ms), "period_max_ms": retry_ms,
                    "period_increase_factor": 1.5}),
    )
    lst = net.listen if listen is None else listen
    con = net.connect if connect is None else connect
    conf.insert_json5("transport/link/tx/lease", str(int(net.lease_s * 1000)))
    # a loaded machine: keep-alives often enough that one late one does not expire the lease,
    # and a slow (but live) receiver slows its publishers instead of having its link closed
    conf.insert_json5("transport/link/tx/keep_alive", str(int(net.keep_alive)))
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      str(int(net.block_wait_before_close_s * 1e6)))
    for what, tree in overlays:
        merge_overlay(conf, tree, what)
    if lst:
        conf.insert_json5("listen/endpoints", json.dumps(list(lst)))
    if con:
        conf.insert_json5("connect/endpoints", json.dumps(list(con)))
    return conf


def _session_error(err: zenoh.ZError, listen: list[str], connect: list[str], secure: bool = False) -> str:
    """Zenoh's error as one line without Rust source paths, naming the endpoints."""
    text = _RUST_SOURCE.sub("", str(err)).strip()
    if "Address already in use" in text:
        busy = [ep for ep in listen if ep in text] or listen
        return f"cannot listen on {', '.join(busy)}: the address is already in use"
    hint = ""
    if secure and "Unable to connect" in text:
        hint = (" (secured: is the CCD up there, and does this identity come from the same "
                "secure init? A link without a valid certificate and password is refused)")
    return (f"cannot open a Zenoh session (listen {listen}, connect {connect}): "
            f"{' '.join(text.split())}{hint}")


class Bus:
    """Publish, subscribe, query and liveliness over one Zenoh session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._handles: list[Any] = []
        self._closed = False

    @classmethod
    def open(
        cls,
        net: NetworkConfig,
        *,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        mode: str = "peer",
        overlays: Sequence[tuple[str, dict]] = (),
        secure: bool = False,
    ) -> "Bus":
        """Open a session; a malformed endpoint or a busy port raises ``TransportError``, and
        so does a secured client that cannot link to the CCD (refused, or the CCD is not up
        within ``network.secure_connect_timeout_s``). ``overlays``: see ``zenoh_config``."""
        lst = list(net.listen if listen is None else listen)
        con = list(net.connect if connect is None else connect)
        # Zenoh would retry a malformed connect endpoint forever
        check_endpoints(lst, con, listen_what="listen endpoint", connect_what="connect endpoint")
        conf = zenoh_config(net, listen=lst, connect=con, mode=mode, overlays=overlays)
        # Zenoh's own log only where RUST_LOG asks for it (e.g. the CCD's access-control denials)
        zenoh.try_init_log_from_env()
        try:
            return cls(zenoh.open(conf))
        except zenoh.ZError as err:
            raise TransportError(_session_error(err, lst, con, secure)) from None

    # ---- publishing --------------------------------------------------------------------------
    def publisher(self, key: str, *, command: bool = False, json_payload: bool = False):
        """A declared publisher. ``command``: real-time priority, blocking congestion control,
        no batching (robot commands). Bulk data also blocks rather than drops, so no reading is
        lost silently; the receiver counts what it cannot keep."""
        pub = self.session.declare_publisher(
            key,
            encoding=JSON if json_payload else OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME if command else zenoh.Priority.DATA,
            express=command,
        )
        self._handles.append(pub)
        return pub

    def put(self, key: str, payload: bytes, *, json_payload: bool = True, command: bool = False) -> None:
        self.session.put(
            key,
            payload,
            encoding=JSON if json_payload else OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME if command else zenoh.Priority.DATA,
            express=command,
        )

    # ---- subscribing ----------------------------------------------------------------------
    def subscribe(self, key: str, callback: Callable[[str, bytes], None]):
        """``callback(key, payload_bytes)`` on a Zenoh thread for each sample."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key, on_sample)
        self._handles.append(sub)
        return sub

    def queryable(self, key: str, handler: Callable[[str, str], tuple[bytes, bool] | None]):
        """``handler(key, parameters) -> (payload, is_json)`` or None (no reply)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                result = handler(str(query.key_expr), str(query.parameters))
            except Exception as err:  # never let a handler error kill the Zenoh thread silently
                query.reply_err(f"{type(err).__name__}: {err}".encode())
                return
            if result is None:
                return
            payload, is_json = result
            # reply on our own key, not the query's (possibly wildcard) one: replies to
            # ``prefix/world/state/*`` from several nodes must stay distinct
            query.reply(key, payload, encoding=JSON if is_json else OCTET_STREAM)

        q = self.session.declare_queryable(key, on_query)
        self._handles.append(q)
        return q

    def get(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        """Blocking query: the (key, payload) of each successful reply within ``timeout_s``
        (callers pass ``network.query_timeout_s`` unless they poll on their own clock)."""
        out = []
        replies = self.session.get(selector, timeout=timeout_s,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    # ---- liveliness ------------------------------------------------------------------------
    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._handles.append(tok)
        return tok

    def liveliness_subscribe(self, key: str, callback: Callable[[str, bool], None], *, history: bool = True):
        """``callback(key, alive)``: True when a token appears, False when it goes away."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(key, on_sample, history=history)
        self._handles.append(sub)
        return sub

    # ---- lifetime --------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except Exception:
                pass
        self._handles.clear()
        self.session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
