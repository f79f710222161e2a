"""Robots re-establish themselves (issue 12, case 1 and 2), robot side, over MemoryNetwork.

A fake CCD (``test_robot_client.FakeCcd``) plays the navigation service. The robot must tell
its goal again whenever the CCD it follows may not know it: a new CCD (another epoch) after the
followed one's token went, and a CCD whose plans went stale (paused, or it forgot the robot),
also while the robot stands on a ``no_path``. With plans fresh it sends no goal.
"""

from __future__ import annotations

import time

import pytest

from robot_client.ccd_navigation import LinkCore
from robot_client.client import RobotClient
from robot_client.follower import FollowerStatus
from wsn_common.protocol import Goal, PathMsg, PlanReason, RobotDescription

from conftest import wait_for_sync
from test_robot_client import FakeCcd, cfg, keys, running  # noqa: F401 (fixtures)

START = (0.125, 0.125)
GOAL = Goal(x=0.875, y=0.125)
PATH = [START, (0.875, 0.125)]


def keep_alive(ccd: FakeCcd, robot, plan_id: int, waypoints, until) -> None:
    """Refresh ``plan_id`` every 0.1 s (the stale rule of these tests is 0.3 s) until ``until()``."""
    while robot.thread.is_alive() and not until():
        ccd.plan(plan_id, waypoints, PlanReason.REFRESH)
        time.sleep(0.1)


def test_fresh_plans_need_no_goal_and_a_stale_plan_brings_the_goal_back(cfg):
    """The pure rule: ``LinkCore.wanted`` says why the CCD may not know the goal."""
    core = LinkCore("r1", cfg, RobotDescription(radius_m=cfg.robot.radius_m))
    core.join(0.0)
    core.set_goal(GOAL, 0.0)
    assert core.wanted(0.0) == "no_ccd"
    core.on_token("e1", True, 0.0)
    assert core.wanted(0.0) == "no_ccd"  # a live CCD, but none followed before its first plan
    no_path = PathMsg(plan_id=1, map_version=1, waypoints=[], cost=-1.0, reason=PlanReason.NO_PATH,
                      stamp=10.0, detail="unreachable", ccd_epoch="e1")
    assert core.on_path(no_path, 10.0) is not None
    assert core.wanted(10.0 + cfg.robot.stale_plan_s / 2) is None
    assert core.wanted(10.0 + 1.01 * cfg.robot.stale_plan_s) == "stale"  # a stale no_path too
    late = no_path.model_copy(update={"reason": PlanReason.REFRESH})  # stamped 10.0, queued 0.9 s
    assert core.on_path(late, 10.9) is None
    assert core.wanted(10.9) == "stale"  # it vouches for the plan as of 10.0 only
    assert core.on_path(late.model_copy(update={"stamp": 10.9}), 10.9) is None
    assert core.wanted(10.0 + 1.01 * cfg.robot.stale_plan_s) is None  # the fresh keep-alive counts
    core.on_token("e1", False, 11.0)
    assert core.wanted(11.0) == "no_ccd"


def test_a_restarted_ccd_hears_the_goal_at_once_and_the_robot_follows_it(cfg, network, keys, running):
    old = FakeCcd(network, keys, epoch="ccd-old")
    robot = running(RobotClient(cfg, network.bus(), "r1", GOAL, START), duration_s=20)
    wait_for_sync(lambda: old.goals, timeout_s=3, what="the goal")
    old.plan(1_000, [START, (0.875, 0.875)])  # somewhere else, to tell the CCDs' plans apart
    wait_for_sync(lambda: robot.client.follower.plan_id == 1_000, timeout_s=3, what="the old plan")
    old.token.undeclare()  # kill -9: its session ends, its token goes
    old.bus.close()
    time.sleep(0.3)  # the restart takes a while: the robot stops on the stale rule
    new = FakeCcd(network, keys, epoch="ccd-new")
    t_up = time.monotonic()
    wait_for_sync(lambda: new.goals, timeout_s=3, what="the goal told to the new CCD")
    told_s = time.monotonic() - t_up
    assert new.goals[0] == GOAL
    assert told_s < cfg.robot.goal_resend_s + 0.2  # on the new token, not a resend period later
    new.plan(1, PATH)  # a lower id than the old CCD's: another epoch, so it replaces the plan
    keep_alive(new, robot, 1, PATH, until=lambda: False)
    res = robot.join()
    assert res.arrived and robot.client.follower.ccd_epoch == "ccd-new"
    assert [p[1] for p in res.plans] == [1_000, 1]


@pytest.mark.parametrize("silent_plan", ["driving", "no_path"])
def test_a_ccd_gone_silent_hears_the_goal_again_until_it_plans(cfg, network, keys, running, silent_plan):
    """Paused, or the robot was forgotten: the token lives but nothing of the plan comes."""
    ccd = FakeCcd(network, keys)
    robot = running(RobotClient(cfg, network.bus(), "r1", GOAL, START), duration_s=20)
    nav = robot.client.navigation
    wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
    waypoints = PATH if silent_plan == "driving" else []
    ccd.plan(1, waypoints, PlanReason.NEW_GOAL if waypoints else PlanReason.NO_PATH)
    wait_for_sync(lambda: robot.client.follower.plan_id == 1, timeout_s=3, what="the plan")
    network.settle()
    n = len(ccd.goals)
    t_end = time.monotonic() + 0.6  # two stale periods of fresh plans
    keep_alive(ccd, robot, 1, waypoints, until=lambda: time.monotonic() > t_end)
    network.settle()
    assert len(ccd.goals) == n and "stale" not in nav.goal_resends  # fresh plans: no goal
    if waypoints:
        assert robot.client.follower.distance_travelled > 0.05  # it was driving
    wait_for_sync(lambda: len(ccd.goals) >= n + 3, timeout_s=3, what="the goal re-sent while stale")
    assert nav.goal_resends["stale"] >= 3
    assert robot.client.follower.status in (FollowerStatus.STOPPED_STALE, FollowerStatus.STOPPED_NO_PATH)
    ccd.plan(2, PATH, PlanReason.NEW_GOAL)  # the CCD answers the goal
    keep_alive(ccd, robot, 2, PATH, until=lambda: False)
    res = robot.join()
    assert res.arrived and res.plans[-1][1:3] == [2, "new_goal"]
