"""``ccd-server view`` and ``ccd-server replay`` as a user runs them: bad input is one
``error:`` line and exit 2; a real run records a CCD it did not start and replays it."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")

from mcap.reader import make_reader  # noqa: E402

from ccd_server.service.map_service import MapService  # noqa: E402
from wsn_common.config import config_from_dict  # noqa: E402
from wsn_common.io.endpoints import free_endpoint  # noqa: E402
from wsn_common.io.zenoh_bus import Bus  # noqa: E402
from wsn_common.protocol import Keys  # noqa: E402

CLI = [sys.executable, "-m", "ccd_server.cli"]


def run(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args, message", [
    (["view", "--foxglove", "nope"], "--foxglove: 'nope' is not HOST:PORT"),
    (["view", "--http", "127.0.0.1:99999"], "--http:"),
    (["view", "--record", "out/x.txt", "--no-foxglove"], "must end in .mcap"),
    (["view", "--record", "/no/such/dir/x.mcap", "--no-foxglove"], "does not exist"),
    (["replay", "/no/such.mcap", "--connect", "tcp/127.0.0.1:1"], "does not exist"),
    (["replay", "/no/such.mcap"], "needs --connect EP"),
    (["replay", "/no/such.mcap", "--speed", "-1", "--connect", "tcp/127.0.0.1:1"], "--speed"),
])
def test_bad_input_is_one_error_line(args, message):
    p = run(*args)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in p.stderr


def test_view_records_a_ccd_it_did_not_start_and_replay_puts_it_back(tmp_path):
    cfg = config_from_dict({"area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025}})
    keys = Keys()
    ep = free_endpoint()
    path = tmp_path / "cli.mcap"

    async def scenario() -> subprocess.CompletedProcess:
        bus = Bus.open(cfg.network, listen=[ep], connect=[])
        service = MapService(cfg, bus)
        await service.start()
        try:
            proc = await asyncio.create_subprocess_exec(
                *CLI, "view", "--connect", ep, "--foxglove", "127.0.0.1:0", "--record", str(path),
                "--duration", "3", "--set", 'viewer.status_interval_s=0.2',
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
            out, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            return subprocess.CompletedProcess([], proc.returncode, out.decode(), err.decode())
        finally:
            await service.stop()
            bus.close()

    p = asyncio.run(scenario())
    assert p.returncode == 0, p.stderr
    assert "foxglove: ws://127.0.0.1:" in p.stdout and f"recording to {path}" in p.stdout
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts[keys.ccd_status] >= 5 and counts[keys.ccd_map] >= 1 and counts["/status"] >= 5

    got: list[str] = []
    ep2 = free_endpoint()
    with Bus.open(cfg.network, listen=[ep2], connect=[]) as hub:
        hub.subscribe(f"{keys.prefix}/**", lambda key, payload: got.append(key))
        time.sleep(0.3)
        p = run("replay", str(path), "--speed", "0", "--connect", ep2)
        time.sleep(0.5)
    assert p.returncode == 0, p.stderr
    raw = sum(n for topic, n in counts.items() if not topic.startswith("/"))  # the protocol's channels
    assert f"replayed {raw} messages" in p.stdout
    assert got.count(keys.ccd_status) == counts[keys.ccd_status] and got.count(keys.ccd_map) == counts[keys.ccd_map]
