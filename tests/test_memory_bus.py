"""The in-memory transport: key-expression matching, delivery, queries, liveliness, crashes."""

from __future__ import annotations

import threading

import pytest

from wsn_common.io.keyexpr import intersects
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.io.transport import Transport
from wsn_common.io.zenoh_bus import Bus


@pytest.mark.parametrize("a, b, want", [
    ("wsn/readings/node0", "wsn/readings/node0", True),
    ("wsn/readings/*", "wsn/readings/node0", True),
    ("wsn/readings/*", "wsn/readings/node0/x", False),
    ("wsn/**", "wsn/readings/node0/x", True),
    ("wsn/**", "wsn", True),
    ("wsn/tiles/*/readings/*", "wsn/tiles/r0c1/readings/node1", True),
    ("wsn/tiles/*/readings/*", "wsn/tiles/r0c1/sums", False),
    ("wsn/*/path", "wsn/**/path", True),
    ("a/**/c", "a/b/d", False),
    ("other/readings/node0", "wsn/readings/*", False),
])
def test_key_expression_intersection(a, b, want):
    assert intersects(a, b) is want
    assert intersects(b, a) is want


def test_both_buses_satisfy_the_transport_protocol():
    net = MemoryNetwork()
    assert isinstance(net.bus(), Transport)
    assert all(hasattr(Bus, name) for name in ("publisher", "put", "subscribe", "queryable", "get",
                                               "token", "liveliness_subscribe", "close"))
    net.close()


def test_samples_are_delivered_in_order_on_a_transport_thread():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    got, threads = [], set()
    b.subscribe("wsn/x/*", lambda k, p: (got.append((k, p)), threads.add(threading.get_ident())))
    pub = a.publisher("wsn/x/1")
    for i in range(100):
        pub.put(bytes([i]))
    a.put("wsn/y/1", b"other")
    net.settle()
    assert got == [("wsn/x/1", bytes([i])) for i in range(100)]
    assert threading.get_ident() not in threads
    net.close()


def test_a_closed_bus_receives_nothing_and_its_tokens_vanish():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    seen, live = [], []
    a.subscribe("k", lambda k, p: seen.append(p))
    a.token("wsn/alive/a")
    b.liveliness_subscribe("wsn/alive/*", lambda k, alive: live.append((k, alive)))
    net.settle()
    assert live == [("wsn/alive/a", True)]  # history
    a.close()
    b.put("k", b"late")
    net.settle()
    assert seen == [] and live == [("wsn/alive/a", True), ("wsn/alive/a", False)]
    net.close()


def test_queries_reach_every_matching_queryable_and_may_block():
    net = MemoryNetwork()
    a, b, c = net.bus(), net.bus(), net.bus()
    release = threading.Event()

    def slow(key, params):
        release.wait(1.0)
        return (b"slow:" + params.encode(), False)

    a.queryable("wsn/state/a", lambda key, params: (b"a", True))
    b.queryable("wsn/state/b", slow)
    threading.Timer(0.05, release.set).start()
    replies = c.get("wsn/state/*?x=1", timeout_s=2.0)
    assert sorted(replies) == [("wsn/state/a", b"a"), ("wsn/state/b", b"slow:x=1")]
    assert c.get("wsn/nothing", timeout_s=0.5) == []
    net.close()


def test_undeclared_token_and_subscription():
    net = MemoryNetwork()
    a, b = net.bus(), net.bus()
    seen, live = [], []
    sub = b.subscribe("k", lambda k, p: seen.append(p))
    tok = a.token("t/1")
    b.liveliness_subscribe("t/*", lambda k, alive: live.append(alive), history=False)
    tok.undeclare()
    sub.undeclare()
    a.put("k", b"x")
    net.settle()
    assert seen == [] and live == [False]
    net.close()
