"""The secured deployment against real Zenoh on 127.0.0.1 over TLS: the issue's attacks.

One ``secure init`` deployment (2 nodes, robots r1 and r2, an operator) and one CCD router per
module, opened exactly as ``ccd-server run --secure`` opens it (``identity_overlays``). Every
other session is opened as the CLIs open theirs. The attacks come in two kinds:

- by a client **without a valid identity** (plain TCP, TLS without a certificate, another
  deployment's certificate, the right certificate with a wrong password): it cannot even link,
  so none of its messages reaches the CCD;
- by a **valid but wrong identity**: it links, and the CCD's access control drops what it may
  not send before it reaches the CCD or the robot, while legitimate traffic passes.

Every "never arrives" check is paired with a message that does arrive on the same subscriber,
sent after the refused one, so a check cannot pass because nothing was listening.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from conftest import free_port, wait_for_sync
from wsn_common.config import NetworkConfig, load_config
from wsn_common.errors import TransportError
from wsn_common.io.cli import identity_overlays
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import Keys

pytest.importorskip("cryptography")
from ccd_server.tools.secure_init import secure_init  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
K = Keys("wsn")
NET = NetworkConfig(lease_s=1.0, secure_connect_timeout_s=1.5)


class Recorder:
    """Samples a session received, by key (thread-safe: Zenoh calls back on its threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.samples.append((key, payload))

    def payloads(self, key: str) -> list[bytes]:
        with self._lock:
            return [p for k, p in self.samples if k == key]


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> Path:
    cfg = load_config(ROOT / "configs" / "paper_dynamic.toml")
    out = tmp_path_factory.mktemp("secure") / "ids"
    secure_init(cfg, out, nodes=2, robots=["r1", "r2"])
    return out


@pytest.fixture(scope="module")
def hub(deployment):
    """The CCD (router, with the rules) listening on a TLS port, recording all under ``wsn/**``."""
    ep = f"tls/127.0.0.1:{free_port()}"
    bus = Bus.open(NET, listen=[ep], connect=[], overlays=identity_overlays(NET, deployment, "ccd"),
                   secure=True)
    rec = Recorder()
    bus.subscribe("wsn/**", rec)
    yield bus, ep, rec
    bus.close()


def client(deployment: Path, ep: str, identity: str, folder: Path | None = None) -> Bus:
    """A session as ``identity`` (as the CLIs open it): a Zenoh client of the CCD."""
    return Bus.open(NET, listen=[], connect=[ep], secure=True,
                    overlays=identity_overlays(NET, folder or deployment, identity))


def refused_then_allowed(rec: Recorder, key: str, refused, allowed, marker_key: str | None = None) -> None:
    """Send ``refused()`` then ``allowed()``; once the allowed message arrived (on
    ``marker_key``, default ``key``), the refused one must not have arrived on ``key``."""
    refused()
    allowed()
    wait_for_sync(lambda: rec.payloads(marker_key or key), timeout_s=5.0)
    time.sleep(0.2)  # anything refused would have come first on the same route
    assert b"attack" not in rec.payloads(key)


# ---- no identity: no link ---------------------------------------------------------------------


def _plain_config(ep: str, mode: str, extra: dict) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    for k, v in extra.items():
        conf.insert_json5(k, json.dumps(v))
    return conf


ATTACKS = [  # the attacks, as one message each
    ("hijack a robot", K.robot_path("r1"), b'{"plan_id": 9007199254740992, "attack": 1}'),
    ("readings on node0's key", K.readings("node0"), b"WSNR attack"),
    ("take node1's sensors", K.sensors("node1"), b'{"node_id": "node1", "sensors": [], "attack": 1}'),
    ("goal on a bad robot key", "wsn/robots/r.odd/goal", b'{"cell": 1, "attack": 1}'),
    ("a fake robot", K.robot_pose("fake"), b'{"x": 1, "y": 1, "attack": 1}'),
    ("divert the readings", K.ccd_tiling, b'{"spec": "9x9", "attack": 1}'),
    ("an anonymous remove", K.world_commands, b'{"op": "remove", "id": "box1", "attack": 1}'),
]


@pytest.mark.parametrize("how,extra_of", [
    ("plain tcp", lambda d: {}),
    ("tls without a certificate", lambda d: {"transport/link/tls/root_ca_certificate": str(d / "ccd" / "ca.pem")}),
])
def test_a_client_without_identity_cannot_link_and_no_attack_reaches_the_ccd(deployment, hub, how, extra_of):
    bus, ep, rec = hub
    target = ep.replace("tls/", "tcp/") if how == "plain tcp" else ep
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(_plain_config(target, "client", extra_of(deployment)))
    # a peer does not give up: it retries in the background, and its puts go nowhere
    peer = zenoh.open(_plain_config(target, "peer", extra_of(deployment)))
    try:
        time.sleep(0.5)
        for _what, key, payload in ATTACKS:
            peer.put(key, payload)
        time.sleep(0.5)
    finally:
        peer.close()
    assert not any(b"attack" in p for _k, p in rec.samples)


def test_another_deployments_identity_and_a_wrong_password_are_refused(deployment, hub, tmp_path):
    _bus, ep, rec = hub
    other = tmp_path / "other"
    secure_init(load_config(ROOT / "configs" / "paper_dynamic.toml"), other, nodes=2, robots=["r1"])
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="Unable to connect"):
        client(deployment, ep, "node0", folder=other)  # a valid certificate of another CA
    assert time.monotonic() - t0 < NET.secure_connect_timeout_s + 2.0
    overlays = identity_overlays(NET, deployment, "node0")
    overlays.append(("wrong password", {"transport": {"auth": {"usrpwd": {"password": "guess"}}}}))
    with pytest.raises(TransportError, match="Unable to connect"):
        Bus.open(NET, listen=[], connect=[ep], overlays=overlays, secure=True)
    assert not rec.payloads(K.readings("node0"))


# ---- a valid but wrong identity: refused by the ACL ---------------------------------------


def test_a_node_may_publish_only_its_own_keys(deployment, hub):
    _bus, ep, rec = hub
    with client(deployment, ep, "node0") as node0:
        time.sleep(0.2)
        refused_then_allowed(rec, K.readings("node1"), lambda: node0.put(K.readings("node1"), b"attack", json_payload=False),
                             lambda: node0.put(K.readings("node0"), b"ok", json_payload=False), K.readings("node0"))
        for key in (K.sensors("node1"), K.tile_readings("r0c0", "node1"), K.ccd_tiling, K.robot_path("r1"),
                    K.ccd_map_updates, K.tile_sums("r0c0"), K.world_commands, K.robot_pose("r1")):
            node0.put(key, b"attack")
        node0.put(K.world_events("node0"), b"ok-event")
        wait_for_sync(lambda: rec.payloads(K.world_events("node0")), timeout_s=5.0)
        time.sleep(0.2)
    assert not [k for k, p in rec.samples if p == b"attack"]


def test_a_node_cannot_take_another_nodes_token_or_announcement_queryable(deployment, hub):
    bus, ep, _rec = hub
    seen: list[tuple[str, bool]] = []
    bus.liveliness_subscribe(K.nodes_all, lambda key, alive: seen.append((key, alive)))
    with client(deployment, ep, "node0") as node0:
        node0.queryable(K.sensors("node1"), lambda key, params: (b'{"attack": 1}', True))
        node0.queryable(K.sensors("node0"), lambda key, params: (b'{"node_id": "node0"}', True))
        node0.token(K.node_token("evil"))
        node0.token(K.node_token("node1"))
        node0.token(K.node_token("node0"))
        wait_for_sync(lambda: (K.node_token("node0"), True) in seen, timeout_s=5.0)
        replies = bus.get(K.sensors_all, timeout_s=1.0)
    assert [k for k, _p in replies] == [K.sensors("node0")]
    assert {k for k, _alive in seen} == {K.node_token("node0")}


def test_robots_publish_only_their_own_pose_and_goal_and_never_a_path(deployment, hub):
    bus, ep, rec = hub
    with client(deployment, ep, "robot-r1") as r1, client(deployment, ep, "robot-r2") as r2:
        got_r1 = Recorder()
        r1.subscribe(K.robot_path("r1"), got_r1)
        time.sleep(0.3)
        # r2 forging r1's plan never reaches r1, and r1 cannot write its own path into the CCD
        # (a session does see its own puts: r1 could only fool itself); the CCD's plan arrives
        r2.put(K.robot_path("r1"), b"attack")
        r1.put(K.robot_path("r1"), b"self")
        bus.put(K.robot_path("r1"), b'{"plan": "from the ccd"}', command=True)
        wait_for_sync(lambda: got_r1.payloads(K.robot_path("r1")), timeout_s=5.0)
        time.sleep(0.2)
        assert b"attack" not in got_r1.payloads(K.robot_path("r1"))
        assert b'{"plan": "from the ccd"}' in got_r1.payloads(K.robot_path("r1"))
        assert b"self" not in rec.payloads(K.robot_path("r1"))
        refused_then_allowed(rec, K.robot_pose("r1"), lambda: r2.put(K.robot_pose("r1"), b"attack"),
                             lambda: r1.put(K.robot_pose("r1"), b"ok"))
        refused_then_allowed(rec, K.robot_goal("r1"), lambda: r2.put(K.robot_goal("r1"), b"attack"),
                             lambda: r1.put(K.robot_goal("r1"), b"ok"))
        for key in (K.world_commands, K.ccd_tiling, K.robot_pose("fake"), "wsn/robots/r.odd/goal"):
            r2.put(key, b"attack")
        r2.put(K.robot_pose("r2"), b"ok-r2")
        wait_for_sync(lambda: rec.payloads(K.robot_pose("r2")), timeout_s=5.0)
        time.sleep(0.2)
    assert not [k for k, p in rec.samples if p == b"attack"]


def test_only_the_operator_changes_the_world_and_it_reaches_the_nodes(deployment, hub):
    _bus, ep, _rec = hub
    with client(deployment, ep, "node1") as node1, client(deployment, ep, "robot-r2") as r2, \
            client(deployment, ep, "operator") as op, client(deployment, ep, "node0") as node0:
        at_node = Recorder()
        node1.subscribe(K.world_commands, at_node)
        time.sleep(0.3)
        r2.put(K.world_commands, b"attack")
        node0.put(K.world_commands, b"attack")
        op.put(K.world_commands, b'{"op": "remove", "id": "box1"}', command=True)
        wait_for_sync(lambda: at_node.payloads(K.world_commands), timeout_s=5.0)
        time.sleep(0.2)
        assert at_node.payloads(K.world_commands) == [b'{"op": "remove", "id": "box1"}']


def test_a_tile_worker_is_the_ccd_class_and_gets_only_real_tile_readings(deployment, hub):
    _bus, ep, rec = hub
    worker_overlays = identity_overlays(NET, deployment, "ccd", client_of_ccd=True)
    with Bus.open(NET, listen=[], connect=[ep], overlays=worker_overlays, secure=True) as worker, \
            client(deployment, ep, "node0") as node0:
        got = Recorder()
        worker.subscribe(K.tile_readings_all("r0c0"), got)
        time.sleep(0.3)
        node0.put(K.tile_readings("r0c0", "node1"), b"attack", json_payload=False)
        node0.put(K.tile_readings("r0c0", "node0"), b"ok", json_payload=False)
        worker.put(K.tile_sums("r0c0"), b"sums", json_payload=False)
        wait_for_sync(lambda: got.samples and rec.payloads(K.tile_sums("r0c0")), timeout_s=5.0)
        time.sleep(0.2)
        assert got.samples == [(K.tile_readings("r0c0", "node0"), b"ok")]
