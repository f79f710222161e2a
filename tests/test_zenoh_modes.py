"""Zenoh's client and router modes next to the project's peers, with real sessions on 127.0.0.1.

What docs/ZENOH_MODES.md claims is measured here: a plain Zenoh client of the CCD's listening
peer ``Bus``, the router of ``wsn_common.io.router`` between clients and peers, and the limits
(peers hear each other only over direct links). The config snippets are read from that page,
so the page shows what was tested. Multicast is off everywhere, every session is closed, and
every "never arrives" check follows a message that did arrive on another subscriber.
"""

from __future__ import annotations

import contextlib
import json
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from conftest import free_endpoint, wait_for_sync
from wsn_common.config import NetworkConfig
from wsn_common.io.router import main as router_main
from wsn_common.io.router import open_router
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import Goal, Keys, PathMsg, Pose

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ZENOH_MODES.md"
K = Keys("wsn")
NET = NetworkConfig(lease_s=1.0)
DOC_ENDPOINT = "tcp/127.0.0.1:7447"  # the snippets' endpoint, replaced by a free one
pytestmark = pytest.mark.timeout(60)


# ---- the page's snippets -----------------------------------------------------------------------


def snippet(name: str) -> str:
    """The fenced block right after ``<!-- tested: NAME -->`` in docs/ZENOH_MODES.md."""
    m = re.search(rf"<!-- tested: {re.escape(name)} -->\n```\w+\n(.*?)```", DOC.read_text(), re.S)
    assert m, f"docs/ZENOH_MODES.md has no tested snippet {name!r}"
    return m.group(1)


def doc_config(name: str, endpoint: str, **inserts: str) -> zenoh.Config:
    """A JSON5 snippet of the page with its endpoint replaced (and ``inserts``: path -> JSON5)."""
    text = snippet(name)
    assert DOC_ENDPOINT in text
    conf = zenoh.Config.from_json5(text.replace(DOC_ENDPOINT, endpoint))
    for path, value in inserts.items():
        conf.insert_json5(path.replace("__", "/"), value)
    return conf


def doc_python_client(endpoint: str) -> zenoh.Session:
    """Run the page's Python client snippet against ``endpoint``; its ``session``."""
    namespace: dict = {}
    exec(snippet("client.py").replace(DOC_ENDPOINT, endpoint), namespace)  # noqa: S102
    return namespace["session"]


# ---- helpers -------------------------------------------------------------------------------------


class Recorder:
    """What a subscriber received, thread-safe (Zenoh calls back on its own threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple] = []

    def __call__(self, *item) -> None:  # a Bus callback: (key, payload) or (key, alive)
        with self._lock:
            self._items.append(item)

    def sample(self, sample: zenoh.Sample) -> None:  # a plain Zenoh subscriber
        self(str(sample.key_expr), sample.payload.to_bytes())

    def token(self, sample: zenoh.Sample) -> None:  # a plain liveliness subscriber
        self(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def items(self) -> list[tuple]:
        with self._lock:
            return list(self._items)

    def last(self, key: str):
        """The latest value received on ``key`` (None: nothing yet)."""
        values = [value for k, value in self.items() if k == key]
        return values[-1] if values else None

    def wait(self, item: tuple, timeout_s: float = 5.0) -> None:
        wait_for_sync(lambda: item in self.items(), timeout_s=timeout_s, interval_s=0.01, what=repr(item))


@pytest.fixture
def stack():
    """Closes everything a test opened, last first, even when it fails."""
    with contextlib.ExitStack() as st:
        yield st


def opened(stack: contextlib.ExitStack, session_or_bus):
    stack.callback(session_or_bus.close)
    return session_or_bus


def client(stack, endpoint: str) -> zenoh.Session:
    """A stranger's client session, from the page's JSON5 snippet."""
    return opened(stack, zenoh.open(doc_config("client.json5", endpoint)))


def put_when_matched(pub, payload: bytes) -> None:
    """Put once a subscriber is known to the publisher (no sleeping on the routes)."""
    wait_for_sync(lambda: pub.matching_status.matching, timeout_s=5.0, interval_s=0.01, what="a matching subscriber")
    pub.put(payload)


def put_until_heard(pub, payload: bytes, *recorders: Recorder, timeout_s: float = 5.0) -> None:
    """Put again until every recorder has the sample (several subscribers: matching says only
    that one of them is known)."""
    item = (str(pub.key_expr), payload)

    def heard() -> bool:
        if all(item in r.items() for r in recorders):
            return True
        pub.put(payload)
        return False

    wait_for_sync(heard, timeout_s=timeout_s, interval_s=0.05, what=f"{item} at every subscriber")


def linked_as(session: zenoh.Session, other: zenoh.Session) -> str | None:
    """How ``session`` sees ``other`` on its direct links (client, peer, router), None: no link."""
    kinds = [str(t.whatami) for t in session.info.transports() if str(t.zid) == str(other.zid())]
    return kinds[0] if kinds else None


def replies(session: zenoh.Session, selector: str) -> list[tuple[str, bytes, str]]:
    return [(str(r.ok.key_expr), r.ok.payload.to_bytes(), str(r.ok.encoding))
            for r in session.get(selector, timeout=2.0) if r.ok is not None]


def plan_msg(plan_id: int = 1) -> bytes:
    return PathMsg(plan_id=plan_id, map_version=1, waypoints=[(1.0, 1.0), (1.2, 1.0)], cost=0.2,
                   reason="new_goal", stamp=time.time()).to_bytes()


# ---- a client of the CCD (a listening peer) ------------------------------------------------------


def test_a_plain_client_of_the_ccd_peer_exchanges_samples_queries_and_tokens(stack, endpoint):
    ccd = opened(stack, Bus.open(NET, listen=[endpoint], connect=[]))  # the CCD: a peer that listens
    ccd_token = ccd.token(K.ccd_alive("e1"))  # before the client exists: history must replay it
    ccd.queryable(K.ccd_status, lambda key, params: (b'{"up": true}', True))
    poses, alive = Recorder(), Recorder()
    ccd.subscribe(K.robot_pose_all, poses)
    ccd.liveliness_subscribe(K.robot_alive_all, alive)

    robot = client(stack, endpoint)
    assert linked_as(ccd.session, robot) == "client"
    assert [str(z) for z in robot.info.peers_zid()] == [str(ccd.session.zid())]

    ccd_alive = Recorder()
    robot.liveliness().declare_subscriber(K.ccd_alive_all, ccd_alive.token, history=True)
    ccd_alive.wait((K.ccd_alive("e1"), True))
    robot_token = robot.liveliness().declare_token(K.robot_alive("r1"))
    alive.wait((K.robot_alive("r1"), True))
    robot.liveliness().declare_token(K.robot_alive("dropped"))  # not kept: undeclared at once
    alive.wait((K.robot_alive("dropped"), False))
    assert alive.last(K.robot_alive("r1")) is True

    pose = Pose(x=1.0, y=2.0, stamp=time.time()).to_bytes()
    put_when_matched(robot.declare_publisher(K.robot_pose("r1")), pose)
    poses.wait((K.robot_pose("r1"), pose))
    paths = Recorder()
    robot.declare_subscriber(K.robot_path("r1"), paths.sample)
    plan = plan_msg()
    put_when_matched(ccd.publisher(K.robot_path("r1"), command=True, json_payload=True), plan)
    paths.wait((K.robot_path("r1"), plan))

    assert replies(robot, K.ccd_status) == [(K.ccd_status, b'{"up": true}', "application/json")]
    announcement = b'{"node_id": "n1", "sensors": [], "stamp": 0.0}'
    robot.declare_queryable(K.sensors("n1"), lambda q: q.reply(K.sensors("n1"), announcement))
    assert wait_for_sync(lambda: ccd.get(K.sensors_all, timeout_s=1.0), timeout_s=5.0) == [
        (K.sensors("n1"), announcement)]

    ccd_token.undeclare()
    ccd_alive.wait((K.ccd_alive("e1"), False))
    robot_token.undeclare()
    alive.wait((K.robot_alive("r1"), False))


@pytest.mark.parametrize("gossip", [True, False], ids=["gossip", "no-gossip"])
def test_the_ccd_relays_between_its_client_and_a_node_peer_linked_to_it(stack, endpoint, gossip):
    net = NET.model_copy(update={"gossip_scouting": gossip})
    ccd = opened(stack, Bus.open(net, listen=[endpoint], connect=[]))
    node = opened(stack, Bus.open(net, connect=[endpoint]))  # a node as the project opens it
    node.token(K.node_token("n1"))
    node.queryable(K.world_state("n1"), lambda key, params: (b'{"n": 1}', True))
    node_poses = Recorder()
    node.subscribe(K.robot_pose_all, node_poses)

    robot = client(stack, endpoint)
    tokens, readings = Recorder(), Recorder()
    robot.liveliness().declare_subscriber(K.nodes_all, tokens.token, history=True)
    tokens.wait((K.node_token("n1"), True))
    robot.declare_subscriber(K.readings_all, readings.sample)
    put_when_matched(node.publisher(K.readings("n1")), b"WSNR-ish")
    readings.wait((K.readings("n1"), b"WSNR-ish"))
    other, other_poses = client(stack, endpoint), Recorder()  # another robot, also a client
    other.declare_subscriber(K.robot_pose_all, other_poses.sample)
    pose = Pose(x=0.5, y=0.5, stamp=time.time()).to_bytes()
    put_until_heard(robot.declare_publisher(K.robot_pose("r1")), pose, node_poses, other_poses)
    assert replies(robot, K.world_state_all) == [(K.world_state("n1"), b'{"n": 1}', "application/json")]
    # all of it through the CCD: the client has one link, and it is not to the node
    assert linked_as(node.session, robot) is None and linked_as(ccd.session, robot) == "client"


def test_the_documented_python_client_talks_to_the_ccd(stack, endpoint):
    ccd = opened(stack, Bus.open(NET, listen=[endpoint], connect=[]))
    got = Recorder()
    ccd.subscribe(K.robot_goal_all, got)
    robot = opened(stack, doc_python_client(endpoint))
    goal = Goal(cell=400).to_bytes()
    put_when_matched(robot.declare_publisher(K.robot_goal("r1")), goal)
    got.wait((K.robot_goal("r1"), goal))


def test_a_client_opened_before_the_ccd_fails_at_once_unless_it_waits(stack):
    ep = free_endpoint()
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        doc_python_client(ep)
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(zenoh.ZError, match="Timeout"):
        zenoh.open(doc_config("client.json5", ep, connect__timeout_ms="{router: -1, peer: -1, client: 300}"))

    result: dict = {}

    def open_waiting() -> None:
        t = time.monotonic()
        result["session"] = zenoh.open(doc_config("client.json5", ep))  # the snippet waits up to 10 s
        result["waited_s"] = time.monotonic() - t

    opener = threading.Thread(target=open_waiting)
    opener.start()
    time.sleep(0.5)
    ccd = opened(stack, Bus.open(NET, listen=[ep], connect=[]))
    opener.join(timeout=10.0)
    assert "session" in result, "the client did not open once the CCD was up"
    robot = opened(stack, result["session"])
    assert result["waited_s"] >= 0.4
    assert linked_as(ccd.session, robot) == "client"


def test_a_client_reconnects_to_a_restarted_ccd(stack, endpoint):
    seen, tokens = Recorder(), Recorder()
    with Bus.open(NET, listen=[endpoint], connect=[]) as ccd:
        ccd.token(K.ccd_alive("first"))
        robot = client(stack, endpoint)
        robot.liveliness().declare_subscriber(K.ccd_alive_all, tokens.token, history=True)
        robot.declare_subscriber(K.robot_path("r1"), seen.sample)
        tokens.wait((K.ccd_alive("first"), True))
    tokens.wait((K.ccd_alive("first"), False))
    with Bus.open(NET, listen=[endpoint], connect=[]) as ccd:
        ccd.token(K.ccd_alive("second"))
        tokens.wait((K.ccd_alive("second"), True), timeout_s=10.0)
        plan = plan_msg(2)
        put_when_matched(ccd.publisher(K.robot_path("r1"), command=True, json_payload=True), plan)
        seen.wait((K.robot_path("r1"), plan))


CHILD = """
import sys, time, zenoh
conf = zenoh.Config.from_json5(open(sys.argv[1]).read())
with zenoh.open(conf) as session:
    token = session.liveliness().declare_token(sys.argv[2])
    print("up", flush=True)
    time.sleep(30)
"""


def test_the_ccd_sees_a_hung_client_dead_after_the_snippets_lease(stack, endpoint, tmp_path):
    conf = tmp_path / "client.json5"
    conf.write_text(snippet("client.json5").replace(DOC_ENDPOINT, endpoint))
    ccd = opened(stack, Bus.open(NET.model_copy(update={"lease_s": 10.0}), listen=[endpoint], connect=[]))
    alive = Recorder()
    ccd.liveliness_subscribe(K.robot_alive_all, alive)
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(conf), K.robot_alive("hung")],
                            stdout=subprocess.PIPE, text=True)
    stack.callback(proc.stdout.close)
    stack.callback(proc.wait, timeout=10)
    stack.callback(proc.kill)
    alive.wait((K.robot_alive("hung"), True), timeout_s=15.0)
    proc.send_signal(signal.SIGSTOP)
    t0 = time.monotonic()
    alive.wait((K.robot_alive("hung"), False), timeout_s=5.0)
    # the client's 1 s lease, not the CCD's 10 s (and not a closed socket: it is still open)
    assert 0.5 <= time.monotonic() - t0 <= 3.0


def test_the_example_robot_follows_a_plan_as_a_client(stack, endpoint, tmp_path):
    conf = tmp_path / "client.json5"
    conf.write_text(snippet("client.json5"))  # --connect gives the endpoint
    ccd = opened(stack, Bus.open(NET, listen=[endpoint], connect=[]))
    goals, poses = Recorder(), Recorder()
    ccd.subscribe(K.robot_goal("r1"), goals)
    ccd.subscribe(K.robot_pose("r1"), poses)
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "minimal_robot.py"), "--zenoh-config", str(conf),
         "--connect", endpoint, "--robot-id", "r1", "--start", "1.0,1.0", "--goal", "1.2,1.0",
         "--speed", "1.0", "--duration", "10"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_sync(goals.items, timeout_s=15.0, what="the example's goal")
        assert Goal.from_bytes(goals.items()[0][1]) == Goal(x=1.2, y=1.0)
        path = ccd.publisher(K.robot_path("r1"), command=True, json_payload=True)
        deadline = time.monotonic() + 15.0
        while proc.poll() is None and time.monotonic() < deadline:
            path.put(plan_msg(5))  # repeated, as the CCD keeps a plan alive
            time.sleep(0.1)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["arrived"] is True
    assert all(Pose.from_bytes(payload) for _key, payload in poses.items()) and poses.items()


# ---- through a router --------------------------------------------------------------------------


def test_the_router_relays_samples_queries_and_tokens_between_clients_and_a_peer(stack):
    router, [ep] = open_router(NET, ["tcp/127.0.0.1:0"])
    opened(stack, router)
    ccd = opened(stack, Bus.open(NET, connect=[ep]))  # as `ccd-server run --connect ROUTER`
    ccd_token = ccd.token(K.ccd_alive("e1"))
    ccd.queryable(K.ccd_status, lambda key, params: (b'{"up": true}', True))
    goals, alive = Recorder(), Recorder()
    ccd.subscribe(K.robot_goal_all, goals)
    ccd.liveliness_subscribe(K.robot_alive_all, alive)
    r1, r2 = client(stack, ep), client(stack, ep)
    assert [linked_as(router.session, s) for s in (r1, r2, ccd.session)] == ["client", "client", "peer"]

    seen_by = {name: Recorder() for name in ("r1", "r2")}
    for name, s in (("r1", r1), ("r2", r2)):
        s.liveliness().declare_subscriber("wsn/**", seen_by[name].token, history=True)
        seen_by[name].wait((K.ccd_alive("e1"), True))
    r1_token = r1.liveliness().declare_token(K.robot_alive("r1"))  # goes with its session
    alive.wait((K.robot_alive("r1"), True))
    seen_by["r2"].wait((K.robot_alive("r1"), True))

    goal = Goal(cell=400).to_bytes()  # client -> router -> peer
    put_when_matched(r1.declare_publisher(K.robot_goal("r1")), goal)
    goals.wait((K.robot_goal("r1"), goal))
    assert Goal.from_bytes(goals.items()[0][1]).cell == 400
    r2_poses = Recorder()  # client -> router -> client
    r2.declare_subscriber(K.robot_pose_all, r2_poses.sample)
    pose = Pose(x=3.0, y=1.0, stamp=time.time()).to_bytes()
    put_when_matched(r1.declare_publisher(K.robot_pose("r1")), pose)
    r2_poses.wait((K.robot_pose("r1"), pose))
    r1_paths = Recorder()  # peer -> router -> client
    r1.declare_subscriber(K.robot_path("r1"), r1_paths.sample)
    plan = plan_msg()
    put_when_matched(ccd.publisher(K.robot_path("r1"), command=True, json_payload=True), plan)
    r1_paths.wait((K.robot_path("r1"), plan))

    assert replies(r2, K.ccd_status) == [(K.ccd_status, b'{"up": true}', "application/json")]
    r2.declare_queryable(K.sensors("n2"), lambda q: q.reply(K.sensors("n2"), b"{}"))
    assert wait_for_sync(lambda: ccd.get(K.sensors_all, timeout_s=1.0), timeout_s=5.0) == [(K.sensors("n2"), b"{}")]
    assert alive.last(K.robot_alive("r1")) is True and seen_by["r2"].last(K.robot_alive("r1")) is True
    r1.close()  # a client goes: the peer and the other client see its token go
    del r1_token
    alive.wait((K.robot_alive("r1"), False))
    seen_by["r2"].wait((K.robot_alive("r1"), False))
    ccd_token.undeclare()
    seen_by["r2"].wait((K.ccd_alive("e1"), False))


@pytest.mark.parametrize("hub_mode, peers_listen, direct", [
    ("router", True, True),    # the project's defaults: the peers link directly, by gossip
    ("router", False, False),  # unreachable peers: the router does not relay between them
    ("peer", False, False),    # nor does a peer (the CCD)
])
def test_two_peers_behind_a_hub_hear_each_other_only_over_a_direct_link(stack, hub_mode, peers_listen, direct):
    hub_ep = free_endpoint()
    hub = opened(stack, Bus.open(NET, listen=[hub_ep], connect=[], mode=hub_mode))
    unreachable = {} if peers_listen else {"listen__endpoints": "[]"}
    a, b = (opened(stack, zenoh.open(doc_config("peer.json5", hub_ep, **unreachable))) for _ in range(2))
    watcher = client(stack, hub_ep)
    at_b, at_hub, at_watcher = Recorder(), Recorder(), Recorder()
    b.declare_subscriber("wsn/**", at_b.sample)
    hub.subscribe("wsn/**", at_hub)
    watcher.declare_subscriber("wsn/**", at_watcher.sample)
    pub = a.declare_publisher(K.robot_pose("a"))
    # whether a and b have linked is settled by gossip shortly after they open
    if direct:
        wait_for_sync(lambda: linked_as(a, b) == "peer", timeout_s=5.0, what="a direct a-b link")
        put_when_matched(pub, b"1")
        at_b.wait((K.robot_pose("a"), b"1"))
    else:  # the hub and the watcher both subscribe: matching says only that one is known
        put_until_heard(pub, b"1", at_hub, at_watcher)
        time.sleep(0.5)
        assert at_b.items() == [] and linked_as(a, b) is None
    at_hub.wait((K.robot_pose("a"), b"1"))


@pytest.mark.parametrize("mode", ["router", "peer"])
def test_routers_route_over_several_hops_and_peers_do_not(stack, mode):
    """Three hubs in a chain, a client at each end; gossip off, so nobody links around them."""
    net = NET.model_copy(update={"gossip_scouting": False})
    eps = [free_endpoint() for _ in range(3)]
    hubs = []
    for i, ep in enumerate(eps):
        prev = [eps[i - 1]] if i else []
        if mode == "router":
            hubs.append(opened(stack, open_router(net, [ep], prev)[0]))
        else:
            hubs.append(opened(stack, Bus.open(net, listen=[ep], connect=prev, mode="peer")))
    first, last = client(stack, eps[0]), client(stack, eps[2])
    at_middle, at_last, tokens = Recorder(), Recorder(), Recorder()
    hubs[1].subscribe("wsn/**", at_middle)
    last.declare_subscriber("wsn/**", at_last.sample)
    first.declare_queryable(K.ccd_status, lambda q: q.reply(K.ccd_status, b"{}"))
    first_token = first.liveliness().declare_token(K.robot_alive("first"))  # noqa: F841 (kept)
    pub = first.declare_publisher(K.robot_pose("first"))
    if mode == "router":
        put_when_matched(pub, b"1")
        at_last.wait((K.robot_pose("first"), b"1"))
        last.liveliness().declare_subscriber(K.robot_alive_all, tokens.token, history=True)
        tokens.wait((K.robot_alive("first"), True))
        assert replies(last, K.ccd_status) == [(K.ccd_status, b"{}", "zenoh/bytes")]
    else:
        put_when_matched(pub, b"1")
        at_middle.wait((K.robot_pose("first"), b"1"))
        time.sleep(0.5)
        assert at_last.items() == [] and replies(last, K.ccd_status) == []


def test_the_documented_router_config_routes_between_two_clients(stack):
    ep = free_endpoint()
    opened(stack, zenoh.open(doc_config("router.json5", ep)))
    r1, r2 = client(stack, ep), client(stack, ep)
    got = Recorder()
    r2.declare_subscriber(K.robot_goal_all, got.sample)
    goal = Goal(x=1.0, y=2.0).to_bytes()
    put_when_matched(r1.declare_publisher(K.robot_goal("r1")), goal)
    got.wait((K.robot_goal("r1"), goal))


# ---- the router command ----------------------------------------------------------------------


def test_the_router_command_prints_where_it_listens_routes_and_stops_on_sigterm(stack):
    proc = subprocess.Popen([sys.executable, "-m", "wsn_common.io.router", "--listen", "tcp/127.0.0.1:0"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _w, _x = select.select([proc.stdout], [], [], 20.0)
        line = proc.stdout.readline().strip() if ready else ""
        m = re.fullmatch(r"router listening on (tcp/127\.0\.0\.1:(\d+))", line)
        assert m and int(m.group(2)) > 0, (line, proc.stderr.read() if proc.poll() is not None else "")
        with zenoh.open(doc_config("client.json5", m.group(1))) as r1, \
                zenoh.open(doc_config("client.json5", m.group(1))) as r2:
            got = Recorder()
            r2.declare_subscriber(K.robot_goal_all, got.sample)
            goal = Goal(cell=7).to_bytes()
            put_when_matched(r1.declare_publisher(K.robot_goal("r1")), goal)
            got.wait((K.robot_goal("r1"), goal))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_a_bad_endpoint_is_one_error_line_from_the_router_process():
    proc = subprocess.run([sys.executable, "-m", "wsn_common.io.router", "--listen", "tcp/127.0.0.1"],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == [
        "error: --listen 'tcp/127.0.0.1': the address must be HOST:PORT, e.g. tcp/127.0.0.1:7447"]


@pytest.fixture
def busy_endpoint():
    """A loopback endpoint whose port a plain socket holds."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def test_the_router_refuses_a_busy_port_and_a_bad_zenoh_config_in_one_line(capsys, busy_endpoint, tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{transport: {no_such_key: 1}}")
    bad_listen = tmp_path / "bad_listen.json5"
    bad_listen.write_text('{"listen": {"endpoints": ["tcp/127.0.0.1"]}}')  # used when --listen is not given
    cases = [
        (["--listen", "udp/127.0.0.1:99999"], "error: --listen 'udp/127.0.0.1:99999': port 99999 is not in 0..65535"),
        (["--connect", "tcp/127.0.0.1:0"], "error: --connect 'tcp/127.0.0.1:0': port 0 (any free port) only makes "
                                           "sense for --listen"),
        (["--listen", busy_endpoint], f"error: cannot listen on {busy_endpoint}: the address is already in use"),
        (["--listen", "tcp/127.0.0.1:0", "--zenoh-config", str(bad)],
         f"error: --zenoh-config {bad}: bad value for Zenoh config key 'transport': "),
        (["--zenoh-config", str(bad_listen)], "error: --zenoh-config listen 'tcp/127.0.0.1': the address must be "
                                              "HOST:PORT"),
    ]
    for argv, expected in cases:
        with pytest.raises(SystemExit) as exc:
            router_main([*argv, "--log-level", "ERROR"])
        out, err = capsys.readouterr()
        assert exc.value.code == 2 and out == "", argv
        assert len(err.splitlines()) == 1 and err.startswith(expected), (argv, err)
