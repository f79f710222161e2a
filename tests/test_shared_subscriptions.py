"""SharedSubscriptions: one subscription underneath per key, each sample to every sharer."""

from __future__ import annotations

import threading

from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.io.shared_subscriptions import SharedSubscriptions
from wsn_common.io.transport import Transport

from conftest import wait_for_sync


class CountingBus:
    """The memory bus, counting the subscriptions made and ended on it."""

    def __init__(self, inner) -> None:
        self.inner, self.live = inner, 0

    def subscribe(self, key, callback):
        handle = self.inner.subscribe(key, callback)
        self.live += 1
        outer = self

        class Counted:
            def undeclare(self) -> None:
                outer.live -= 1
                handle.undeclare()
        return Counted()

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_sharers_get_every_sample_over_one_subscription_until_the_last_one_leaves():
    net = MemoryNetwork()
    try:
        under = CountingBus(net.bus())
        shared = SharedSubscriptions(under)  # type: ignore[arg-type]
        assert isinstance(shared, Transport)
        sender = net.bus()
        got: dict[str, list[bytes]] = {"a": [], "b": [], "other": []}
        lock = threading.Lock()

        def keep(name):
            def cb(key, payload):
                with lock:
                    got[name].append(payload)
            return cb
        ha = shared.subscribe("wsn/robots/*/pose", keep("a"))
        hb = shared.subscribe("wsn/robots/*/pose", keep("b"))
        shared.subscribe("wsn/ccd/fleet", keep("other"))
        assert under.live == 2  # one per key expression, not per subscriber
        sender.put("wsn/robots/r1/pose", b"1")
        wait_for_sync(lambda: len(got["a"]) == 1 and len(got["b"]) == 1, 5.0, what="both sharers")
        ha.undeclare()
        ha.undeclare()  # idempotent
        assert under.live == 2
        sender.put("wsn/robots/r2/pose", b"2")
        wait_for_sync(lambda: len(got["b"]) == 2, 5.0, what="the one left")
        assert got["a"] == [b"1"] and got["other"] == []
        hb.undeclare()
        assert under.live == 1  # the last sharer left: the subscription underneath is gone
        hc = shared.subscribe("wsn/robots/*/pose", keep("a"))  # and a new one declares it again
        assert under.live == 2
        sender.put("wsn/robots/r3/pose", b"3")
        wait_for_sync(lambda: got["a"] == [b"1", b"3"], 5.0, what="a new sharer")
        hc.undeclare()
    finally:
        net.close()
