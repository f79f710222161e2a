"""Shared fixtures: isolated Zenoh sessions on loopback, free ports, bounded waits."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from wsn_common.config import NetworkConfig


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    """A fresh loopback endpoint for one test's hub (the CCD listens, others connect)."""
    return f"tcp/127.0.0.1:{free_port()}"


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
