"""The navigation service over ``MemoryNetwork``: a pose and a goal in, a plan out."""

from __future__ import annotations

import time

import numpy as np
import pytest

from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import Goal, Keys, PathMsg, Pose

from conftest import wait_for
from memory_ccd import free_map_ccd
from test_map_service import small_cfg

KEYS = Keys()


@pytest.fixture
async def ccd():
    network = MemoryNetwork()
    cfg = small_cfg()
    maps, nav = await free_map_ccd(cfg, network)
    robot = network.bus()
    plans: list[PathMsg] = []
    robot.subscribe(KEYS.robot_path("r1"), lambda key, p: plans.append(PathMsg.from_bytes(p)))
    yield maps, nav, robot, plans
    await nav.stop()
    await maps.stop()
    network.close()


async def test_a_pose_and_a_goal_give_a_plan_to_the_goal(ccd):
    maps, nav, robot, plans = ccd
    robot.put(KEYS.robot_pose("r1"), Pose(x=0.125, y=0.125, stamp=time.time()).to_bytes(), command=True)
    robot.put(KEYS.robot_goal("r1"), Goal(x=0.875, y=0.875).to_bytes(), command=True)
    await wait_for(lambda: any(p.waypoints for p in plans), timeout_s=60.0, what="a plan")
    plan = next(p for p in plans if p.waypoints)
    assert plan.reason == "new_goal" and plan.cost > 0
    assert np.hypot(plan.waypoints[-1][0] - 0.875, plan.waypoints[-1][1] - 0.875) < 0.05
    assert maps.status().robots == ["r1"]  # the map service reports the navigator's robots
    assert maps.core.robot_discs.shape[0] == 1  # and its echo filter knows the robot


async def test_a_goal_off_the_map_is_refused_with_an_empty_plan(ccd):
    maps, nav, robot, plans = ccd
    robot.put(KEYS.robot_pose("r1"), Pose(x=0.125, y=0.125, stamp=time.time()).to_bytes(), command=True)
    robot.put(KEYS.robot_goal("r1"), Goal(x=5.0, y=5.0).to_bytes(), command=True)
    await wait_for(lambda: plans, timeout_s=60.0, what="an answer")
    assert plans[0].reason == "no_path" and plans[0].waypoints == []


async def test_a_malformed_goal_is_counted_and_answered(ccd):
    """Answered on the robot's path key, so a client does not re-send it for ever."""
    maps, nav, robot, plans = ccd
    robot.put(KEYS.robot_goal("r1"), b"{not json", command=True)
    await wait_for(lambda: nav.malformed == 1 and plans, what="the malformed goal counted and answered")
    assert plans[0].reason == "no_path" and plans[0].waypoints == []
    assert plans[0].detail.startswith("bad_goal: ")
