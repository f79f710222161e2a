"""Shared fixtures: isolated Zenoh sessions on loopback, free ports, bounded waits, and a
check that the test run writes nothing that git tracks (run outputs belong in ``out/``)."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from wsn_common.config import NetworkConfig
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.io.endpoints import free_endpoint, free_port

ROOT = Path(__file__).resolve().parent.parent
# what a run may never touch: the published results (and it may drop no file in the root)
PUBLISHED = ("docs/figures/", "benchmarks/results.json")

__all__ = ["free_endpoint", "free_port", "published_state", "wait_for", "wait_for_sync"]


def published_state() -> list[str] | None:
    """``git status --porcelain`` lines for the published results and for new files in the
    repository root (None outside a git work tree). Source edits are not its business."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        return None
    proc = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        return None
    lines = []
    for line in proc.stdout.splitlines():
        path = line[3:].strip('"')
        if path.startswith(PUBLISHED) or (line.startswith("??") and "/" not in path):
            lines.append(line)
    return sorted(lines)


@pytest.fixture(scope="session", autouse=True)
def _the_test_run_writes_nothing_tracked():
    before = published_state()
    yield
    after = published_state()
    if before is not None and after is not None and after != before:
        new = sorted(set(after) - set(before))
        pytest.fail(f"the test run changed published or root files (outputs belong in out/): {new}")


@pytest.fixture(scope="session", autouse=True)
def _kernels_compiled():
    """Compile the numba kernels once, before the first test, as the CLI does before a service
    goes live (``ccd_server.tools.warmup``). On a cold cache (a fresh clone, as in CI) the first
    call of each kernel compiles for seconds inside whatever test makes it, on the event loop:
    a bounded wait for "readings processed" then timed out on a slow machine, though nothing was
    wrong. Tests that check the warm-up itself run it in a fresh interpreter."""
    from ccd_server.tools.warmup import compile_kernels
    from wsn_common.config import ScenarioConfig

    compile_kernels(ScenarioConfig())


@pytest.fixture
def endpoint() -> str:
    """A fresh loopback endpoint for one test's hub (the CCD listens, others connect)."""
    return free_endpoint()


@pytest.fixture
def network():
    """An in-memory network for shell tests (closed after the test)."""
    net = MemoryNetwork()
    yield net
    net.close()


@pytest.fixture
def net() -> NetworkConfig:
    return NetworkConfig(lease_s=1.0)


async def wait_for(pred, timeout_s: float = 10.0, interval_s: float = 0.05, what: str = "condition"):
    """Poll ``pred()`` (sync) on the loop until true; fail the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        await asyncio.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def wait_for_sync(pred, timeout_s: float = 10.0, interval_s: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
