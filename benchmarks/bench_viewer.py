"""Viewer load: a 2000 x 2000 map changing, the viewer attached and detached.

One CCD (``ccd-server run --no-nav --no-baselines``) on a 50 m x 50 m area at 2.5 cm (2000 x
2000 raster, ``cell_corners`` on 1 m cells: 10,000 sensors) and two ``sensor-nodes`` processes
at a fixed rate (``RATE_HZ`` rounds/s: 10,000 x RATE_HZ readings/s offered) run as the real
CLIs on a free loopback port. To keep the map changing everywhere, not only while it converges,
this process also moves a box around the area with world commands every ``MOVE_S``.

Phases of ``PHASE_S`` each: **A** no viewer, **B** the viewer attached (``ViewerClient`` in this
process with the Foxglove server, and a plain WebSocket client subscribed to every topic, as a
Foxglove app would be), **A'** detached again. Per phase:

- **ingest** = readings the CCD applied (``ccd/status``) per second; the drop is B against the
  mean of A and A' (a drift of the machine shows as A vs A'). At a fixed offered rate this says
  whether the CCD still keeps up with the viewer on the same 2 cores. (Nodes as fast as they
  can would measure capacity instead, but a saturated CCD answers ``ccd/status`` only after
  tens of seconds: its queryables run on its flooded loop, so it cannot be measured that way.)
- **lag** (phase B) = the CCD's map version in its status minus the viewer's version at that
  moment (in versions, and in seconds from the update's CCD stamp to the viewer applying it);
- bytes per second of ``ccd/map/updates`` (what every viewer costs the network) and of the
  Foxglove WebSocket.

Bounded: about ``3 * PHASE_S`` plus start-up; it writes only under ``out/bench/viewer``.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Processes, ROOT, free_endpoint, main, median, say, table, target, wait_until  # noqa: E402

NAME = "bench_viewer"
CONFIG = ROOT / "configs" / "paper_static.toml"
OVERRIDES = ["area.width_m=50.0", "area.height_m=50.0", "area.cell_m=1.0", "world.obstacles=[]"]
RATE_HZ = 2.0
MOVE_S = 0.5
OUT = ROOT / "out" / "bench" / "viewer"


def _cfg():
    from wsn_common.config import load_config

    return load_config(str(CONFIG), OVERRIDES)


def _set_args() -> list[str]:
    return [a for o in OVERRIDES for a in ("--set", o)]


class Probe:
    """This process's session: CCD status polling, the moving box, update byte counts."""

    def __init__(self, cfg, endpoint: str) -> None:
        from wsn_common.io.zenoh_bus import Bus
        from wsn_common.protocol import Keys

        self.cfg = cfg
        self.keys = Keys(cfg.network.prefix)
        self.bus = Bus.open(cfg.network, connect=[endpoint])
        self.update_bytes = 0
        self.updates = 0
        self.bus.subscribe(self.keys.ccd_map_updates, self._on_update)
        self.rng = np.random.default_rng(7)

    def _on_update(self, key: str, payload: bytes) -> None:
        self.update_bytes += len(payload)
        self.updates += 1

    def status(self) -> dict | None:
        replies = self.bus.get(self.keys.ccd_status, timeout_s=10.0)
        return json.loads(replies[0][1]) if replies else None

    def status_now(self) -> tuple[dict, float]:
        """A status and when it arrived; a saturated CCD answers late, so ask until it does."""
        st = wait_until(self.status, timeout_s=60, interval_s=0.1)
        if st is None:
            raise RuntimeError("the CCD did not answer ccd/status within 60 s")
        return st, time.time()

    def move_box(self) -> None:
        from wsn_common.protocol import WorldCommand

        x, y = self.rng.uniform(2, 46, size=2)
        cmd = WorldCommand(op="add", id="mover", shape={"type": "rect", "min": [x, y], "max": [x + 2.0, y + 1.5]})
        self.bus.put(self.keys.world_commands, cmd.to_bytes(), command=True)

    def close(self) -> None:
        self.bus.close()


class AttachedViewer:
    """The viewer as ``ccd-server view --foxglove`` runs it, plus a WebSocket client of it."""

    def __init__(self, cfg, endpoint: str) -> None:
        from wsn_common.io.endpoints import free_port
        from wsn_common.io.zenoh_bus import Bus
        from ccd_server.viewer.bridge import FoxgloveSink, SceneBridge
        from ccd_server.viewer.client import ViewerClient

        self.bus = Bus.open(cfg.network, connect=[endpoint])
        self.sink = FoxgloveSink("127.0.0.1", free_port(), map_interval_s=cfg.viewer.map_publish_interval_s)
        self.client = ViewerClient(cfg, self.bus)
        self.bridge = SceneBridge(self.client.state, [self.sink], grid_max_points=cfg.viewer.grid_max_points,
                                  repeat_s=cfg.viewer.scene_repeat_s, map_max_duty=cfg.viewer.map_max_duty)
        self.client.outputs.append(self.bridge.publish)
        self.delays: list[float] = []
        self._last_v = None
        self.client.outputs.append(self._track)
        self.stop = threading.Event()
        self.ws_bytes = 0
        self.ws_messages = 0

    def _track(self, changed, now) -> None:
        st = self.client.state
        if st.map_version != self._last_v and st.last_update_stamp is not None:
            self._last_v = st.map_version
            self.delays.append(now - st.last_update_stamp)

    def start(self) -> None:
        self.client.start()
        self.thread = threading.Thread(target=self.client.run, args=(self.stop,), daemon=True)
        self.thread.start()
        self.ws_thread = threading.Thread(target=lambda: asyncio.run(self._ws()), daemon=True)
        self.ws_thread.start()

    async def _ws(self) -> None:
        import websockets

        async with websockets.connect(f"ws://127.0.0.1:{self.sink.port}", subprotocols=["foxglove.sdk.v1"],
                                      max_size=None) as ws:
            subscribed: set[int] = set()
            while not self.stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except asyncio.TimeoutError:
                    continue
                if isinstance(msg, str):
                    doc = json.loads(msg)
                    if doc.get("op") == "advertise":
                        new = [c["id"] for c in doc["channels"] if c["id"] not in subscribed]
                        subscribed.update(new)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": cid, "channelId": cid} for cid in new]}))
                else:
                    self.ws_bytes += len(msg)
                    self.ws_messages += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10)
        self.ws_thread.join(timeout=5)
        self.client.close()
        self.sink.close()
        self.bus.close()


def phase(probe: Probe, seconds: float, label: str, viewer: AttachedViewer | None = None) -> dict:
    """Ingest over ``seconds`` (first and last status), moving the box; lag samples with a viewer."""
    s0, t0 = probe.status_now()
    b0, u0 = probe.update_bytes, probe.updates
    ws0 = viewer.ws_bytes if viewer else 0
    lags: list[int] = []
    next_move = time.time()
    next_status = time.time() + 0.5
    while time.time() - t0 < seconds:
        now = time.time()
        if now >= next_move:
            probe.move_box()
            next_move = now + MOVE_S
        if viewer is not None and now >= next_status:
            st = probe.status()
            v = viewer.client.state.map_version
            if st is not None and v is not None:
                lags.append(max(0, st["map_version"] - v))
            next_status = time.time() + 0.5
        time.sleep(0.05)
    s1, t1 = probe.status_now()
    dt = t1 - t0
    out = {"label": label, "seconds": dt,
           "ingest": (s1["readings_applied"] - s0["readings_applied"]) / dt,
           "received": (s1["readings_received"] - s0["readings_received"]) / dt,
           "dropped": s1["readings_dropped"] - s0["readings_dropped"],
           "versions_per_s": (s1["map_version"] - s0["map_version"]) / dt,
           "update_bytes_per_s": (probe.update_bytes - b0) / dt, "updates_per_s": (probe.updates - u0) / dt,
           "lags": lags, "ws_bytes_per_s": ((viewer.ws_bytes - ws0) / dt) if viewer else 0.0}
    say(NAME, f"{label}: ingest {out['ingest']:,.0f}/s, map {out['versions_per_s']:.1f} versions/s, "
              f"updates {out['update_bytes_per_s'] / 1e3:.1f} kB/s" + (f", lag {lags}" if viewer else ""))
    return out


def run(quick: bool) -> dict:
    phase_s = 8.0 if quick else 20.0
    rate_hz = RATE_HZ
    OUT.mkdir(parents=True, exist_ok=True)
    cfg = _cfg()
    ep = free_endpoint()
    with Processes() as procs:
        procs.start(["ccd_server.cli", "run", "--config", str(CONFIG), *_set_args(), "--listen", ep, "--no-nav",
                     "--no-baselines", "--report-s", "3600", "--log-level", "WARNING"], OUT / "ccd.log")
        probe = Probe(cfg, ep)
        try:
            if wait_until(probe.status, timeout_s=90, interval_s=0.5) is None:
                raise RuntimeError(f"the CCD did not answer within 90 s; see {OUT / 'ccd.log'}")
            procs.start(["sensor_nodes.cli", "run", "--config", str(CONFIG), *_set_args(), "--nodes", "2",
                         "--rate", str(rate_hz), "--connect", ep, "--log-level", "WARNING"], OUT / "nodes.log")
            ok = wait_until(lambda: (probe.status() or {}).get("sensors_alive") == 10_000, timeout_s=90, interval_s=0.5)
            if not ok:
                raise RuntimeError(f"the nodes did not come up within 90 s; see {OUT / 'nodes.log'}")
            say(NAME, "CCD and nodes up; warming up")
            phase(probe, 4.0, "warm-up")
            a1 = phase(probe, phase_s, "A (no viewer)")
            viewer = AttachedViewer(cfg, ep)
            viewer.start()
            wait_until(lambda: viewer.client.state.map_version is not None, timeout_s=60, interval_s=0.2)
            say(NAME, "viewer attached (first snapshot in)")
            b = phase(probe, phase_s, "B (viewer attached)", viewer)
            st = viewer.client.state
            counters = st.counters
            delays = list(viewer.delays)
            ws_messages = viewer.ws_messages
            viewer.close()
            a2 = phase(probe, phase_s, "A' (detached)")
        finally:
            probe.close()
    base = statistics.mean([a1["ingest"], a2["ingest"]])
    drop = 1.0 - b["ingest"] / base if base > 0 else float("nan")
    lag_med = median(b["lags"]) if b["lags"] else float("nan")
    lag_max = max(b["lags"]) if b["lags"] else float("nan")
    delay_med = median(delays) if delays else float("nan")
    delay_p95 = float(np.percentile(delays, 95)) if delays else float("nan")
    rows = [[p["label"], f"{p['ingest']:,.0f}", f"{p['received']:,.0f}", p["dropped"], f"{p['versions_per_s']:.1f}",
             f"{p['updates_per_s']:.1f}", f"{p['update_bytes_per_s'] / 1e3:.1f}", f"{p['ws_bytes_per_s'] / 1e6:.2f}"]
            for p in (a1, b, a2)]
    return {
        "name": NAME, "title": "Viewer load: 2000 x 2000 map, 10,000 sensors, viewer attached vs not",
        "tables": [
            table("CCD ingest with and without the viewer (2 node processes at "
                  f"{RATE_HZ:g} Hz = {10_000 * RATE_HZ:,.0f} readings/s offered)",
                  ["phase", "applied/s", "received/s", "dropped", "map versions/s", "updates/s",
                   "ccd/map/updates kB/s", "Foxglove WS MB/s"], rows,
                  [f"ingest drop with the viewer: {100 * drop:.1f} % (B vs mean of A and A')",
                   f"viewer lag in map versions (status every 0.5 s): median {lag_med}, max {lag_max}; "
                   f"{len(b['lags'])} samples",
                   f"update delay (CCD stamp -> applied in the viewer): median {delay_med * 1e3:.0f} ms, "
                   f"p95 {delay_p95 * 1e3:.0f} ms over {len(delays)} versions",
                   f"viewer: {counters.updates_applied} updates applied, {counters.updates_missed} missed, "
                   f"{counters.snapshots} snapshots; {ws_messages} WebSocket messages received"]),
        ],
        "targets": [
            target("CCD ingest drop with the viewer attached", 100 * drop, "<=", 10.0, "%"),
            target("viewer lag behind the CCD, median", lag_med, "<=", 10.0, "map versions"),
        ],
        "data": {"A": a1, "B": b, "A2": a2, "delays_s": delays, "drop": drop},
    }


if __name__ == "__main__":
    sys.exit(main(run, __doc__))
