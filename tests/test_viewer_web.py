"""The web view without a browser: raster patches and operator checks as plain data, then the
HTTP server over an in-memory network (pages, event stream, actions, refusals, a 2000 x 2000
raster). ``SyntheticDeployment`` is shared with the browser test (test_viewer_web_browser.py)."""

from __future__ import annotations

import io
import json
import math
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from ccd_server.viewer.state import GridInfo, ViewerState
from ccd_server.viewer.web import WebViewer
from ccd_server.viewer.web_actions import (
    ActionRefused,
    goal_action,
    obstacle_action,
    parse_body,
)
from ccd_server.viewer.web_raster import (
    RasterDiff,
    ShrunkLayer,
    changed_patches,
    display_factor,
    shrink_u8,
)
from wsn_common.config import ViewerConfig
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (
    Goal,
    Keys,
    MapUpdate,
    Pose,
    SensorAnnouncement,
    SensorInfo,
    WorldCommand,
    WorldEvent,
    WorldState,
)

OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback, never a proxy


# --------------------------------------------------------------------------------------------
# a synthetic deployment on a MemoryNetwork: a map, a robot, a node with a world, a feeder
# --------------------------------------------------------------------------------------------


def map_npz(S: np.ndarray, *, resolution_m: float, version: int) -> bytes:
    """A ``ccd/map`` reply as the CCD writes it (docs/PROTOCOL.md §6), from a safe layer."""
    buf = io.BytesIO()
    U = 1.0 - S
    np.savez_compressed(buf, S=S, U=U, E=S * 0.9, O=U * 0.9, A=np.zeros_like(S), I=np.full_like(S, 0.1),
                        truth=(S < 0.5).astype(np.uint8), resolution_m=np.float64(resolution_m),
                        map_version=np.int64(version), robot_radius_m=np.float64(0.1),
                        safe_threshold=np.float64(0.5))
    return buf.getvalue()


class SyntheticDeployment:
    """What a viewer sees of a running system, played on a ``MemoryNetwork``.

    ``feed`` is the view loop: every sample on the prefix goes into the ``ViewerState`` and the
    changed names into ``WebViewer.push``; a world event makes it query the nodes' world state
    (as the real ``ccd-server view`` does). ``node`` is a simulated sensor node: it answers
    ``world/state`` and applies ``WorldCommand``s, announcing each with a ``WorldEvent``.
    """

    def __init__(self, *, rows: int = 200, cols: int = 200, resolution_m: float = 0.025,
                 can_operate: bool = True, config: ViewerConfig | None = None) -> None:
        self.net = MemoryNetwork()
        self.keys = Keys("wsn")
        self.rows, self.cols, self.res = rows, cols, resolution_m
        self.state = ViewerState(prefix="wsn")
        self.view_bus = self.net.bus()
        self.ccd = self.net.bus()
        self.node = self.net.bus()
        self.world: dict[str, dict] = {}
        self.commands: list[WorldCommand] = []
        self.goals: list[tuple[str, Goal]] = []
        self._lock = threading.Lock()
        self.viewer = WebViewer(self.state, self.view_bus, self.keys, "127.0.0.1", 0,
                                can_operate=can_operate, config=config)
        self.node.queryable(self.keys.world_state("node0"), self._world_state)
        self.node.subscribe(self.keys.world_commands, self._on_command)
        self.ccd.subscribe(self.keys.robot_goal_all, self._on_goal)
        self.view_bus.subscribe("wsn/**", self._feed)
        # the map: unsafe (S = 0) in a band on the left, safe elsewhere
        self.S = np.ones((rows, cols), np.float32)
        self.S[:, : cols // 4] = 0.0
        self.version = 1
        self.viewer.start()
        self._deliver(self.keys.ccd_map, map_npz(self.S, resolution_m=resolution_m, version=1))
        self._stop = threading.Event()  # the view loop also pushes when nothing arrived
        self._ticker = threading.Thread(target=self._tick, daemon=True)
        self._ticker.start()

    # ---- the view loop --------------------------------------------------------------------
    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            changed = self.state.on_message(key, payload, time.time())
            self.viewer.push(changed)

    def _tick(self) -> None:
        while not self._stop.wait(0.05):
            with self._lock:
                self.viewer.push(set())

    def _feed(self, key: str, payload: bytes) -> None:
        self._deliver(key, payload)
        if "/world/events/" in key:
            for k, p in self.view_bus.get(self.keys.world_state_all, timeout_s=2.0):
                self._deliver(k, p)

    # ---- the simulated node and CCD -------------------------------------------------------
    def _world_state(self, key: str, params: str):
        obstacles = [{"id": i, "shape": s} for i, s in sorted(self.world.items())]
        return WorldState(node_id="node0", scenario_t=1.0, obstacles=obstacles).to_bytes(), True

    def _on_command(self, key: str, payload: bytes) -> None:
        cmd = WorldCommand.from_bytes(payload)
        self.commands.append(cmd)
        if cmd.op == "add" and cmd.shape is not None:
            self.world[cmd.id] = cmd.shape.model_dump(mode="json")
        else:
            self.world.pop(cmd.id, None)
        ev = WorldEvent(node_id="node0", obstacle_id=cmd.id, op="added" if cmd.op == "add" else "removed",
                        scenario_t=1.0, stamp=time.time())
        self.node.put(self.keys.world_events("node0"), ev.to_bytes())

    def _on_goal(self, key: str, payload: bytes) -> None:
        self.goals.append((self.keys.robot_of(key), Goal.from_bytes(payload)))

    # ---- what a test plays ----------------------------------------------------------------
    def pose(self, robot: str, x: float, y: float, theta: float = 0.0) -> None:
        self.ccd.put(self.keys.robot_pose(robot), Pose(x=x, y=y, theta=theta, stamp=time.time()).to_bytes())

    def sensors(self, node: str, points: list[tuple[float, float]]) -> None:
        ann = SensorAnnouncement(node_id=node, stamp=time.time(), sensors=[
            SensorInfo(id=i, x_m=x, y_m=y, heading_rad=0.0, aperture_deg=60.0, max_range_m=0.3)
            for i, (x, y) in enumerate(points)])
        self.node.put(self.keys.sensors(node), ann.to_bytes())

    def set_safe(self, rect: tuple[int, int, int, int], value: float) -> None:
        """The CCD's map changes in ``rect``: one ``MapUpdate`` with just that block."""
        r0, r1, c0, c1 = rect
        self.S[r0:r1, c0:c1] = value
        levels = np.rint(self.S[r0:r1, c0:c1] * 255).astype(np.uint8)
        upd = MapUpdate.of_patches(map_version=self.version + 1, base_version=self.version,
                                   shape=(self.rows, self.cols), resolution_m=self.res,
                                   patches=[([r0, r1, c0, c1], levels)], stamp=time.time())
        self.version += 1
        self.ccd.put(self.keys.ccd_map_updates, upd.to_bytes())

    def add_box(self, oid: str, lo: tuple[float, float], hi: tuple[float, float]) -> None:
        """An operator elsewhere adds an obstacle over the bus (``sensor-nodes world add``)."""
        cmd = {"op": "add", "id": oid, "shape": {"type": "rect", "min": list(lo), "max": list(hi)}}
        self.ccd.put(self.keys.world_commands, json.dumps(cmd).encode())

    def settle(self) -> None:
        self.net.settle()

    def close(self) -> None:
        self._stop.set()
        self._ticker.join(5)
        self.viewer.stop()
        for b in (self.view_bus, self.ccd, self.node):
            b.close()
        self.net.close()


@pytest.fixture
def deployment():
    d = SyntheticDeployment()
    yield d
    d.close()


def http(method: str, url: str, body: bytes | None = None, ctype: str = "application/json"):
    """``(status, parsed JSON or text)`` of one request; HTTP errors are answers, not raises."""
    req = urllib.request.Request(url, data=body, method=method,
                                 headers={"Content-Type": ctype} if body is not None else {})
    try:
        with OPENER.open(req, timeout=10) as resp:
            status, raw, rtype = resp.status, resp.read(), resp.headers.get("Content-Type", "")
    except urllib.error.HTTPError as err:
        status, raw, rtype = err.code, err.read(), err.headers.get("Content-Type", "")
    return status, (json.loads(raw) if rtype.startswith("application/json") else raw.decode())


def read_events(url: str, until, timeout_s: float = 10.0) -> list[tuple[str, dict]]:
    """Server-sent events from ``url`` until ``until(events)`` holds."""
    events: list[tuple[str, dict]] = []
    with OPENER.open(url, timeout=timeout_s) as resp:
        assert resp.headers["Content-Type"] == "text/event-stream"
        name, deadline = None, time.time() + timeout_s
        for raw in resp:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: ") and name:
                events.append((name, json.loads(line[6:])))
                if until(events):
                    return events
            if time.time() > deadline:
                break
    raise AssertionError(f"stream ended before the condition held: {[e[0] for e in events]}")


# --------------------------------------------------------------------------------------------
# pure parts
# --------------------------------------------------------------------------------------------


def test_display_factor_brings_the_longer_side_under_the_limit():
    assert display_factor((200, 200), 800) == 1
    assert display_factor((2000, 2000), 800) == 3
    assert display_factor((2000, 500), 1000) == 2
    with pytest.raises(ValueError):
        display_factor((10, 10), 0)


def test_shrink_averages_blocks_and_partial_edge_blocks():
    a = np.zeros((5, 5), np.float32)
    a[:2, :2] = 1.0  # one full block of ones
    a[4, 4] = 1.0  # the 1x1 corner block
    a[4, 0] = np.nan
    out = shrink_u8(a, 2)
    assert out.shape == (3, 3) and out.dtype == np.uint8
    assert out[0, 0] == 255 and out[2, 2] == 255 and out[1, 1] == 0 and out[2, 0] == 0
    assert shrink_u8(np.array([[0.5]]), 1)[0, 0] == 128


def test_patches_are_one_rectangle_per_changed_band():
    old = np.zeros((64, 64), np.uint8)
    new = old.copy()
    new[2, 3] = 9
    new[60, 50:55] = 7
    patches = changed_patches(old, new, band_rows=16)
    assert [p.rect for p in patches] == [(0, 16, 3, 4), (48, 64, 50, 55)]
    for p in patches:
        r0, r1, c0, c1 = p.rect
        assert np.array_equal(p.levels, new[r0:r1, c0:c1])
    assert changed_patches(new, new, 16) == []
    diff = RasterDiff(16)
    full, first = diff.update(old)
    assert full and first[0].rect == (0, 64, 0, 64)
    assert diff.update(old) == (False, [])
    assert [p.rect for p in diff.update(new)[1]] == [(0, 16, 3, 4), (48, 64, 50, 55)]
    diff.reset()
    assert diff.update(new)[0]


def test_shrunk_layer_equals_a_full_shrink_after_partial_changes():
    rng = np.random.default_rng(3)
    layer = rng.random((101, 97)).astype(np.float32)
    shrunk = ShrunkLayer(3)
    first = shrunk.update(layer)
    kept = first.copy()
    assert shrunk.update(layer) is first  # nothing changed: the same frame
    for _ in range(20):
        r0, c0 = rng.integers(0, 100, 2)
        layer[r0:r0 + rng.integers(1, 9), c0:c0 + rng.integers(1, 9)] = rng.random()
        before = shrunk.frame
        frame = shrunk.update(layer)
        assert np.array_equal(frame, shrink_u8(layer, 3))
        assert frame is not before or np.array_equal(before, frame)
    assert np.array_equal(first, kept)  # a frame a page was given is never changed in place


GRID = GridInfo((200, 200), 0.025)  # 5 m x 5 m


def test_goal_action_checks_every_field():
    keys = Keys("wsn")
    act = goal_action({"robot_id": "r1", "x": 4.0, "y": 1.0}, keys, GRID)
    assert act.key == "wsn/robots/r1/goal" and act.message == Goal(x=4.0, y=1.0)
    for doc, status in [({"robot_id": "r 1", "x": 1, "y": 1}, 400), ({"robot_id": "r1", "x": 6, "y": 1}, 400),
                        ({"robot_id": "r1", "x": True, "y": 1}, 400), ({"robot_id": "r1", "x": 1}, 400),
                        ({"robot_id": "r1", "x": 1, "y": 1, "cell": 3}, 400)]:
        with pytest.raises(ActionRefused) as err:
            goal_action(doc, keys, GRID)
        assert err.value.status == status, doc
    with pytest.raises(ActionRefused) as err:
        goal_action({"robot_id": "r1", "x": 1, "y": 1}, keys, None)
    assert err.value.status == 409 and "no map" in err.value.reason


def test_obstacle_action_makes_a_box_cut_to_the_area():
    keys = Keys("wsn")
    act = obstacle_action({"x": 4.9, "y": 2.0, "size_m": 0.4}, keys, GRID, default_size_m=0.3,
                          max_size_m=2.0, new_id="web1")
    assert act.key == keys.world_commands
    cmd = act.message
    assert isinstance(cmd, WorldCommand) and cmd.id == "web1" and cmd.op == "add"
    assert cmd.shape.min == pytest.approx((4.7, 1.8)) and cmd.shape.max == pytest.approx((5.0, 2.2))
    for doc in ({"x": 1, "y": 1, "size_m": 0}, {"x": 1, "y": 1, "size_m": 3.0}, {"x": -1, "y": 1},
                {"x": 1, "y": 1, "id": "a/b"}, {"x": 1, "y": 1, "colour": "red"}):
        with pytest.raises(ActionRefused) as err:
            obstacle_action(doc, keys, GRID, default_size_m=0.3, max_size_m=2.0, new_id="w")
        assert err.value.status == 400, doc


@pytest.mark.parametrize("body", [b"{", b"[1, 2]", b'{"x": NaN}', b"\xff\xfe", b'"text"'])
def test_parse_body_refuses_what_is_not_a_json_object(body):
    with pytest.raises(ActionRefused) as err:
        parse_body(body, 4096)
    assert err.value.status == 400


# --------------------------------------------------------------------------------------------
# the server over a MemoryNetwork
# --------------------------------------------------------------------------------------------


def test_page_and_assets_are_served_from_the_package(deployment):
    url = deployment.viewer.url
    status, html = http("GET", url)
    assert status == 200 and '<canvas id="map"' in html and "viewer.js" in html
    assert "http://" not in html and "https://" not in html  # no CDN
    for asset in ("viewer.js", "viewer.css"):
        status, text = http("GET", url + asset)
        assert status == 200 and len(text) > 500
    status, doc = http("GET", url + "nope")
    assert status == 404 and "nope" in doc["error"]
    status, info = http("GET", url + "api/info")
    assert info["area"]["width_m"] == pytest.approx(5.0) and info["layers"][0] == "S"
    status, doc = http("GET", url + "events?layer=Q")
    assert status == 400 and "layer" in doc["error"]


def test_stream_sends_the_raster_then_only_what_changed(deployment):
    d = deployment
    d.pose("r1", 1.0, 2.0, 0.5)
    d.settle()
    url = d.viewer.url + "events?layer=S"
    got = read_events(url, lambda ev: {"info", "map", "robots"} <= {n for n, _ in ev})
    first_map = next(doc for n, doc in got if n == "map")
    assert first_map["full"] and first_map["rows"] == 200 and first_map["patches"][0]["rect"] == [0, 200, 0, 200]
    robots = next(doc for n, doc in got if n == "robots")["robots"]
    assert robots[0]["id"] == "r1" and robots[0]["x"] == 1.0 and robots[0]["theta"] == 0.5

    result: list = []

    def reader():
        result.extend(read_events(url, lambda ev: sum(n == "map" for n, _ in ev) >= 2))

    t = threading.Thread(target=reader)
    t.start()
    time.sleep(0.5)  # the reader has its full raster
    d.set_safe((100, 110, 150, 160), 0.0)
    t.join(10)
    second = [doc for n, doc in result if n == "map"][1]
    assert not second["full"] and second["map_version"] == 2
    assert [p["rect"] for p in second["patches"]] == [[96, 112, 150, 160]]  # bands of 16 rows


def test_goal_and_obstacle_clicks_publish_on_the_bus(deployment):
    d = deployment
    url = d.viewer.url
    status, doc = http("POST", url + "api/goal", json.dumps({"robot_id": "r1", "x": 4.5, "y": 0.5}).encode())
    assert status == 200, doc
    status, doc = http("POST", url + "api/obstacle", json.dumps({"x": 2.5, "y": 2.5}).encode())
    assert status == 200, doc
    d.settle()
    assert d.goals == [("r1", Goal(x=4.5, y=0.5))]
    assert len(d.commands) == 1 and d.commands[0].op == "add"
    assert d.commands[0].shape.max[0] - d.commands[0].shape.min[0] == pytest.approx(0.4)  # web_box_m
    d.settle()
    assert list(d.state.obstacles) == [d.commands[0].id]  # the node's world reached the state


@pytest.mark.parametrize("path,body,ctype,status,words", [
    ("api/goal", b"{bad", "application/json", 400, "not JSON"),
    ("api/goal", b'{"robot_id": "r1", "x": 7, "y": 1}', "application/json", 400, "outside the area"),
    ("api/obstacle", b'{"x": 1, "y": 1}', "text/plain", 415, "application/json"),
    ("api/teleport", b"{}", "application/json", 404, "no action"),
    ("api/obstacle", b'{"x": 1, "y": 1, "size_m": 1e9}', "application/json", 400, "size_m"),
])
def test_bad_requests_get_a_reason_and_publish_nothing(deployment, path, body, ctype, status, words):
    got, doc = http("POST", deployment.viewer.url + path, body, ctype)
    assert got == status and words in doc["error"]
    deployment.settle()
    assert deployment.goals == [] and deployment.commands == []


def test_requests_from_other_sites_are_refused(deployment):
    url = deployment.viewer.url
    body = json.dumps({"x": 1, "y": 1}).encode()
    for headers, words in [({"Origin": "http://evil.example"}, "cross-origin"),
                           ({"Host": "evil.example:80"}, "host")]:
        req = urllib.request.Request(url + "api/obstacle", data=body, method="POST",
                                     headers={"Content-Type": "application/json", **headers})
        with pytest.raises(urllib.error.HTTPError) as err:
            OPENER.open(req, timeout=10)
        assert err.value.code == 403 and words in json.loads(err.value.read())["error"]
    req = urllib.request.Request(url + "api/obstacle", data=body, method="POST", headers={
        "Content-Type": "application/json", "Origin": url.rstrip("/")})
    with OPENER.open(req, timeout=10) as resp:  # the page's own origin may act
        assert resp.status == 200
    deployment.settle()
    assert len(deployment.commands) == 1


def test_a_body_too_large_is_refused(deployment):
    got, doc = http("POST", deployment.viewer.url + "api/goal", b" " * 5000)
    assert got == 413 and "4096" in doc["error"]


def test_without_operator_rights_actions_are_refused_with_the_reason():
    d = SyntheticDeployment(can_operate=False)
    try:
        got, doc = http("POST", d.viewer.url + "api/goal", json.dumps({"robot_id": "r1", "x": 1, "y": 1}).encode())
        assert got == 403 and "operator" in doc["error"]
        got, doc = http("POST", d.viewer.url + "api/obstacle", json.dumps({"x": 1, "y": 1}).encode())
        assert got == 403
        d.settle()
        assert d.goals == [] and d.commands == []
        info = http("GET", d.viewer.url + "api/info")[1]
        assert info["can_operate"] is False and "operator" in info["operate_reason"]
    finally:
        d.close()


def test_a_busy_port_is_a_transport_error(deployment):
    from wsn_common.errors import TransportError

    other = WebViewer(deployment.state, deployment.view_bus, deployment.keys, "127.0.0.1",
                      deployment.viewer.port)
    with pytest.raises(TransportError, match="cannot listen"):
        other.start()


def test_a_2000_by_2000_raster_stays_usable():
    """The 50 m x 50 m map: pages get a <= 800 px raster, an update costs what changed."""
    d = SyntheticDeployment(rows=2000, cols=2000)
    try:
        info = http("GET", d.viewer.url + "api/info")[1]
        assert info["area"]["factor"] == 3 and info["area"]["display_rows"] == 667
        url = d.viewer.url + "events?layer=S"
        result: list = []

        def reader():
            result.extend(read_events(url, lambda ev: sum(n == "map" for n, _ in ev) >= 2, timeout_s=20))

        t = threading.Thread(target=reader)
        t.start()
        time.sleep(0.8)
        t0 = time.perf_counter()
        d.set_safe((1000, 1030, 1000, 1030), 0.0)
        d.settle()
        push_s = time.perf_counter() - t0
        t.join(20)
        maps = [doc for n, doc in result if n == "map"]
        full_b64 = sum(len(p["b64"]) for p in maps[0]["patches"])
        patch_b64 = sum(len(p["b64"]) for p in maps[1]["patches"])
        print(f"\n2000x2000: full raster {full_b64 / 1e3:.0f} kB base64, 30x30-point change "
              f"{patch_b64} B, update+push {push_s * 1e3:.1f} ms")
        assert maps[0]["rows"] == 667 and full_b64 < 700_000
        assert patch_b64 < 2_000 and push_s < 1.0
        assert not math.isnan(push_s)
    finally:
        d.close()


async def test_a_real_map_service_feeds_the_stream():
    """An in-process CCD map service (MemoryNetwork), the real view loop (``ViewerClient``) and
    the web viewer: the page's raster is the CCD's safe set, at the CCD's map version."""
    import asyncio

    from conftest import wait_for
    from memory_ccd import PlayedNode, query
    from test_map_service import small_cfg

    from ccd_server.service.map_service import MapService
    from ccd_server.viewer.client import ViewerClient

    cfg = small_cfg()
    net = MemoryNetwork()
    service = MapService(cfg, net.bus())
    await service.start()
    node = PlayedNode(cfg, net)
    node.start()
    view_bus = net.bus()
    client = ViewerClient(cfg, view_bus)
    web = WebViewer(client.state, view_bus, client.keys, "127.0.0.1", 0, config=cfg.viewer)
    web.start()
    client.outputs.append(web.push)
    client.start()
    stop = threading.Event()
    loop_thread = threading.Thread(target=client.run, args=(stop,), daemon=True)
    loop_thread.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == len(node.sensors.ids), what="placements")
        now = time.time()
        for k in range(8):
            node.put(node.round(now + 0.05 * k))
        net.settle()
        await wait_for(lambda: service.status().readings_applied > 0, what="readings applied")
        import base64

        for _attempt in range(5):  # the map moves on as evidence expires: compare one version
            with np.load(io.BytesIO(await query(view_bus, client.keys.ccd_map))) as z:
                ccd_s, version = z["S"], int(z["map_version"])
            await wait_for(lambda: (client.state.map_version or 0) >= version, what="the viewer at the CCD's version")
            events = await asyncio.to_thread(read_events, web.url + "events?layer=S",
                                             lambda ev: any(n == "map" for n, _ in ev))
            doc = [d for n, d in events if n == "map"][0]
            if doc["map_version"] == version:
                break
        assert doc["map_version"] == version, "the map never held still for one comparison"
        rows, cols = doc["rows"], doc["cols"]
        assert (rows, cols) == tuple(service.grid.shape) and doc["full"]
        page = np.frombuffer(base64.b64decode(doc["patches"][0]["b64"]), np.uint8).reshape(rows, cols)
        assert int(np.abs(page.astype(int) - np.rint(ccd_s * 255).astype(int)).max()) <= 1
        assert page.min() < page.max()  # the readings made a map, not a flat field
    finally:
        stop.set()
        loop_thread.join(5)
        client.close()
        web.stop()
        await service.stop()
        net.close()


def test_over_a_real_zenoh_loopback_session():
    """The real view loop on a Zenoh session: a peer playing the CCD answers ``ccd/map`` and
    publishes a pose; the page's stream shows both, and a goal click reaches that peer."""
    from ccd_server.viewer.client import ViewerClient
    from conftest import free_endpoint, wait_for_sync
    from test_map_service import small_cfg
    from wsn_common.io.zenoh_bus import Bus

    cfg = small_cfg()
    keys = Keys(cfg.network.prefix)
    ep = free_endpoint()
    S = np.ones((40, 40), np.float32)  # the 1 m x 1 m area at 0.025 m
    S[:, :10] = 0.0
    npz = map_npz(S, resolution_m=0.025, version=7)
    goals: list[Goal] = []
    with Bus.open(cfg.network, listen=[ep]) as ccd, Bus.open(cfg.network, connect=[ep]) as view_bus:
        ccd.queryable(keys.ccd_map, lambda key, params: (npz, False))
        ccd.subscribe(keys.robot_goal_all, lambda key, p: goals.append(Goal.from_bytes(p)))
        client = ViewerClient(cfg, view_bus)
        web = WebViewer(client.state, view_bus, client.keys, "127.0.0.1", 0, config=cfg.viewer)
        web.start()
        client.outputs.append(web.push)
        client.start()
        stop = threading.Event()
        loop = threading.Thread(target=client.run, args=(stop,), daemon=True)
        loop.start()
        try:
            wait_for_sync(lambda: client.state.map_version == 7, what="the snapshot over Zenoh")

            def pose_until_seen():
                while not stop.is_set() and "r9" not in client.state.robots:
                    ccd.put(keys.robot_pose("r9"), Pose(x=0.5, y=0.6, stamp=time.time()).to_bytes(), command=True)
                    time.sleep(0.05)

            threading.Thread(target=pose_until_seen, daemon=True).start()
            events = read_events(web.url + "events?layer=S",
                                 lambda ev: {"map", "robots"} <= {n for n, _ in ev}
                                 and any(n == "robots" and d["robots"] for n, d in ev))
            first = next(d for n, d in events if n == "map")
            assert first["map_version"] == 7 and first["rows"] == 40
            assert next(d for n, d in events if n == "robots" and d["robots"])["robots"][0]["id"] == "r9"
            status, doc = http("POST", web.url + "api/goal", json.dumps({"robot_id": "r9", "x": 0.5, "y": 0.5}).encode())
            assert status == 200, doc
            wait_for_sync(lambda: goals, what="the goal over Zenoh")
            assert goals[0] == Goal(x=0.5, y=0.5)
        finally:
            stop.set()
            loop.join(5)
            client.close()
            web.stop()
