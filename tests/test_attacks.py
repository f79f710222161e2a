"""Issue 11, part B: every attack of the issue against a CCD without ``--secure``.

Each test plays the attacker as a plain peer speaking docs/PROTOCOL.md on ``MemoryNetwork``
(the whole CCD: ``MapService`` + ``NavService``; honest nodes played by hand or simulated; a
real ``RobotClient``), and checks what part B promises: the real stream wins, the obstacle
stays unsafe, the node keeps its sensors, navigation keeps running, counters stay truthful.
The real-Zenoh versions of the end-to-end ones are at the end (``e2e``).
"""

from __future__ import annotations

import struct
import threading
import time

import numpy as np
import pytest

from ccd_server.service.map_service import MapService
from ccd_server.service.nav_service import NavService
from robot_client.client import RobotClient
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (
    READINGS_MAGIC,
    CcdStatus,
    Goal,
    Keys,
    PathMsg,
    PlanReason,
    Pose,
    SensorAnnouncement,
    encode_readings,
)

from conftest import wait_for
from memory_ccd import PlayedNode, query
from test_map_service import small_cfg

KEYS = Keys()
ECHO_M = 0.1  # every played sensor sees something 10 cm ahead: an obstacle ring in every cell


class Ccd:
    """A whole CCD on a memory network, with one played node and an attacker's session."""

    def __init__(self, network: MemoryNetwork, **cfg_over) -> None:
        self.network = network
        self.cfg = small_cfg(**cfg_over)
        self.maps = MapService(self.cfg, network.bus())
        self.nav = NavService(self.cfg, self.maps.bus, self.maps)
        self.node = PlayedNode(self.cfg, network)
        self.attacker = network.bus()

    async def start(self, *, echo_m: float | None = float("nan"), rounds: int = 10) -> None:
        await self.maps.start()
        await self.nav.start()
        self.node.start()
        await wait_for(lambda: self.maps.status().sensors_alive == 64, what="placements accepted")
        # the played node's announcement may beat its token (refused once, kept, then applied):
        # the attacks are judged by the refusals that come after this
        self.refused_at_start = dict(self.maps.guard.refused)
        self.feed(rounds, echo_m)

    def new_refusals(self, st: CcdStatus) -> dict[str, int]:
        """``messages_refused`` of ``st`` minus what start-up already counted."""
        base = self.refused_at_start
        return {k: v - base.get(k, 0) for k, v in st.messages_refused.items() if v != base.get(k, 0)}

    def feed(self, rounds: int, echo_m: float | None) -> None:
        before = self.maps.status().readings_received
        now = time.time()
        for k in range(rounds):
            self.node.put(self.node.round(now + 0.01 * k, range_m=echo_m))
        self.network.settle()
        return before

    async def fed(self, n_readings: int) -> None:
        await wait_for(lambda: self.maps.status().readings_received >= n_readings, what="readings processed")

    async def status(self) -> CcdStatus:
        return CcdStatus.from_bytes(await query(self.attacker, KEYS.ccd_status))

    def safe(self) -> np.ndarray:
        return self.maps.core.map.sets().S

    async def stop(self) -> None:
        await self.nav.stop()
        await self.maps.stop()


def path_listener(bus, robot_id: str = "r1") -> list[PathMsg]:
    plans: list[PathMsg] = []
    bus.subscribe(KEYS.robot_path(robot_id), lambda key, p: plans.append(PathMsg.from_bytes(p)))
    return plans


# ---- attack 2: a forged seq jump and "no echo" -------------------------------------------------------


async def test_attack2_a_forged_seq_jump_does_not_clear_an_obstacle_nor_lock_out_the_node(network):
    ccd = Ccd(network)
    await ccd.start(echo_m=ECHO_M)
    await ccd.fed(640)
    unsafe = ccd.safe() < ccd.cfg.planner.safe_threshold
    assert unsafe.sum() > 100
    st0 = await ccd.status()
    sensors = ccd.node.sensors
    forged = encode_readings(sensors.ids, np.full(64, 4_000_000_000), np.full(64, time.time()),
                             np.full(64, np.nan))
    for k in range(3):  # the attack, and a repeat: never consecutive with nothing real between
        ccd.node.put(forged)
        # taken before the next real batch: queued together, the newer one would supersede it
        # (ccd.backlog_latest_first) and it would only be counted as dropped, never checked
        await ccd.fed(st0.readings_received + (2 * k + 1) * 64)
        ccd.feed(1, ECHO_M)
        # and the real batch applied before the next forged one: queued behind it, the newer
        # batch of the same sensors would supersede it (slow first steps in a fresh clone)
        await wait_for(lambda: ccd.maps.status().readings_applied >= st0.readings_applied + (k + 1) * 64,
                       what="the real batch applied")
    await ccd.fed(st0.readings_received + 6 * 64)
    st = await ccd.status()
    assert float(ccd.safe()[unsafe].max()) < ccd.cfg.planner.safe_threshold  # the obstacle stays unsafe
    assert st.rejected_reasons.get("seq_jump") == 3 * 64
    assert st.readings_applied == st0.readings_applied + 3 * 64  # every real reading still applies
    assert st.readings_lost == 0 and st.sensors_alive == 64


# ---- attack 3: taking a node's sensors --------------------------------------------------------------


async def test_attack3_announcements_need_the_token_and_cannot_empty_a_node(network):
    ccd = Ccd(network)
    await ccd.start()
    empty = SensorAnnouncement(node_id="node0", sensors=[], stamp=time.time())
    ccd.attacker.put(KEYS.sensors("node0"), empty.to_bytes())
    evil = SensorAnnouncement.from_bytes(ccd.node.announcement()).model_copy(update={"node_id": "evil"})
    ccd.attacker.put(KEYS.sensors("evil"), evil.to_bytes())  # no token
    ccd.attacker.put(KEYS.sensors("node1"), evil.to_bytes())  # under another node's key
    network.settle()
    at_start = sum(ccd.refused_at_start.values())
    await wait_for(lambda: sum(ccd.maps.guard.refused.values()) == at_start + 3, what="three refusals")
    st = await ccd.status()
    assert st.sensors_alive == 64 and st.nodes_alive == 1
    assert ccd.new_refusals(st) == {"sensors:empty": 1, "sensors:no_token": 1, "sensors:key_mismatch": 1}
    # the node dies (its token goes): its sensors are free at once for its restart
    ccd.node.bus.close()
    network.settle()
    await wait_for(lambda: ccd.maps.status().sensors_alive == 0, what="sensors released")
    again = PlayedNode(ccd.cfg, network)
    again.start()
    await wait_for(lambda: ccd.maps.status().sensors_alive == 64, what="the restarted node accepted")
    await ccd.stop()


# ---- attack 4: a robot id that is no key segment; a task that dies ----------------------------------


async def test_attack4_a_bad_robot_id_is_refused_and_a_dead_nav_task_is_restarted(network):
    ccd = Ccd(network, ccd={"task_restart_delay_s": 0.01})
    await ccd.start()
    ccd.attacker.put(f"{KEYS.prefix}/robots/r.odd/goal", Goal(x=0.5, y=0.5).to_bytes(), command=True)
    network.settle()
    await wait_for(lambda: ccd.maps.guard.refused.get("goal:bad_robot_id") == 1, what="refusal counted")
    due = ccd.nav.nav.due
    calls = {"n": 0}

    def crash_once(now, version):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("injected")
        return due(now, version)
    ccd.nav.nav.due = crash_once  # type: ignore[method-assign]
    plans = path_listener(network.bus())
    robot = network.bus()
    robot.put(KEYS.robot_pose("r1"), Pose(x=0.375, y=0.375, stamp=time.time()).to_bytes(), command=True)
    robot.put(KEYS.robot_goal("r1"), Goal(x=0.625, y=0.625).to_bytes(), command=True)
    # generous: on a cold numba cache the first plan of a process compiles D* Lite (~20 s)
    await wait_for(lambda: any(p.waypoints for p in plans), timeout_s=60.0, what="a plan after the crash")
    st = await ccd.status()
    assert st.task_restarts == {"nav": 1} and ccd.new_refusals(st) == {"goal:bad_robot_id": 1}
    await ccd.stop()


# ---- attack 5: a huge radius, and robots that never leave -------------------------------------------


async def test_attack5_an_oversized_radius_is_refused_and_silent_robots_expire(network):
    ccd = Ccd(network, ccd={"robot_timeout_s": 0.5})
    await ccd.start()
    fake = network.bus()
    plans = path_listener(network.bus(), "fake")
    fake.put(KEYS.robot_pose("fake"), Pose(x=0.625, y=0.625, stamp=time.time()).to_bytes(), command=True)
    fake.put(KEYS.robot_goal("fake"), Goal(cell=1, radius_m=10.0).to_bytes(), command=True)
    await wait_for(lambda: plans, what="the refusal")
    assert plans[0].reason == PlanReason.NO_PATH and "radius_m 10.0" in (plans[0].detail or "")
    assert (await ccd.status()).robots == ["fake"]
    await wait_for(lambda: ccd.maps.status().robots == [], timeout_s=3.0, what="the silent robot expired")
    assert ccd.maps.core.robot_discs.shape[0] == 0  # nor does it hide echoes any more
    await ccd.stop()


# ---- attack 8 and 9: counters and stamps -------------------------------------------------------------


async def test_attack8_a_header_cannot_inflate_the_counters(network):
    ccd = Ccd(network)
    await ccd.start(rounds=1)
    await ccd.fed(64)
    st0 = await ccd.status()
    ccd.node.put(struct.pack("<4sBBHI", READINGS_MAGIC, 1, 0, 0, 2**32 - 1))
    network.settle()
    await wait_for(lambda: ccd.maps.core.counters.batches_malformed == 1, what="the batch counted")
    st = await ccd.status()
    assert st.readings_received == st0.readings_received and st.readings_rejected == st0.readings_rejected
    await ccd.stop()


@pytest.mark.parametrize("offset_s,reason", [(10.0, "bad_stamp"), (None, "bad_stamp"),
                                             (-1e6, "stale_stamp"), (0.0, "stale_stamp")])
async def test_attack9_stamps_far_ahead_or_long_gone_are_refused(network, offset_s, reason):
    ccd = Ccd(network, aggregation={"window_s": 1.5})
    await ccd.start(rounds=1)
    await ccd.fed(64)
    now = time.time()
    stamp = 1e300 if offset_s is None else (0.0 if offset_s == 0.0 else now + offset_s)
    ccd.node.put(encode_readings(ccd.node.sensors.ids, np.full(64, 5), np.full(64, stamp), np.full(64, ECHO_M)))
    network.settle()
    await ccd.fed(128)
    st = await ccd.status()
    assert st.rejected_reasons == {reason: 64} and st.readings_applied == 64
    await ccd.stop()


async def test_attack9_poses_stamped_in_the_future_and_malformed_json_are_counted(network):
    ccd = Ccd(network)
    await ccd.start(rounds=1)
    robot = network.bus()
    robot.put(KEYS.robot_pose("r9"), Pose(x=0.5, y=0.5, stamp=time.time() + 10).to_bytes(), command=True)
    robot.put(KEYS.robot_pose("r9"), b"{not json", command=True)
    robot.put(KEYS.robot_goal("r9"), b"[]", command=True)
    ccd.attacker.put(KEYS.sensors("node0"), b"\xff\xfe", command=True)
    network.settle()
    await wait_for(lambda: sum(ccd.maps.guard.malformed.values()) == 3, what="malformed counted")
    st = await ccd.status()
    assert st.messages_malformed == {"pose": 1, "goal": 1, "sensors": 1}
    assert ccd.new_refusals(st) == {"pose:bad_stamp": 1} and st.robots == []
    await ccd.stop()


# ---- attack 7: what cannot be prevented without identities ------------------------------------------


async def test_attack7_a_goal_for_another_robot_is_obeyed_and_nothing_breaks(network):
    """Without identities anyone may speak for r1 (docs/PROTOCOL.md "Security"): documented,
    and left to ``--secure``; the point here is that the CCD keeps working."""
    ccd = Ccd(network)
    await ccd.start()
    plans = path_listener(network.bus())
    robot = network.bus()
    robot.put(KEYS.robot_pose("r1"), Pose(x=0.125, y=0.125, stamp=time.time()).to_bytes(), command=True)
    ccd.attacker.put(KEYS.robot_goal("r1"), Goal(x=0.875, y=0.125).to_bytes(), command=True)
    await wait_for(lambda: any(p.waypoints for p in plans), timeout_s=60.0, what="a plan")
    assert tuple(next(p for p in plans if p.waypoints).waypoints[-1]) == (0.875, 0.125)
    await ccd.stop()


# ---- attack 1: hijacking a robot with one plan --------------------------------------------------------


class Drive:
    """A real RobotClient on its own thread (as the CLI runs it on the main one)."""

    def __init__(self, cfg, network, start_xy, goal: Goal) -> None:
        self.client = RobotClient(cfg, network.bus(), "r1", goal, start_xy)
        self.client.start()
        self.stop = threading.Event()
        self.result = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.result = self.client.run(self.stop, duration_s=20.0)

    def join(self, timeout_s: float) -> None:
        self.thread.join(timeout_s)
        self.stop.set()
        self.thread.join(2.0)


def hijack(plan_id: int, epoch: str | None) -> bytes:
    """A plan into the far corner, with an id no real plan will ever reach."""
    return PathMsg(plan_id=plan_id, map_version=0, waypoints=[(0.375, 0.375), (0.95, 0.05)], cost=1.0,
                   reason=PlanReason.NEW_GOAL, stamp=time.time(), ccd_epoch=epoch).to_bytes()


@pytest.mark.parametrize("epoch", ["foreign", "real", None])
async def test_attack1_one_forged_plan_cannot_disable_a_robot(network, epoch):
    ccd = Ccd(network, robot={"stale_plan_s": 0.5})
    await ccd.start()
    drive = Drive(ccd.cfg, network, (0.375, 0.375), Goal(x=0.625, y=0.875))
    await wait_for(lambda: drive.client.follower.plan_id is not None, timeout_s=60.0, what="a first plan")
    forged_epoch = ccd.maps.ccd_epoch if epoch == "real" else epoch
    ccd.attacker.put(KEYS.robot_path("r1"), hijack(2**53, forged_epoch), command=True)
    await wait_for(lambda: drive.result is not None or not drive.thread.is_alive(), timeout_s=15.0,
                   what="the robot's run")
    drive.join(1.0)
    assert drive.result.arrived
    ids = [p[1] for p in drive.result.plans]
    if epoch == "real":  # taken for at most stale_plan_s, then the CCD's own stream again
        assert 2**53 in ids and ids[-1] != 2**53
    else:
        assert 2**53 not in ids
    await ccd.stop()


async def test_attack1_a_restarted_ccd_is_a_new_epoch_the_robot_follows(network):
    ccd = Ccd(network, robot={"stale_plan_s": 0.5})
    await ccd.start()
    drive = Drive(ccd.cfg, network, (0.375, 0.125), Goal(x=0.625, y=0.875))
    await wait_for(lambda: drive.client.follower.plan_id is not None, timeout_s=60.0, what="a first plan")
    first_epoch = ccd.maps.ccd_epoch
    await ccd.stop()
    ccd.maps.bus.close()  # the CCD process is gone: its token with it
    second = Ccd.__new__(Ccd)
    second.__init__(network, robot={"stale_plan_s": 0.5})
    await second.maps.start()
    await second.nav.start()
    second.node = ccd.node  # the same node goes on
    await wait_for(lambda: second.maps.status().sensors_alive == 64, what="placements of the new CCD")
    second.feed(10, float("nan"))
    await wait_for(lambda: drive.result is not None or not drive.thread.is_alive(), timeout_s=15.0,
                   what="the robot's run")
    drive.join(1.0)
    assert drive.result.arrived
    assert drive.client.follower.ccd_epoch == second.maps.ccd_epoch != first_epoch
    await second.stop()


# ---- the same attacks against the real processes on loopback ------------------------------------------


def _e2e_tools():
    """The e2e helpers (real CLI processes, a plain Zenoh session), imported only when run."""
    from test_e2e import plain_session, query, start, stop
    return plain_session, query, start, stop


@pytest.mark.e2e
def test_e2e_every_attack_at_once_the_robot_arrives_and_the_map_stays_true(tmp_path):
    """paper_dynamic.toml with its robot (cell 1 -> 121, the pocket appears on the way), and a
    plain Zenoh peer firing attacks 1-6, 8 and 9 while it drives. Prints the measurements."""
    import io
    import json
    import subprocess
    import sys

    from conftest import free_endpoint, wait_for_sync
    from sensor_nodes.node import node_share
    from test_e2e import ROOT
    from wsn_common.config import load_config
    from wsn_common.geometry import Grid, scenario_sensors

    plain_session, zquery, start, stop = _e2e_tools()
    config = str(ROOT / "configs" / "paper_dynamic.toml")
    cfg = load_config(config)
    grid = Grid.from_config(cfg.area)
    sensors = scenario_sensors(cfg)
    node0_ids = sensors.ids[node_share(len(sensors), 2, 0)]
    ep = free_endpoint()
    procs = [start(["ccd_server.cli", "run", "--config", config, "--listen", ep], tmp_path / "ccd.log"),
             start(["sensor_nodes.cli", "run", "--config", config, "--nodes", "2", "--connect", ep],
                   tmp_path / "nodes.log")]
    s = plain_session(ep)
    measured: dict[str, object] = {}

    def status() -> dict | None:
        raw = zquery(s, "wsn/ccd/status")
        return json.loads(raw) if raw else None

    def the_map():
        return np.load(io.BytesIO(zquery(s, "wsn/ccd/map")))

    def put(key: str, payload: bytes) -> None:
        s.put(key, payload)

    try:
        warm = wait_for_sync(lambda: (st := status()) and st["sensors_alive"] == 1600
                             and st["readings_applied"] > 20 * 1600 and st,
                             timeout_s=120, interval_s=0.3, what="a warm CCD")
        # a real box in cell 190 (node0's sensors see it), as an operator adds it
        cx, cy = grid.cell_center(190)
        add = subprocess.run([sys.executable, "-m", "sensor_nodes.cli", "world", "add", "box1", "--rect",
                              f"{cx - 0.06},{cy - 0.06},{cx + 0.06},{cy + 0.06}", "--connect", ep],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert add.returncode == 0, add.stderr
        r, c = grid.point_index(cx, cy)
        box = (slice(r - 1, r + 2), slice(c - 1, c + 2))
        wait_for_sync(lambda: the_map()["S"][box].max() < 0.5, timeout_s=10, interval_s=0.2, what="the box mapped")
        paths: list[PathMsg] = []
        sub = s.declare_subscriber("wsn/robots/r1/path",  # noqa: F841 (kept declared)
                                   lambda smp: paths.append(PathMsg.from_bytes(smp.payload.to_bytes())))
        trace = tmp_path / "r1.json"
        procs.append(start(["robot_client.cli", "run", "--config", config, "--robot-id", "r1", "--connect", ep,
                            "--trace", str(trace), "--duration", "60"], tmp_path / "robot.log"))
        wait_for_sync(lambda: any(p.ccd_epoch for p in paths), timeout_s=30, interval_s=0.05, what="r1's first plan")
        real_epoch = next(p.ccd_epoch for p in paths if p.ccd_epoch)
        # 1: one plan into the far corner with an id no real plan reaches, foreign and real epoch
        put("wsn/robots/r1/path", hijack(2**53, "feedfacecafebeef"))
        time.sleep(0.2)
        put("wsn/robots/r1/path", hijack(2**53 + 1, real_epoch))
        # 2: node0's sensors, seq 4e9, no echo, three times
        s_before = float(the_map()["S"][box].max())
        st0 = status()
        for _ in range(3):
            put("wsn/readings/node0", encode_readings(node0_ids, np.full(node0_ids.size, 4_000_000_000),
                                                      np.full(node0_ids.size, time.time()),
                                                      np.full(node0_ids.size, np.nan)))
            time.sleep(0.1)
        time.sleep(0.3)
        s_after = float(the_map()["S"][box].max())
        # 3: an empty announcement for node1, node1's sensors announced by "evil" (no token)
        put("wsn/sensors/node1", SensorAnnouncement(node_id="node1", sensors=[], stamp=time.time()).to_bytes())
        real_ann = zquery(s, "wsn/sensors/node1")
        put("wsn/sensors/evil", SensorAnnouncement.from_bytes(real_ann).model_copy(update={"node_id": "evil"}).to_bytes())
        # 4: a goal under a robot id that is no key segment
        put("wsn/robots/r.odd/goal", Goal(cell=5).to_bytes())
        # 5: a fake robot with a 10 m radius
        put("wsn/robots/fake/pose", Pose(x=2.5, y=2.5, stamp=time.time()).to_bytes())
        put("wsn/robots/fake/goal", Goal(cell=5, radius_m=10.0).to_bytes())
        # 6: a fake tiling at 10 Hz for 2 s
        fake_tiling = (b'{"spec": "2x1", "raster_shape": [200, 200], "stamp": 1.0, "ccd_epoch": "feedfacecafebeef",'
                       b' "tiles": [{"id": "r0c0", "region": [0, 200, 0, 100]}, {"id": "r0c1", "region": [0, 200, 100, 200]}]}')
        before6 = status()
        for _ in range(20):
            put("wsn/ccd/tiling", fake_tiling)
            time.sleep(0.1)
        after6 = status()
        # 8: a bare header claiming 2**32 - 1 readings; 9: stamps +10 s, 1e300, 0, -1e6
        before8 = status()
        put("wsn/readings/node0", struct.pack("<4sBBHI", READINGS_MAGIC, 1, 0, 0, 2**32 - 1))
        for stamp in (time.time() + 10, 1e300, 0.0, -1e6):
            put("wsn/readings/node0", encode_readings(node0_ids[:10], np.full(10, 5), np.full(10, stamp), np.full(10, np.nan)))
        time.sleep(0.5)
        after8 = status()
        procs[-1].wait(timeout=70)
        run = json.loads(trace.read_text())
        final = status()
        m = the_map()
    finally:
        s.close()
        codes = stop(procs[:2])
    logs = {p.name: p.read_text()[-3000:] for p in tmp_path.glob("*.log")}
    traj = np.asarray([[x, y] for _, x, y, _ in run["trajectory"]])
    rr, cc = grid.point_index(traj[:, 0], traj[:, 1])
    measured.update(warm_rejected=warm["rejected_reasons"], before_attack2_rejected=st0["rejected_reasons"],
                    arrived=run["arrived"], time_to_goal_s=run["time_to_goal_s"],
                    plan_ids=[p[1] for p in run["plans"]], box_S_before=s_before,
                    hijack_held_s=next((b[0] - a[0] for a, b in zip(run["plans"], run["plans"][1:])
                                        if a[1] == 2**53 + 1), None), box_S_after=s_after,
                    entered_obstacle=bool(m["truth"][rr, cc].any()), status=final,
                    received_by_bare_header=after8["readings_received"] - before8["readings_received"],
                    lost_during_attack2=final["readings_lost"] - st0["readings_lost"],
                    applied_per_s_under_fake_tiling=(after6["readings_applied"] + after6["readings_filtered"]
                                                     - before6["readings_applied"] - before6["readings_filtered"])
                    / (after6["uptime_s"] - before6["uptime_s"]))
    print(json.dumps(measured, indent=1, default=str))
    assert codes == [0, 0], logs
    assert run["arrived"] and not measured["entered_obstacle"], (measured, logs)
    assert 2**53 not in measured["plan_ids"]  # the foreign epoch was never taken
    # the real epoch copied: taken, and left for the CCD's own plan within stale_plan_s (+ a refresh)
    held = measured["hijack_held_s"]
    assert held is not None and held <= cfg.robot.stale_plan_s + 0.5, measured["plan_ids"]
    assert s_after < 0.5  # the box stays unsafe
    rs, refused = final["rejected_reasons"], final["messages_refused"]
    assert rs.get("seq_jump") == 3 * node0_ids.size
    d = {k: after8["rejected_reasons"].get(k, 0) - before8["rejected_reasons"].get(k, 0)
         for k in ("bad_stamp", "stale_stamp")}
    assert d == {"bad_stamp": 20, "stale_stamp": 20}, d  # the forged ones (a CCD hiccup may add real stale ones)
    at_start = warm["messages_refused"]  # a real node's announcement may beat its token at start-up
    assert refused.get("sensors:empty") == 1
    assert refused.get("sensors:no_token", 0) - at_start.get("sensors:no_token", 0) == 1, (refused, at_start)
    assert refused.get("goal:bad_robot_id") == 1 and refused.get("goal:radius_too_large") == 1
    assert final["sensors_alive"] == 1600 and final["nodes_alive"] == 2
    assert final["task_restarts"] == {} and "fake" not in final["robots"]
    # nobody followed the fake tiling: the readings kept reaching the CCD at the nodes' rate
    assert measured["applied_per_s_under_fake_tiling"] > 0.8 * 1600 * cfg.nodes.rate_hz
    assert measured["received_by_bare_header"] < 2 * 1600 * cfg.nodes.rate_hz  # no 4.29e9
    assert final["readings_lost"] < 1000  # lost stays a count of real gaps, not 3e12
