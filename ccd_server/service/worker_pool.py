"""The tiled CCD's worker processes: start one per tile, restart the ones that die, stop them.

Each worker is a separate interpreter (``ccd-server tile-worker``; never a fork after Zenoh is
up) that gets the coordinator's resolved scenario on stdin and connects to the coordinator's
endpoints; gossip links it to the nodes. A worker exits on its own if its parent goes away.
Supervision itself (restart budget ``ccd.worker_restarts``, SIGTERM then SIGKILL after
``ccd.worker_stop_grace_s``) is ``wsn_common.io.supervisor.Supervisor``.
"""

from __future__ import annotations

import logging
import os
import sys

from wsn_common.config import ScenarioConfig, dump_config
from wsn_common.io.supervisor import Supervisor
from wsn_common.tiling import TileLayout

log = logging.getLogger("ccd_server.workers")


class WorkerPool:
    def __init__(self, cfg: ScenarioConfig, layout: TileLayout, connect: list[str], *,
                 log_level: str = "INFO", session_options: tuple[str, ...] | list[str] = ()) -> None:
        self.cfg = cfg
        self.layout = layout
        self.connect = list(connect)
        self.log_level = log_level
        # --secure DIR / --zenoh-config FILE of the coordinator: a worker is the CCD's identity
        self.session_options = list(session_options)
        self.failed: set[str] = set()  # out of restarts
        self._children = Supervisor(stop_grace_s=cfg.ccd.worker_stop_grace_s,
                                    restarts=cfg.ccd.worker_restarts, kind="tile worker")

    def _argv(self, tile_id: str) -> list[str]:
        cmd = [sys.executable, "-m", "ccd_server.cli", "tile-worker", "--config-json", "-",
               "--tiles", self.layout.spec, "--tile", tile_id, "--parent-pid", str(os.getpid()),
               "--log-level", self.log_level]
        for ep in self.connect:
            cmd += ["--connect", ep]
        return cmd + self.session_options

    def start(self) -> None:
        resolved = dump_config(self.cfg).encode()
        for tid in self.layout.ids:
            self._children.start(tid, self._argv(tid), stdin_payload=resolved)
        log.info("started %d tile workers: %s", len(self.layout.ids),
                 ", ".join(f"{tid}={pid}" for tid, pid in self._children.pids().items()))

    def pids(self) -> dict[str, int]:
        """Tile id -> the pid of its current worker process."""
        return self._children.pids()

    def check(self) -> None:
        """Restart workers that exited (at most ``ccd.worker_restarts`` times each)."""
        for ev in self._children.check():
            if ev.restarted:
                log.error("tile worker %s exited with status %d: restart %d of %d", ev.name,
                          ev.returncode, ev.restarts, ev.restart_budget)
            else:
                log.error("tile worker %s exited with status %d and is out of restarts: its tile "
                          "stays indeterminate", ev.name, ev.returncode)
                self.failed.add(ev.name)

    def stop(self) -> None:
        self._children.stop()


__all__ = ["WorkerPool"]
