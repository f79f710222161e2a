"""A headless Chromium driven over the Chrome DevTools Protocol: screenshots of the web view.

Why here: the web view's browser test (``tests/test_viewer_web_browser.py``) and the published
screenshot (``docs/figures/viewer.png``) need a real browser, and a WebDriver stack would add a
driver binary, a client library and a version dance. Chromium speaks CDP over one WebSocket, so
a small synchronous client (the ``websockets`` package) does: start Chromium with a fresh
profile, open the page, evaluate script, click, and capture PNGs.

``find_chromium()`` says where the browser is, or why there is none (the test skips with that
reason). ``python -m ccd_server.viewer.web_browser URL OUT.png --wait JS`` saves one
screenshot once ``JS`` is true in the page.

Chromium runs with the flags a test box needs (no sandbox for root in a container, no GPU, no
first-run or background traffic) and is ended by its own pid; its profile is a temporary
folder removed afterwards.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

from wsn_common.errors import TransportError

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
         "--no-default-browser-check", "--disable-dev-shm-usage")


def find_chromium() -> tuple[str | None, str]:
    """``(path, "")`` of a Chromium, or ``(None, why not)``. ``$CHROMIUM`` wins when set."""
    env = os.environ.get("CHROMIUM")
    if env:
        return (env, "") if os.access(env, os.X_OK) else (None, f"$CHROMIUM={env} is not an executable")
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path, ""
    return None, ("no Chromium on PATH (looked for " + ", ".join(CANDIDATES) + "); install Debian's "
                  "package with .ci/ensure_chromium (root + apt) or set $CHROMIUM")


class HeadlessChromium:
    """One browser with one page; ``errors`` collects the page's console errors and uncaught
    exceptions (as text) from the moment it starts."""

    def __init__(self, path: str, *, width: int = 1280, height: int = 860, start_timeout_s: float = 30.0) -> None:
        try:
            from websockets.sync.client import connect
        except ImportError as err:  # the test extra has it
            raise TransportError(f"the websockets package is needed to drive Chromium: {err}") from None
        self._profile = tempfile.mkdtemp(prefix="wsn-chromium-")
        self._stack = contextlib.ExitStack()
        self._ws: Any = None
        self.errors: list[str] = []
        self._events: list[dict] = []
        self._next_id = 0
        argv = [path, *FLAGS, f"--user-data-dir={self._profile}", "--remote-debugging-port=0",
                "--remote-debugging-address=127.0.0.1", f"--window-size={width},{height}", "about:blank"]
        # its chatter goes to a file: a pipe nobody reads would fill and stall the browser
        fd, log_name = tempfile.mkstemp(prefix="wsn-chromium-", suffix=".log")
        os.close(fd)
        self._log_path = Path(log_name)
        with open(self._log_path, "wb") as log_file:
            self._proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          stderr=log_file)
        try:
            port = self._wait_port(start_timeout_s)
            opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never a proxy
            deadline = time.time() + start_timeout_s
            page = None
            while page is None and time.time() < deadline:
                with opener.open(f"http://127.0.0.1:{port}/json/list", timeout=5) as resp:
                    page = next((t for t in json.load(resp) if t.get("type") == "page"), None)
                if page is None:
                    time.sleep(0.1)
            if page is None:
                raise TransportError("Chromium opened no page")
            self._ws = self._stack.enter_context(
                connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10, proxy=None))
            self.call("Runtime.enable")
            self.call("Log.enable")
            self.call("Page.enable")
            self.call("Emulation.setDeviceMetricsOverride",
                      {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        except BaseException:
            self.close()
            raise

    def _wait_port(self, timeout_s: float) -> int:
        marker = Path(self._profile) / "DevToolsActivePort"
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            if self._proc.poll() is not None:
                err = self._log_path.read_text(errors="replace")
                raise TransportError(f"Chromium exited at start ({self._proc.returncode}): {err.strip()[-400:]}")
            if marker.exists():
                first = marker.read_text().splitlines()[:1]
                if first and first[0].isdigit():
                    return int(first[0])
            time.sleep(0.05)
        raise TransportError(f"Chromium did not open its DevTools port within {timeout_s} s")

    # ---- protocol -----------------------------------------------------------------------------
    def call(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        """One CDP command; its ``result``. Events read meanwhile are kept (``errors``)."""
        self._next_id += 1
        ident = self._next_id
        self._ws.send(json.dumps({"id": ident, "method": method, "params": params or {}}))
        deadline = time.time() + timeout_s
        while True:
            left = deadline - time.time()
            if left <= 0:
                raise TransportError(f"Chromium did not answer {method} within {timeout_s} s")
            msg = json.loads(self._ws.recv(timeout=left))
            if msg.get("id") == ident:
                if "error" in msg:
                    raise TransportError(f"{method}: {msg['error'].get('message')}")
                return msg.get("result", {})
            if "method" in msg:
                self._on_event(msg)

    def _on_event(self, msg: dict) -> None:
        method, p = msg["method"], msg.get("params", {})
        if method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            self.errors.append("console: " + " ".join(str(a.get("value", a.get("description", "")))
                                                      for a in p.get("args", [])))
        elif method == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            self.errors.append("exception: " + str(d.get("exception", {}).get("description", d.get("text"))))
        elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            e = p["entry"]
            self.errors.append(f"log ({e.get('source')}): {e.get('text')} {e.get('url', '')}".strip())

    def evaluate(self, expression: str, *, await_promise: bool = False):
        """The JSON value of ``expression`` in the page; an exception in it is a ``TransportError``."""
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": await_promise})
        if "exceptionDetails" in res:
            raise TransportError(f"page script failed: {res['exceptionDetails'].get('text')}")
        return res.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 15.0, interval_s: float = 0.1):
        """Poll ``expression`` until it is truthy; its value. ``TimeoutError`` says which."""
        deadline = time.time() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.time() > deadline:
                raise TimeoutError(f"page never made true: {expression}")
            time.sleep(interval_s)

    def goto(self, url: str, timeout_s: float = 20.0) -> None:
        self.call("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'", timeout_s)

    def click(self, x: float, y: float) -> None:
        """A left click at CSS pixel ``(x, y)`` of the viewport."""
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left",
                                                   "clickCount": 1})

    def screenshot(self, clip: tuple[float, float, float, float] | None = None) -> bytes:
        """A PNG of the viewport, or of ``clip`` = (x, y, width, height) in CSS pixels."""
        import base64

        params: dict = {"format": "png"}
        if clip is not None:
            params["clip"] = {"x": clip[0], "y": clip[1], "width": clip[2], "height": clip[3], "scale": 1}
        return base64.b64decode(self.call("Page.captureScreenshot", params)["data"])

    def close(self) -> None:
        """End the browser (its own pid only) and remove its profile (idempotent)."""
        ws = getattr(self, "_ws", None)
        if ws is not None:
            try:
                self.call("Browser.close", timeout_s=5)
            except Exception:
                pass
            try:
                self._stack.close()
            except Exception:
                pass
            self._ws = None
        for stop in (None, self._proc.terminate, self._proc.kill):  # asked by Browser.close first
            if stop is not None:
                stop()
            try:
                self._proc.wait(timeout=5)
                break
            except subprocess.TimeoutExpired:
                continue
        shutil.rmtree(self._profile, ignore_errors=True)
        self._log_path.unlink(missing_ok=True)

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ccd_server.viewer.web_browser",
                                 description="Save a screenshot of a web page in headless Chromium.")
    ap.add_argument("url")
    ap.add_argument("out", help="the PNG to write")
    ap.add_argument("--wait", default="true", help="a JavaScript expression to wait for before the shot")
    ap.add_argument("--settle-s", type=float, default=1.0, help="seconds to wait after --wait holds")
    ap.add_argument("--size", default="1280x860", help="viewport WIDTHxHEIGHT")
    ap.add_argument("--timeout-s", type=float, default=30.0)
    args = ap.parse_args(argv)
    path, why = find_chromium()
    if path is None:
        print(f"error: {why}", file=sys.stderr)
        return 2
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size {args.size!r} is not WIDTHxHEIGHT", file=sys.stderr)
        return 2
    try:
        with HeadlessChromium(path, width=w, height=h) as browser:
            browser.goto(args.url)
            browser.wait_for(args.wait, args.timeout_s)
            time.sleep(args.settle_s)
            Path(args.out).write_bytes(browser.screenshot())
            for e in browser.errors:
                print(f"page error: {e}", file=sys.stderr)
    except (TransportError, TimeoutError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
