"""The tiled CCD's worker processes: start one per tile, restart the ones that die, stop them.

Each worker is a separate interpreter (``ccd-server tile-worker``; never a fork after Zenoh is
up) that gets the coordinator's resolved scenario on stdin and connects to the coordinator's
endpoints; gossip links it to the nodes. A worker exits on its own if its parent goes away.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

from wsn_common.config import ScenarioConfig, dump_config
from wsn_common.tiling import TileLayout

log = logging.getLogger("ccd_server.workers")

STOP_GRACE_S = 5.0


@dataclass
class _Worker:
    tile_id: str
    proc: subprocess.Popen
    restarts: int = 0


class WorkerPool:
    def __init__(self, cfg: ScenarioConfig, layout: TileLayout, connect: list[str], *,
                 log_level: str = "INFO") -> None:
        self.cfg = cfg
        self.layout = layout
        self.connect = list(connect)
        self.log_level = log_level
        self.workers: dict[str, _Worker] = {}
        self.failed: set[str] = set()  # out of restarts

    def _spawn(self, tile_id: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "ccd_server.cli", "tile-worker", "--config-json", "-",
               "--tiles", self.layout.spec, "--tile", tile_id, "--parent-pid", str(os.getpid()),
               "--log-level", self.log_level]
        for ep in self.connect:
            cmd += ["--connect", ep]
        p = subprocess.Popen(cmd, stdin=subprocess.PIPE, env=os.environ.copy())
        p.stdin.write(dump_config(self.cfg).encode())
        p.stdin.close()
        return p

    def start(self) -> None:
        for tid in self.layout.ids:
            self.workers[tid] = _Worker(tid, self._spawn(tid))
        log.info("started %d tile workers: %s", len(self.workers),
                 ", ".join(f"{w.tile_id}={w.proc.pid}" for w in self.workers.values()))

    def check(self) -> None:
        """Restart workers that exited (at most ``ccd.worker_restarts`` times each)."""
        for w in self.workers.values():
            code = w.proc.poll()
            if code is None or w.tile_id in self.failed:
                continue
            if w.restarts >= self.cfg.ccd.worker_restarts:
                log.error("tile worker %s exited with status %d and is out of restarts: its tile "
                          "stays indeterminate", w.tile_id, code)
                self.failed.add(w.tile_id)
                continue
            w.restarts += 1
            log.error("tile worker %s exited with status %d: restart %d of %d", w.tile_id, code,
                      w.restarts, self.cfg.ccd.worker_restarts)
            w.proc = self._spawn(w.tile_id)

    def stop(self) -> None:
        for w in self.workers.values():
            if w.proc.poll() is None:
                w.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for w in self.workers.values():
            try:
                w.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("tile worker %s did not stop, killing it", w.tile_id)
                w.proc.kill()
                w.proc.wait()


__all__ = ["WorkerPool"]
