"""The viewer's shell: a plain Zenoh client that feeds a ``ViewerState`` and its outputs.

It needs nothing from the CCD but the protocol (docs/PROTOCOL.md), so it works beside a CCD it
did not start. Transport threads only enqueue what arrives; one loop thread (``run``) owns the
state: it feeds it, records the raw samples, and hands the changed names to the outputs (the
Foxglove bridge, the web page). Queries (``ccd/status``, ``ccd/map``, ``sensors/*``,
``world/state/*``) are blocking, so they run in a small executor and their replies come back
through the same queue; at most one of each kind is outstanding. The CCD builds its
``ccd/map`` reply on its event loop (seconds for a 2000 x 2000 map), so snapshots are asked at
most ``viewer.snapshot_max_duty`` of the time the last one took; S between snapshots comes from
``ccd/map/updates``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from ccd_server.viewer.state import ViewerState
from wsn_common.config import ScenarioConfig
from wsn_common.io.transport import Transport
from wsn_common.protocol import Keys

log = logging.getLogger("ccd_server.viewer")

Output = Callable[[set[str], float], None]  # (changed names, now_s), on the loop thread


class ViewerClient:
    """Subscribes the protocol's keys on ``bus`` and keeps ``state`` current. ``recorder`` (an
    ``McapRecorder``) gets every raw sample; with ``readings`` the readings batches too (they
    are most of the traffic, so only a recording asks for them)."""

    def __init__(self, cfg: ScenarioConfig, bus: Transport, state: ViewerState | None = None, *,
                 outputs: list[Output] | None = None, recorder=None, readings: bool = False,
                 clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.vcfg = cfg.viewer
        self.bus = bus
        self.keys = Keys(cfg.network.prefix)
        self.state = state or ViewerState(prefix=self.keys.prefix, default_radius_m=cfg.robot.radius_m,
                                          update_buffer=self.vcfg.update_buffer)
        self.outputs = list(outputs or [])
        self.recorder = recorder
        self.readings = readings
        self.clock = clock
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._pool = ThreadPoolExecutor(max_workers=3, thread_name_prefix="viewer-query")
        self._busy: set[str] = set()
        self._busy_lock = threading.Lock()
        self._closed = False
        self._last: dict[str, float] = {}
        self._took: dict[str, float] = {}  # how long the last query of each kind took, seconds
        self.samples = 0

    # ---- transport threads --------------------------------------------------------------------
    def _on_sample(self, key: str, payload: bytes) -> None:
        self._inbox.put(("msg", key, payload, self.clock()))

    def _on_token(self, key: str, alive: bool) -> None:
        self._inbox.put(("live", key, alive, self.clock()))

    def start(self) -> None:
        k = self.keys
        keys = [k.sensors_all, k.world_commands, k.world_events_all, k.ccd_map_updates,
                k.robot_pose_all, k.robot_goal_all, k.robot_path_all, k.ccd_tiling,
                # a replay puts query replies as samples; a live CCD never puts on these
                k.ccd_map, k.ccd_status, k.world_state_all]
        if self.readings:
            keys += [k.readings_all, f"{k.prefix}/tiles/*/readings/*"]
        for key in keys:
            self.bus.subscribe(key, self._on_sample)
        self.bus.liveliness_subscribe(k.nodes_all, self._on_token, history=True)
        self._query("sensors", k.sensors_all)
        self._query("world", k.world_state_all)
        self._query("map", k.ccd_map)
        self._query("status", k.ccd_status)

    def _query(self, kind: str, selector: str) -> None:
        with self._busy_lock:
            if self._closed or kind in self._busy:
                return
            self._busy.add(kind)
        self._last[kind] = self.clock()

        def run() -> None:
            t0 = time.monotonic()
            try:
                for key, payload in self.bus.get(selector, timeout_s=self.vcfg.query_timeout_s):
                    self._inbox.put(("msg", key, payload, self.clock()))
            except Exception as err:  # a closing session: the loop is ending anyway
                log.debug("query %s failed: %s", selector, err)
            finally:
                self._took[kind] = time.monotonic() - t0
                with self._busy_lock:
                    self._busy.discard(kind)

        self._pool.submit(run)

    # ---- the loop thread --------------------------------------------------------------------
    def step(self, timeout_s: float = 0.05) -> set[str]:
        """Process what arrived (waiting at most ``timeout_s`` for the first item), run the
        periodic queries, and tell the outputs; returns what changed."""
        changed: set[str] = set()
        try:
            item = self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            item = None
        while item is not None:
            changed |= self._handle(item)
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                item = None
        now = self.clock()
        changed |= self.state.prune_robots(now, self.vcfg.robot_stale_s)
        self._periodic(now)
        for out in self.outputs:
            try:
                out(changed, now)
            except Exception:  # one broken output must not stop the others or the state
                log.exception("viewer output %r failed", out)
        return changed

    def _handle(self, item) -> set[str]:
        kind, key, value, t = item
        self.samples += 1
        if kind == "live":
            if self.recorder is not None:
                self.recorder.liveliness(key, value, t)
            changed = self.state.on_liveliness(key, value, t)
            if value:  # a late node: ask its announcement
                node = self.keys.last_segment(key)
                self._query(f"sensors/{node}", f"{self.keys.prefix}/sensors/{node}")
            return changed
        if self.recorder is not None:
            self.recorder.raw(key, value, t)
        return self.state.on_message(key, value, t)

    def _periodic(self, now: float) -> None:
        v, st, k = self.vcfg, self.state, self.keys
        if now - self._last.get("status", 0.0) >= v.status_interval_s:
            self._query("status", k.ccd_status)
        every = v.snapshot_retry_s if st.needs_snapshot else v.snapshot_interval_s
        every = max(every, self._took.get("map", 0.0) / v.snapshot_max_duty)  # spare the CCD's loop
        if now - self._last.get("map", 0.0) >= every:
            self._query("map", k.ccd_map)
        if st.needs_world_state and now - self._last.get("world", 0.0) >= v.snapshot_retry_s:
            self._query("world", k.world_state_all)

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            self.step()

    def close(self) -> None:
        with self._busy_lock:
            self._closed = True
        self._pool.shutdown(wait=False, cancel_futures=True)


__all__ = ["Output", "ViewerClient"]
