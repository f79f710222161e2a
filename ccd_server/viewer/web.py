"""The built-in web view (``ccd-server view --http HOST:PORT``): one page, fed live.

Theory of operation
-------------------
A standard-library HTTP server runs in its own threads (``ThreadingHTTPServer``); the page and
its script and style ship in ``ccd_server/viewer/static`` (no CDN, no build step). The view loop
owns the ``ViewerState``: after feeding it a sample it calls ``push(changed)`` *on its own
thread*, and only there is the state read. ``push`` turns what changed into a snapshot under a
lock: the display rasters (``web_raster``: S on every map change, the other layers, when some
page watches them, whenever a new ``ccd/map`` snapshot brought them) and the JSON documents
named in ``changed`` (``web_scene``). Each snapshot item carries a sequence number.

Every page holds one server-sent-events stream (``GET /events?layer=S``), served by one server
thread that waits on a condition for newer sequence numbers, then sends what is newer: the
changed rectangles of its layer (against what it was sent before, so a slow page skips
intermediate frames instead of queueing them) and the newer documents. A layer switch opens a
new stream, which starts with the whole raster. The browser's ``EventSource`` reconnects by
itself, so a page outlives a viewer restart on the same port.

Operator actions are ``POST /api/goal`` and ``POST /api/obstacle`` (JSON, ``web_actions``):
published through the viewer's ``Transport`` when the viewer may act (``can_operate``), refused
with 403 and the reason otherwise; a malformed or out-of-area request is 400 with a reason. A
body must be ``application/json``, which a foreign web page cannot send without a CORS
preflight this server never grants. No request reaches a traceback: a handler error is a 500
with one line, logged.
"""

from __future__ import annotations

import importlib.resources
import json
import logging
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import numpy as np

from ccd_server.viewer.state import TRUTH, ViewerState
from ccd_server.viewer.web_actions import (
    Action,
    ActionRefused,
    goal_action,
    obstacle_action,
    parse_body,
)
from ccd_server.viewer.web_raster import RasterDiff, ShrunkLayer, display_factor
from ccd_server.viewer.web_scene import DOCS, WEB_LAYERS, build_doc, info_doc
from wsn_common.config import ViewerConfig
from wsn_common.errors import TransportError
from wsn_common.io.transport import Transport
from wsn_common.protocol import Keys

log = logging.getLogger("ccd_server.viewer.web")

STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                "/index.html": ("index.html", "text/html; charset=utf-8"),
                "/viewer.js": ("viewer.js", "text/javascript; charset=utf-8"),
                "/viewer.css": ("viewer.css", "text/css; charset=utf-8")}

NOT_OPERATOR = ("this viewer has no operator identity on a secured deployment, so it may only "
                "watch (start it with the operator's credentials to act)")


_NEVER = object()  # a layer not shrunk yet


def _static(name: str) -> bytes:
    return importlib.resources.files("ccd_server.viewer").joinpath("static", name).read_bytes()


class _Snapshot:
    """What the pages are sent, as of the last ``push``: guarded by ``cond``'s lock."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seq = 0
        self.info: dict = {}
        self.info_seq = 0
        self.frames: dict[str, tuple[int, int, np.ndarray]] = {}  # layer -> (seq, map_version, u8)
        self.docs: dict[str, tuple[int, dict]] = {}  # name -> (seq, doc)
        self.closing = False


class WebViewer:
    """The web page's server. ``push(changed)`` from the view loop; ``start``/``stop`` around it."""

    def __init__(self, state: ViewerState, bus: Transport, keys: Keys, host: str, port: int, *,
                 can_operate: bool = True, operate_reason: str = NOT_OPERATOR,
                 config: ViewerConfig | None = None) -> None:
        self.state = state
        self.bus = bus
        self.keys = keys
        self.host = host
        self.port = int(port)
        self.can_operate = can_operate
        self.operate_reason = operate_reason
        self.config = config or ViewerConfig()
        self._snap = _Snapshot()
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._shape: tuple[int, int] | None = None
        self._shrunk_at: dict[str, object] = {}  # the version each layer was shrunk at
        self._watchers: dict[str, int] = {}  # pages streaming each layer
        self._shrunk: dict[str, ShrunkLayer] = {}
        self._clients = 0
        self._obstacle_n = 0
        self.actions: list[str] = []  # what the operator did, for logs and tests

    # ---- life cycle -----------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> None:
        """Bind and serve; ``TransportError`` naming HOST:PORT when the address cannot be had.
        Port 0 takes a free one (``url`` tells which)."""
        handler = type("_Handler", (_Handler,), {"viewer": self})
        try:
            server = ThreadingHTTPServer((self.host, self.port), handler)
        except OSError as err:
            raise TransportError(f"web view: cannot listen on {self.host}:{self.port}: {err.strerror or err}") from None
        server.daemon_threads = True
        self._server = server
        self.port = int(server.server_address[1])
        self.push({"map", *DOCS})  # everything the state already knows, for the first page
        self._thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="web-viewer", daemon=True)
        self._thread.start()
        log.info("web view on %s", self.url)

    def stop(self) -> None:
        """Close the streams and the server (idempotent)."""
        with self._snap.cond:
            self._snap.closing = True
            self._snap.cond.notify_all()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> WebViewer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- fed by the view loop (its thread only) ---------------------------------------------
    def push(self, changed: set[str], now_s: float | None = None) -> None:
        """Bring the pages' snapshot up to date with ``state`` after ``changed`` (names of
        ``state.CHANGES``). Call it on the thread that feeds the state, after each sample or
        batch of samples, and now and then with nothing changed (``ViewerClient.step`` does
        every step): a page that switches to a layer nobody watched gets it on the next call."""
        now = time.time() if now_s is None else now_s
        st = self.state
        frames: dict[str, tuple[int, np.ndarray]] = {}
        factor = display_factor(st.grid.shape, self.config.web_max_px) if st.grid is not None else 1
        if st.grid is not None:
            if st.grid.shape != self._shape:
                self._shrunk.clear()
                self._shrunk_at.clear()
                self._shape = st.grid.shape
            with self._snap.cond:
                watched = {name for name, n in self._watchers.items() if n > 0}
            for name in WEB_LAYERS:
                # S changes with every update (map_version), the others with snapshots only;
                # a layer nobody watches is not shrunk (a 2000 x 2000 layer costs up to 30 ms)
                at = st.map_version if name == "S" else st.layers_version
                layer = st.layer(name)
                if layer is None or layer.shape != st.grid.shape or self._shrunk_at.get(name, _NEVER) == at \
                        or (name != "S" and name not in watched):
                    continue
                shrunk = self._shrunk.get(name)
                if shrunk is None or shrunk.factor != factor:
                    shrunk = self._shrunk[name] = ShrunkLayer(factor)
                old = shrunk.frame
                frame = shrunk.update(layer)
                self._shrunk_at[name] = at
                if frame is not old:
                    frames[name] = (st.map_version or 0, frame)
        if "map" in changed:
            changed = changed | {"status"}  # the panel shows the viewer's own map version
        docs = {name: build_doc(name, st, now) for name in DOCS if name in changed}
        info = info_doc(st, factor=factor, can_operate=self.can_operate, operate_reason=self.operate_reason)
        with self._snap.cond:
            snap = self._snap
            snap.seq += 1
            if info != snap.info or not snap.info_seq:
                snap.info, snap.info_seq = info, snap.seq
            for name, (version, u8) in frames.items():
                snap.frames[name] = (snap.seq, version, u8)
            if TRUTH not in st.layers:
                snap.frames.pop(TRUTH, None)
            for name, doc in docs.items():
                snap.docs[name] = (snap.seq, doc)
            snap.cond.notify_all()

    # ---- operator actions (server threads) --------------------------------------------------
    def act(self, path: str, body: bytes) -> Action:
        """Check a request and publish its message; ``ActionRefused`` says why not."""
        if not self.can_operate:
            raise ActionRefused(403, self.operate_reason)
        doc = parse_body(body, self.config.web_max_body_bytes)
        grid = self.state.grid  # a reference read: the grid object is replaced, never mutated
        if path == "/api/goal":
            action = goal_action(doc, self.keys, grid)
        elif path == "/api/obstacle":
            with self._snap.cond:
                self._obstacle_n += 1
                new_id = f"web{int(time.time()) % 100000}-{self._obstacle_n}"
            action = obstacle_action(doc, self.keys, grid, default_size_m=self.config.web_box_m,
                                     max_size_m=self.config.web_max_box_m, new_id=new_id)
        else:
            raise ActionRefused(404, f"no action at {path}")
        self.bus.put(action.key, action.message.to_bytes(), json_payload=True, command=True)
        self.actions.append(action.summary)
        log.info("operator: %s", action.summary)
        return action

    # ---- one page's stream (a server thread) ------------------------------------------------
    def stream(self, write, layer: str) -> None:
        """Send ``layer``'s raster and the documents to one page until it goes or we stop;
        ``write(event, data_dict)`` raises ``OSError`` when the page has gone."""
        snap = self._snap
        with snap.cond:
            if self._clients >= self.config.web_max_clients:
                write("refused", {"reason": f"at most {self.config.web_max_clients} pages at once"})
                return
            self._clients += 1
            self._watchers[layer] = self._watchers.get(layer, 0) + 1
        diff = RasterDiff(self.config.web_band_rows)
        seen_info = seen_frame = 0
        seen_docs: dict[str, int] = {}
        try:
            while True:
                with snap.cond:
                    if snap.closing:
                        return
                    snap.cond.wait_for(lambda: snap.closing or snap.info_seq > seen_info
                                       or snap.frames.get(layer, (0,))[0] > seen_frame
                                       or any(s > seen_docs.get(n, 0) for n, (s, _) in snap.docs.items()),
                                       timeout=self.config.web_heartbeat_s)
                    if snap.closing:
                        return
                    info = snap.info if snap.info_seq > seen_info else None
                    seen_info = snap.info_seq
                    frame = snap.frames.get(layer)
                    if frame is not None and frame[0] <= seen_frame:
                        frame = None
                    docs = [(n, d) for n, (s, d) in snap.docs.items() if s > seen_docs.get(n, 0)]
                    seen_docs.update({n: s for n, (s, _) in snap.docs.items()})
                if info is not None:
                    write("info", info)
                    if info.get("area") is None:
                        diff.reset()
                if frame is not None:
                    seen_frame, version, u8 = frame
                    full, patches = diff.update(u8)
                    if patches:
                        write("map", {"layer": layer, "map_version": version, "full": full,
                                      "rows": int(u8.shape[0]), "cols": int(u8.shape[1]),
                                      "patches": [p.to_json() for p in patches]})
                for name, doc in docs:
                    write(name, doc)
                if info is None and frame is None and not docs:
                    write("ping", {"t": round(time.time(), 3)})
        finally:
            with snap.cond:
                self._clients -= 1
                self._watchers[layer] -= 1


class _Handler(BaseHTTPRequestHandler):
    """One request. ``viewer`` is set on the subclass ``WebViewer.start`` makes."""

    viewer: WebViewer
    protocol_version = "HTTP/1.1"
    server_version = "wsn-viewer"

    def log_message(self, format: str, *args) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, doc: dict) -> None:
        self._send(status, json.dumps(doc).encode("utf-8"), "application/json")

    def do_GET(self) -> None:
        try:
            url = urlsplit(self.path)
            if url.path in STATIC_FILES:
                name, ctype = STATIC_FILES[url.path]
                self._send(200, _static(name), ctype)
            elif url.path == "/events":
                layer = parse_qs(url.query).get("layer", ["S"])[0]
                if layer not in WEB_LAYERS:
                    self._json(400, {"error": f"layer must be one of {', '.join(WEB_LAYERS)}"})
                    return
                self._events(layer)
            elif url.path == "/api/info":
                with self.viewer._snap.cond:
                    info = self.viewer._snap.info
                self._json(200, info)
            else:
                self._json(404, {"error": f"nothing at {url.path}"})
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as err:  # never a traceback to the page or the console
            log.error("web view: GET %s failed: %s: %s", self.path, type(err).__name__, err)
            self._try_json(500, {"error": f"internal error: {type(err).__name__}"})

    def do_POST(self) -> None:
        try:
            path = urlsplit(self.path).path
            ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
            try:
                length = int(self.headers.get("Content-Length", ""))
            except ValueError:
                length = -1
            if length < 0:
                self._json(411, {"error": "a Content-Length is required"})
                return
            if length > self.viewer.config.web_max_body_bytes:
                self.close_connection = True
                self._json(413, {"error": f"request body over {self.viewer.config.web_max_body_bytes} bytes"})
                return
            body = self.rfile.read(length)
            foreign = self._foreign()
            if foreign:
                self._json(403, {"error": foreign})
                return
            if ctype != "application/json":
                self._json(415, {"error": "send the request as application/json"})
                return
            try:
                action = self.viewer.act(path, body)
            except ActionRefused as refused:
                self._json(refused.status, {"error": refused.reason})
                return
            self._json(200, {"ok": True, "key": action.key, "summary": action.summary})
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as err:
            log.error("web view: POST %s failed: %s: %s", self.path, type(err).__name__, err)
            self._try_json(500, {"error": f"internal error: {type(err).__name__}"})

    def _foreign(self) -> str:
        """Why this request is not from the viewer's own page (empty when it is): another
        site's page may not act through a browser (``Origin``), nor may a name rebound to a
        loopback viewer (``Host``)."""
        host = self.headers.get("Host", "")
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"http://{host}":
            return f"cross-origin request from {origin} refused"
        v = self.viewer
        if v.host in ("127.0.0.1", "localhost", "::1"):
            allowed = {f"{name}:{v.port}" for name in ("127.0.0.1", "localhost", "[::1]")}
            if host not in allowed:
                return f"request for host {host!r} refused: this viewer serves {v.url}"
        return ""

    def _try_json(self, status: int, doc: dict) -> None:
        try:
            self._json(status, doc)
        except OSError:
            pass

    def _events(self, layer: str) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        self.wfile.write(b"retry: 1000\n\n")

        def write(event: str, doc: dict) -> None:
            data = json.dumps(doc, separators=(",", ":"))
            self.wfile.write(f"event: {event}\ndata: {data}\n\n".encode())
            self.wfile.flush()

        self.viewer.stream(write, layer)


__all__ = ["NOT_OPERATOR", "WebViewer"]
