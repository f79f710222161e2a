"""Child processes of one parent: start by argv, watch, restart within a budget, stop.

Theory of operation
-------------------
Every child is a fresh interpreter started with ``subprocess`` (never a fork: a fork after a
Zenoh session is open copies its runtime threads' locks in whatever state they were in). A
child may get a payload on stdin (the resolved scenario as JSON, so every child runs exactly
the parent's config) and may log into a file. ``check()`` polls each child without blocking
and reports each exit once as a ``ChildExited``; a child with restarts left in its budget is
started again with the same argv and payload. The budget is ``restarts`` per child in all, or,
with ``restart_window_s``, a rate: at most ``restarts`` restarts in any window of that length
(a long-running child may die now and then for ever, a crash loop still ends). With
``restart_clean_exits=False`` a child that exited with status 0 finished its work and stays
down. ``stop()`` sends SIGTERM to every child still
running, waits until a common deadline ``stop_grace_s`` away, then SIGKILLs the stragglers.
Signals go to the children's own pids (``Popen``), never to a process group or a name, so a
supervisor only ever ends what it started.

The callers log in their own words (a tile worker, a node process); this module only counts.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("wsn_common.supervisor")


@dataclass(frozen=True)
class ChildExited:
    """One child's exit, as seen by ``Supervisor.check``.

    ``restarted``: a new process was started in its place (``restarts`` counts them so far);
    otherwise the child stays down (out of restarts, or restarts not wanted).
    """

    name: str
    pid: int
    returncode: int
    restarted: bool
    restarts: int
    restart_budget: int


@dataclass
class _Child:
    name: str
    argv: list[str]
    stdin_payload: bytes | None
    log_path: Path | None
    cwd: Path | None
    proc: subprocess.Popen
    restarts: int = 0
    reported: bool = False  # its exit was reported and it was not restarted
    restart_times: list[float] = field(default_factory=list)  # time.monotonic() of each restart


class Supervisor:
    """The children of this process.

    Parameters
    ----------
    stop_grace_s : float
        ``stop()`` kills a child that has not exited this long after SIGTERM.
    restarts : int
        How often ``check()`` restarts each child that exited (0: never).
    kind : str
        What a child is, for the log (``"tile worker"``).
    env : dict or None
        The children's environment (default: a copy of this process's).
    restart_window_s : float or None
        None: ``restarts`` in all per child. A number: at most ``restarts`` restarts of a child
        within any window of this many seconds.
    restart_clean_exits : bool
        False: a child that exited with status 0 is not restarted.
    """

    def __init__(self, *, stop_grace_s: float, restarts: int = 0, kind: str = "child",
                 env: dict[str, str] | None = None, restart_window_s: float | None = None,
                 restart_clean_exits: bool = True) -> None:
        self.kind = kind
        self.stop_grace_s = float(stop_grace_s)
        self.restarts = int(restarts)
        self.env = env
        self.restart_window_s = None if restart_window_s is None else float(restart_window_s)
        self.restart_clean_exits = bool(restart_clean_exits)
        self._children: dict[str, _Child] = {}

    # ---- starting ------------------------------------------------------------------------------
    def start(self, name: str, argv: list[str], *, stdin_payload: bytes | None = None,
              log_path: Path | str | None = None, cwd: Path | str | None = None) -> int:
        """Start child ``name`` (unique) and return its pid.

        ``stdin_payload`` is written to its stdin, which is then closed (no payload: stdin is
        /dev/null). ``log_path``: its stdout and stderr go to this file, else to ours.
        """
        if name in self._children:
            raise KeyError(f"a child named {name!r} was already started")
        log_file = Path(log_path) if log_path else None
        work_dir = Path(cwd) if cwd else None
        proc = self._spawn(argv, stdin_payload, log_file, work_dir, append_log=False)
        self._children[name] = _Child(name, list(argv), stdin_payload, log_file, work_dir, proc)
        return proc.pid

    def _spawn(self, argv: list[str], stdin_payload: bytes | None, log_path: Path | None,
               cwd: Path | None, *, append_log: bool) -> subprocess.Popen:
        out = open(log_path, "ab" if append_log else "wb") if log_path else None
        try:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE if stdin_payload is not None else subprocess.DEVNULL,
                stdout=out, stderr=subprocess.STDOUT if out is not None else None,
                cwd=cwd, env=self.env if self.env is not None else os.environ.copy(),
            )
        finally:
            if out is not None:
                out.close()  # the child holds its own descriptor
        if stdin_payload is not None and proc.stdin is not None:
            try:
                proc.stdin.write(stdin_payload)
                proc.stdin.close()
            except BrokenPipeError:  # it died at once: check() will see its status
                pass
        return proc

    def _respawn(self, child: _Child) -> subprocess.Popen:
        return self._spawn(child.argv, child.stdin_payload, child.log_path, child.cwd, append_log=True)

    # ---- watching --------------------------------------------------------------------------------
    def check(self) -> list[ChildExited]:
        """Poll every child; report each exit once, restarting it while its budget lasts."""
        events = []
        for child in self._children.values():
            code = child.proc.poll()
            if code is None or child.reported:
                continue
            pid = child.proc.pid
            if self._may_restart(child, code):
                child.restarts += 1
                child.restart_times.append(time.monotonic())
                child.proc = self._respawn(child)
                events.append(ChildExited(child.name, pid, code, True, child.restarts, self.restarts))
            else:
                child.reported = True
                events.append(ChildExited(child.name, pid, code, False, child.restarts, self.restarts))
        return events

    def _may_restart(self, child: _Child, code: int) -> bool:
        """Whether ``child``, just exited with ``code``, is within its restart budget."""
        if code == 0 and not self.restart_clean_exits:
            return False
        if self.restart_window_s is None:
            return child.restarts < self.restarts
        since = time.monotonic() - self.restart_window_s
        return sum(t > since for t in child.restart_times) < self.restarts

    def pid(self, name: str) -> int:
        """The pid of child ``name``'s current process."""
        return self._children[name].proc.pid

    def pids(self) -> dict[str, int]:
        return {name: c.proc.pid for name, c in self._children.items()}

    def returncode(self, name: str) -> int | None:
        """Child ``name``'s exit status, None while it runs (negative: killed by that signal)."""
        return self._children[name].proc.poll()

    def running(self) -> list[str]:
        return [name for name, c in self._children.items() if c.proc.poll() is None]

    def all_exited(self) -> bool:
        return all(c.proc.poll() is not None for c in self._children.values())

    # ---- stopping ---------------------------------------------------------------------------------
    def stop(self) -> dict[str, int]:
        """SIGTERM every running child, SIGKILL those still running ``stop_grace_s`` later.

        Returns each child's exit status; a killed child's is ``-SIGKILL``. Idempotent.
        """
        for child in self._children.values():
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.stop_grace_s
        codes = {}
        for child in self._children.values():
            try:
                codes[child.name] = child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s %s (pid %d) did not stop within %.1f s of SIGTERM, killing it",
                            self.kind, child.name, child.proc.pid, self.stop_grace_s)
                child.proc.kill()
                codes[child.name] = child.proc.wait()
        return codes

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


__all__ = ["ChildExited", "Supervisor"]
