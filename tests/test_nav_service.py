"""Integration: map + navigation services, a sensor node and robot clients over real in-process
Zenoh sessions on 127.0.0.1 (the node and the robots run in threads, as they would as processes)."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from wsn_common.io.zenoh_bus import Bus
from wsn_common.config import config_from_dict
from wsn_common.geometry import Grid, scenario_sensors
from ccd_server.service.map_service import MapService
from ccd_server.service.nav_service import NavService
from wsn_common.protocol import Goal, Keys, PathMsg, Pose, WorldCommand
from robot_client.client import RobotClient
from sensor_nodes.node import SensorNode, node_share

from conftest import wait_for

# 1.5 m x 1.5 m: 36 cells, 144 sensors. Cell 1 top-left, 36 bottom-right.
SCENARIO = {
    "name": "nav-small",
    "area": {"width_m": 1.5, "height_m": 1.5, "cell_m": 0.25, "resolution_m": 0.025},
    "robot": {"radius_m": 0.06, "max_speed_mps": 0.6},
}


class System:
    def __init__(self, endpoint: str, **over):
        data = {**SCENARIO, **over}
        self.cfg = config_from_dict(data)
        self.grid = Grid.from_config(self.cfg.area)
        self.keys = Keys(self.cfg.network.prefix)
        self.endpoint = endpoint
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []
        self.buses: list[Bus] = []

    async def start(self):
        self.ccd_bus = Bus.open(self.cfg.network, listen=[self.endpoint], connect=[])
        self.maps = MapService(self.cfg, self.ccd_bus)
        await self.maps.start()
        self.nav = NavService(self.cfg, self.ccd_bus, self.maps)
        await self.nav.start()
        node_bus = self.peer()
        n = len(scenario_sensors(self.cfg))
        self.node = SensorNode(self.cfg, "node0", node_share(n, 1, 0), node_bus, epoch=time.time())
        self.node.start()
        self._thread(lambda: self.node.run(self.stop, duration_s=60))
        await wait_for(lambda: self.maps.core.counters.applied > 144 * 25, timeout_s=15, what="map warm-up")

    def peer(self) -> Bus:
        bus = Bus.open(self.cfg.network, connect=[self.endpoint])
        self.buses.append(bus)
        return bus

    def _thread(self, fn):
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        self.threads.append(t)

    def robot(self, rid: str, start_cell: int, goal: Goal) -> RobotClient:
        client = RobotClient(self.cfg, self.peer(), rid, goal, self.grid.cell_center(start_cell))
        client.start()
        self._thread(lambda: client.run(self.stop, duration_s=30))
        return client

    async def close(self):
        self.stop.set()
        for t in self.threads:
            await asyncio.get_running_loop().run_in_executor(None, t.join, 10)
        await self.nav.stop()
        await self.maps.stop()
        for b in self.buses:
            b.close()
        self.ccd_bus.close()


@pytest.fixture
async def system(endpoint):
    s = System(endpoint)
    await s.start()
    yield s
    await s.close()


async def test_robot_reaches_its_goal_along_ccd_plans(system):
    client = system.robot("r1", 1, Goal(cell=36))
    await wait_for(lambda: client.result.arrived, timeout_s=20, what="robot r1 arrives")
    res = client.result
    assert system.grid.cell_at(res.trajectory[-1][1], res.trajectory[-1][2]) == 36
    assert res.plans and res.plans[0][2] == "new_goal"
    st = system.maps.core.status(robots=system.maps.robot_ids())
    assert st.robots == ["r1"]
    assert st.readings_filtered > 0  # the robot was seen by the sensors and explained away
    # the robot never drove through a point its own map called unsafe... at plan time: its path stayed inside
    xy = np.asarray([p[1:3] for p in res.trajectory])
    assert np.all((xy >= 0) & (xy <= 1.5))


async def test_obstacle_on_the_path_reroutes_the_robot(system):
    # a stationary robot 'watch' just listens for plans of r2 while we place an obstacle on its path
    keys, bus = system.keys, system.peer()
    plans: list[PathMsg] = []
    bus.subscribe(keys.robot_path("r2"), lambda k, p: plans.append(PathMsg.from_bytes(p)))
    x0, y0 = system.grid.cell_center(7)  # left column, row 1
    bus.put(keys.robot_pose("r2"), Pose(x=x0, y=y0, stamp=time.time()).to_bytes(), command=True)
    await asyncio.sleep(0.2)
    bus.put(keys.robot_goal("r2"), Goal(cell=12).to_bytes(), command=True)  # same row, right end
    await wait_for(lambda: plans, timeout_s=5, what="first plan")
    first = plans[-1]
    assert first.reason == "new_goal" and len(first.waypoints) >= 2
    ys = [y for _, y in first.waypoints]
    assert max(ys) - min(ys) < 0.05  # a straight line along the row
    # a wall across the row between the robot and its goal
    cx, _ = system.grid.cell_center(9)
    wall = WorldCommand(op="add", id="wall", shape={"type": "rect", "min": [cx - 0.05, y0 - 0.3], "max": [cx + 0.05, y0 + 0.3]})
    t_add = time.time()
    n_before = len(plans)
    bus.put(keys.world_commands, wall.to_bytes(), command=True)

    def rerouted():
        new = [p for p in plans[n_before:] if p.reason in ("map_changed", "no_path")]
        return new[0] if new else None

    msg = await wait_for(rerouted, timeout_s=5, what="a replan after the wall appeared")
    assert time.time() - t_add < 2.0
    assert msg.reason == "map_changed" and msg.waypoints
    ys = np.array([y for _, y in msg.waypoints])
    assert np.abs(ys - y0).max() > 0.25  # it goes around the wall


async def test_parked_robots_are_obstacles_but_a_robot_is_not_blocked_by_itself(system):
    """b has no goal yet (parked): a plans around it. Then b gets a goal: its own echoes do not
    box it in."""
    keys, bus = system.keys, system.peer()
    plans: dict[str, list[PathMsg]] = {"a": [], "b": []}
    for rid in plans:
        bus.subscribe(keys.robot_path(rid), lambda k, p, rid=rid: plans[rid].append(PathMsg.from_bytes(p)))
    ya = system.grid.cell_center(13)[1]
    xa, _ = system.grid.cell_center(13)   # row 2, left
    xb, _ = system.grid.cell_center(15)   # row 2, middle: right on a's straight line
    for _ in range(20):  # robot b stands still in the sensors' view for 1 s: its echoes must not trap it
        for rid, x in (("a", xa), ("b", xb)):
            bus.put(keys.robot_pose(rid), Pose(x=x, y=ya, stamp=time.time()).to_bytes(), command=True)
        await asyncio.sleep(0.05)
    bus.put(keys.robot_goal("a"), Goal(cell=18).to_bytes(), command=True)
    await wait_for(lambda: plans["a"], timeout_s=5, what="a plan for a")
    pa = plans["a"][-1]
    bus.put(keys.robot_goal("b"), Goal(cell=31).to_bytes(), command=True)
    await wait_for(lambda: plans["b"], timeout_s=5, what="a plan for b")
    pb = plans["b"][-1]
    assert pb.waypoints, f"robot b was boxed in by its own echo: {pb}"
    wa = np.asarray(pa.waypoints)
    # a's path keeps clear of b's disc (radius + a's radius)
    seg = np.linspace(wa[:-1], wa[1:], 50).reshape(-1, 2)
    assert np.min(np.hypot(seg[:, 0] - xb, seg[:, 1] - ya)) >= 2 * system.cfg.robot.radius_m - 0.03
