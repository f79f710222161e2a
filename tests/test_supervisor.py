"""The child-process supervisor and the endpoint helpers, with tiny ``python -c`` children."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from conftest import wait_for_sync
from wsn_common.errors import TransportError
from wsn_common.io.endpoints import check_endpoint, concrete_endpoint, free_endpoint, free_port
from wsn_common.io.supervisor import ChildExited, Supervisor


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def exits(sup: Supervisor, n: int, timeout_s: float = 20.0) -> list[ChildExited]:
    """Poll ``check()`` until it has reported ``n`` exits."""
    seen: list[ChildExited] = []
    wait_for_sync(lambda: seen.extend(sup.check()) or len(seen) >= n, timeout_s=timeout_s,
                  what=f"{n} child exits")
    return seen


def test_the_payload_arrives_on_stdin_and_each_exit_is_reported_once(tmp_path):
    sup = Supervisor(stop_grace_s=2.0)
    sup.start("reader", py("import sys; sys.exit(0 if sys.stdin.read() == 'config json' else 3)"),
              stdin_payload=b"config json")
    sup.start("failer", py("import sys; sys.exit(7)"))
    events = {e.name: e for e in exits(sup, 2)}
    assert events["reader"].returncode == 0 and events["failer"].returncode == 7
    assert not any(e.restarted for e in events.values())
    assert sup.check() == [] and sup.all_exited()
    assert sup.stop() == {"reader": 0, "failer": 7}


def test_a_child_is_restarted_within_its_budget_then_left_down(tmp_path):
    log = tmp_path / "child.log"
    sup = Supervisor(stop_grace_s=2.0, restarts=2)
    first_pid = sup.start("w", py("import sys; print('started', flush=True); sys.exit(1)"), log_path=log)
    events = exits(sup, 3)
    assert [(e.restarted, e.restarts, e.restart_budget) for e in events] == [(True, 1, 2), (True, 2, 2), (False, 2, 2)]
    assert events[0].pid == first_pid and len({e.pid for e in events}) == 3
    time.sleep(0.3)
    assert sup.check() == [], "an exhausted child is reported once"
    assert log.read_text().split() == ["started"] * 3  # restarts append to the log


def test_stop_terminates_then_kills_a_child_that_ignores_sigterm(tmp_path):
    log = tmp_path / "stubborn.log"
    sup = Supervisor(stop_grace_s=0.5)
    sup.start("polite", py("import time; time.sleep(60)"))
    sup.start("stubborn", py("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                             "print('ready', flush=True); time.sleep(60)"), log_path=log)
    wait_for_sync(lambda: "ready" in log.read_text(), what="the stubborn child ignoring SIGTERM")
    assert sorted(sup.running()) == ["polite", "stubborn"]
    t = time.monotonic()
    codes = sup.stop()
    elapsed = time.monotonic() - t
    assert codes == {"polite": -signal.SIGTERM, "stubborn": -signal.SIGKILL}
    assert 0.4 <= elapsed < 5.0, elapsed
    assert sup.stop() == codes  # idempotent


def test_stop_ends_only_its_own_children():
    stranger = subprocess.Popen(py("import time; time.sleep(60)"))
    try:
        with Supervisor(stop_grace_s=1.0) as sup:
            sup.start("mine", py("import time; time.sleep(60)"))
        assert sup.returncode("mine") == -signal.SIGTERM
        assert stranger.poll() is None
    finally:
        stranger.kill()
        stranger.wait()


def test_a_child_that_dies_before_reading_its_payload_is_just_an_exit():
    sup = Supervisor(stop_grace_s=1.0)
    sup.start("gone", py("import os; os._exit(4)"), stdin_payload=b"x" * (1 << 20))
    assert [e.returncode for e in exits(sup, 1)] == [4]


def test_names_are_unique():
    sup = Supervisor(stop_grace_s=1.0)
    sup.start("a", py("pass"))
    with pytest.raises(KeyError):
        sup.start("a", py("pass"))
    sup.stop()


# ---- endpoints -------------------------------------------------------------------------------------


def test_free_endpoints_are_loopback_and_bindable():
    import socket

    ep = free_endpoint()
    assert ep.startswith("tcp/127.0.0.1:")
    with socket.socket() as s:
        s.bind(("127.0.0.1", int(ep.rsplit(":", 1)[1])))
    assert 0 < free_port() <= 65535
    filled = concrete_endpoint("tcp/127.0.0.1:0")
    assert filled.startswith("tcp/127.0.0.1:") and not filled.endswith(":0")
    assert concrete_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"


@pytest.mark.parametrize("ep,listen,words", [
    ("foo", True, ["--listen 'foo'", "PROTOCOL/ADDRESS"]),
    ("tcp/nonsense", True, ["HOST:PORT"]),
    ("tcp/127.0.0.1:70000", True, ["port 70000", "0..65535"]),
    ("tcp/127.0.0.1:0", False, ["--connect", "port 0"]),
    ("tcp/127.0.0.1", False, ["HOST:PORT"]),
])
def test_malformed_endpoints_are_named(ep, listen, words):
    with pytest.raises(TransportError) as e:
        check_endpoint(ep, listen=listen)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:0", "tcp/localhost:7447", "tcp/[::1]:7447", "udp/10.0.0.1:7447",
                                "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/zenoh.sock"])
def test_wellformed_endpoints_pass(ep):
    assert check_endpoint(ep, listen=True) == ep


def test_a_restart_window_bounds_the_rate_not_the_total():
    """At most 2 restarts in any 1.5 s: a crash loop stops; after a quiet window it may restart again."""
    sup = Supervisor(stop_grace_s=2.0, restarts=2, restart_window_s=1.5)
    sup.start("crasher", py("import sys; sys.exit(5)"))
    seen = exits(sup, 3)
    assert [e.restarted for e in seen] == [True, True, False]
    assert sup.check() == [] and sup.all_exited()  # reported once, stays down
    sup.stop()
    slow = Supervisor(stop_grace_s=2.0, restarts=1, restart_window_s=0.5)
    slow.start("sleeper", py("import time, sys; time.sleep(0.8); sys.exit(5)"))
    seen = exits(slow, 3)  # each run outlives the window: the budget is back every time
    assert all(e.restarted for e in seen) and seen[-1].restarts == 3
    slow.stop()


def test_clean_exits_can_be_left_down():
    sup = Supervisor(stop_grace_s=2.0, restarts=3, restart_clean_exits=False)
    sup.start("done", py("import sys; sys.exit(0)"))
    sup.start("died", py("import os, signal; os.kill(os.getpid(), signal.SIGKILL)"))
    seen = exits(sup, 2)
    by_name = {e.name: e for e in seen if e.name == "done"}
    assert by_name["done"].restarted is False and by_name["done"].returncode == 0
    died = [e for e in seen if e.name == "died"]
    assert died and died[0].restarted and died[0].returncode == -signal.SIGKILL
    sup.stop()
