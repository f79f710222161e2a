"""Recovery of the navigation service over MemoryNetwork (issue 12, cases 1 and 2).

- ``no_path`` is never sticky: the only node dies (the map goes indeterminate, the robot gets
  ``no_path``); a node comes back and refills the map: the plan comes back.
- A CCD restart: the CCD the robot (a real ``RobotClient``) follows is killed and a new one (a
  new epoch) starts on the same network; the robot tells it its goal, gets a plan once the map
  is full again and arrives.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from ccd_server.service.map_service import MapService
from ccd_server.service.nav_service import NavService
from robot_client.client import RobotClient
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import Goal, Keys, PathMsg, PlanReason, Pose

from conftest import wait_for
from memory_ccd import PlayedNode
from test_map_service import small_cfg
from test_robot_client import Running

KEYS = Keys()
START = (0.125, 0.125)
GOAL = Goal(x=0.875, y=0.125)


class Ccd:
    """A map service and its navigation service on one bus of ``network``."""

    def __init__(self, cfg, network: MemoryNetwork) -> None:
        self.maps = MapService(cfg, network.bus())
        self.nav = NavService(cfg, self.maps.bus, self.maps)

    async def start(self) -> "Ccd":
        await self.maps.start()
        await self.nav.start()
        return self

    async def kill(self) -> None:
        """kill -9 as the network sees it: its session ends, its token goes."""
        await self.nav.stop()
        await self.maps.stop()
        self.maps.bus.close()


async def feed(node: PlayedNode, network: MemoryNetwork, rounds: int, period_s: float = 0.05) -> None:
    """``rounds`` reading rounds, no echo anywhere (the whole area is seen free)."""
    for _ in range(rounds):
        node.put(node.round(time.time(), range_m=np.nan))
        network.settle()
        await asyncio.sleep(period_s)


async def poses(bus, stop: asyncio.Event, xy=START) -> None:
    """A parked robot's pose stream (it must keep talking or the CCD forgets it)."""
    while not stop.is_set():
        bus.put(KEYS.robot_pose("r1"), Pose(x=xy[0], y=xy[1], stamp=time.time()).to_bytes(), command=True)
        await asyncio.sleep(0.05)


async def test_the_plan_comes_back_when_a_node_refills_the_wiped_map():
    network = MemoryNetwork()
    cfg = small_cfg()
    ccd = await Ccd(cfg, network).start()
    node = PlayedNode(cfg, network)
    node.start()
    robot = network.bus()
    plans: list[PathMsg] = []
    robot.subscribe(KEYS.robot_path("r1"), lambda key, p: plans.append(PathMsg.from_bytes(p)))
    stop = asyncio.Event()
    talking = asyncio.create_task(poses(robot, stop))
    try:
        await wait_for(lambda: ccd.maps.status().sensors_alive == 64, what="placements accepted")
        await feed(node, network, 10)
        robot.put(KEYS.robot_goal("r1"), GOAL.to_bytes(), command=True)
        await wait_for(lambda: any(p.waypoints for p in plans), timeout_s=60, what="the first plan")
        node.bus.close()  # the only node dies: nothing is safe any more
        await wait_for(lambda: plans[-1].reason == PlanReason.NO_PATH, timeout_s=5, what="no_path")
        n_no_path = len(plans)
        back = PlayedNode(cfg, network)  # its restart: same id, new session, seq from 0
        back.start()
        await wait_for(lambda: ccd.maps.status().sensors_alive == 64, what="the node re-accepted")
        t_full = time.time()
        await feed(back, network, 10)
        await wait_for(lambda: any(p.waypoints for p in plans[n_no_path:]), timeout_s=5,
                       what="the plan back")
        again = next(p for p in plans[n_no_path:] if p.waypoints)
        assert again.reason == PlanReason.MAP_CHANGED and again.stamp - t_full < 2.0
        assert again.plan_id > plans[n_no_path - 1].plan_id
    finally:
        stop.set()
        await talking
        await ccd.kill()
        network.close()


async def test_a_restarted_ccd_learns_the_goal_from_the_robot_and_the_robot_arrives():
    network = MemoryNetwork()
    cfg = small_cfg(robot={"stale_plan_s": 0.5})
    first = await Ccd(cfg, network).start()
    node = PlayedNode(cfg, network)
    node.start()
    client = RobotClient(cfg, network.bus(), "r1", GOAL, START)
    run = Running(client, duration_s=30.0)
    second: Ccd | None = None
    try:
        await wait_for(lambda: first.maps.status().sensors_alive == 64, what="placements accepted")
        for _ in range(100):
            await feed(node, network, 1)
            if len(client.follower.waypoints) > 1:
                break
        assert len(client.follower.waypoints) > 1, "a plan of the first CCD"
        first_epoch = client.follower.ccd_epoch
        await first.kill()
        await asyncio.sleep(2 * cfg.robot.stale_plan_s)  # down a while: the robot stops, stale
        assert client.follower.is_stale(time.time())
        second = await Ccd(cfg, network).start()
        await wait_for(lambda: second.maps.status().sensors_alive == 64, what="the new CCD sees the node")
        t_full = time.monotonic()
        while run.thread.is_alive() and time.monotonic() - t_full < 20:
            await feed(node, network, 1)
            if client.follower.ccd_epoch == second.maps.ccd_epoch and len(client.follower.waypoints) > 1:
                break
        planned_s = time.monotonic() - t_full
        assert client.follower.ccd_epoch == second.maps.ccd_epoch != first_epoch
        assert planned_s < 2.0, f"a plan of the new CCD only {planned_s:.2f} s after the map refilled"
        while run.thread.is_alive():
            await feed(node, network, 1)
        res = run.join()
        assert res.arrived
        assert second.nav.nav.robots["r1"].goal_xy == (GOAL.x, GOAL.y)  # told by the robot
    finally:
        run.close()
        if second is not None:
            await second.kill()
        network.close()


async def test_a_stalled_ccd_loop_does_not_forget_the_robots():
    """The event loop blocked longer than the robot timeout (as by SIGSTOP): the robot stays."""
    network = MemoryNetwork()
    cfg = small_cfg(ccd={"robot_timeout_s": 0.5})
    ccd = await Ccd(cfg, network).start()
    robot = network.bus()
    stop = asyncio.Event()
    talking = asyncio.create_task(poses(robot, stop))
    try:
        robot.put(KEYS.robot_goal("r1"), GOAL.to_bytes(), command=True)
        await wait_for(lambda: "r1" in ccd.nav.nav.robots, what="the robot known")
        time.sleep(1.0)  # the whole loop stalls (the pose task too, so the robot "says" nothing)
        await asyncio.sleep(0.2)
        assert "r1" in ccd.nav.nav.robots and ccd.nav.nav.robots["r1"].goal_xy is not None
        assert ccd.nav.stalls_credited_s > 0.9
    finally:
        stop.set()
        await talking
        await ccd.kill()
        network.close()
