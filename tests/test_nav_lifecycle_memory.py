"""The robot lifecycle at the CCD over ``MemoryNetwork``: join, leave, token lost, silence,
cancel, and the fleet state and status that say so (docs/PROTOCOL.md §7, "Lifecycle")."""

from __future__ import annotations

import time

import numpy as np
import pytest

from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (CcdStatus, FleetState, Goal, GoalCancel, Keys, PathMsg, Pose, RobotDescription,
                                 RobotLeave)

from conftest import wait_for
from memory_ccd import free_map_ccd
from test_map_service import small_cfg

KEYS = Keys()


@pytest.fixture
async def ccd():
    network = MemoryNetwork()
    cfg = small_cfg(ccd={"robot_timeout_s": 1.0})
    maps, nav = await free_map_ccd(cfg, network)
    robot = network.bus()
    plans: dict[str, list[PathMsg]] = {"r1": [], "r2": []}
    fleets: list[FleetState] = []
    for rid in plans:
        robot.subscribe(KEYS.robot_path(rid), lambda key, p, rid=rid: plans[rid].append(PathMsg.from_bytes(p)))
    robot.subscribe(KEYS.ccd_fleet, lambda key, p: fleets.append(FleetState.from_bytes(p)))
    yield maps, nav, robot, plans, fleets, network
    await nav.stop()
    await maps.stop()
    network.close()


def pose(bus, rid, x, y):
    bus.put(KEYS.robot_pose(rid), Pose(x=x, y=y, stamp=time.time()).to_bytes(), command=True)


def discs(maps) -> np.ndarray:
    """The echo filter's discs ``(x, y, radius)`` (their motion left out)."""
    return maps.core.robot_discs[:, :3]


async def test_join_declares_the_footprint_everywhere(ccd):
    maps, nav, robot, plans, fleets, _ = ccd
    robot.put(KEYS.robot_join("r1"), RobotDescription(radius_m=0.1, max_speed_mps=0.3).to_bytes(), command=True)
    pose(robot, "r1", 0.3, 0.3)
    await wait_for(lambda: fleets and any(r.id == "r1" and r.x is not None for r in fleets[-1].robots),
                   what="r1 in the fleet state")
    r1 = next(r for r in fleets[-1].robots if r.id == "r1")
    assert r1.radius_m == 0.1 and r1.max_speed_mps == 0.3 and r1.phase == "joined"
    assert fleets[-1].ccd_epoch == maps.ccd_epoch
    assert discs(maps).tolist() == [[0.3, 0.3, 0.1]]  # the echo filter explains the declared disc
    status = CcdStatus.from_bytes(maps._status_bytes())
    assert status.area is not None and status.area.n_cells == status.area.cells_x * status.area.cells_y
    assert [r.id for r in status.fleet] == ["r1"]


async def test_an_over_large_footprint_is_refused_with_a_reason(ccd):
    maps, nav, robot, plans, fleets, _ = ccd
    robot.put(KEYS.robot_join("r1"), RobotDescription(radius_m=5.0).to_bytes(), command=True)
    await wait_for(lambda: plans["r1"], what="the refusal")
    assert plans["r1"][0].reason == "no_path" and "radius_m 5.0" in plans["r1"][0].detail
    assert maps.guard.status_fields()["messages_refused"].get("join:radius_too_large") == 1


async def test_leave_removes_the_robot_from_plans_and_echo_filter(ccd):
    maps, nav, robot, plans, fleets, _ = ccd
    pose(robot, "r1", 0.3, 0.3)
    pose(robot, "r2", 0.7, 0.7)
    await wait_for(lambda: len(discs(maps)) == 2, what="two robots known")
    t0 = time.monotonic()
    robot.put(KEYS.robot_leave("r2"), RobotLeave(reason="test").to_bytes(), command=True)
    await wait_for(lambda: len(discs(maps)) == 1, what="r2 gone")
    assert time.monotonic() - t0 < 2.0
    assert sorted(nav.nav.robots) == ["r1"] and maps.status().robots == ["r1"]
    await wait_for(lambda: fleets and [r.id for r in fleets[-1].robots] == ["r1"], what="fleet without r2")


async def test_a_lost_token_is_a_departure(ccd):
    maps, nav, robot, plans, fleets, network = ccd
    r2 = network.bus()
    token = r2.token(KEYS.robot_alive("r2"))
    pose(r2, "r2", 0.7, 0.7)
    await wait_for(lambda: "r2" in nav.nav.robots, what="r2 known")
    token.undeclare()
    await wait_for(lambda: "r2" not in nav.nav.robots, timeout_s=2.0, what="r2 gone with its token")
    assert len(discs(maps)) == 0


async def test_a_silent_robot_leaves_after_the_timeout(ccd):
    maps, nav, robot, plans, fleets, _ = ccd
    pose(robot, "r2", 0.7, 0.7)
    await wait_for(lambda: "r2" in nav.nav.robots, what="r2 known")
    await wait_for(lambda: "r2" not in nav.nav.robots, timeout_s=3.0, what="r2 forgotten after 1 s of silence")


async def test_cancel_stops_the_robot_and_keeps_it_parked(ccd):
    maps, nav, robot, plans, fleets, _ = ccd
    pose(robot, "r1", 0.2, 0.2)
    robot.put(KEYS.robot_goal("r1"), Goal(x=0.8, y=0.8).to_bytes(), command=True)
    await wait_for(lambda: any(p.waypoints for p in plans["r1"]), timeout_s=60.0, what="a plan")
    robot.put(KEYS.robot_cancel("r1"), GoalCancel().to_bytes(), command=True)
    await wait_for(lambda: plans["r1"][-1].reason == "cancelled", what="the cancel answered")
    assert plans["r1"][-1].waypoints == []
    assert nav.nav.robots["r1"].phase == "joined" and nav.nav.robots["r1"].goal_xy is None


async def test_a_bad_robot_id_is_refused_and_navigation_goes_on(ccd):
    maps, nav, robot, plans, fleets, _ = ccd
    robot.put("wsn/robots/r.odd/join", RobotDescription(radius_m=0.1).to_bytes(), command=True)
    robot.put("wsn/robots/r.odd/goal", b"{}", command=True)
    pose(robot, "r1", 0.2, 0.2)
    robot.put(KEYS.robot_goal("r1"), Goal(x=0.8, y=0.8).to_bytes(), command=True)
    await wait_for(lambda: any(p.waypoints for p in plans["r1"]), timeout_s=60.0, what="r1 still planned")
    refused = maps.guard.status_fields()["messages_refused"]
    assert refused.get("join:bad_robot_id") == 1 and refused.get("goal:bad_robot_id") == 1
