"""RobotClient, the robot shell, over the in-memory transport with a fake CCD.

The fake CCD is the test itself: it listens for the robot's join, goal, poses and leave and
publishes ``PathMsg`` on the robot's path key (and ``FleetState``), as the real navigation
service does.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest

from robot_client.ccd_navigation import CcdNavigation
from robot_client.client import RobotClient, RunResult
from robot_client.follower import FollowerStatus
from robot_client.local_only import LocalOnlyNavigation
from wsn_common.config import config_from_dict
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (FleetRobot, FleetState, Goal, Keys, PathMsg, PlanReason, Pose, RobotDescription,
                                 RobotLeave, RobotPhase, WorldCommand)

from conftest import wait_for_sync

# 1 m x 1 m, 16 cells of 0.25 m, no obstacles; quick goal re-sends and a short stale rule
SCENARIO = {
    "name": "robot",
    "area": {"width_m": 1.0, "height_m": 1.0, "cell_m": 0.25, "resolution_m": 0.025},
    "world": {"obstacles": []},
    "robot": {"goal_resend_s": 0.05, "stale_plan_s": 0.3},
}


class FakeCcd:
    """Hears the robot's goals and poses; publishes plans on its path key."""

    def __init__(self, network: MemoryNetwork, keys: Keys, robot_id: str = "r1",
                 epoch: str = "ccd0") -> None:
        self.bus = network.bus()
        self.keys = keys
        self.robot_id = robot_id
        self.epoch = epoch
        self.token = self.bus.token(keys.ccd_alive(epoch))  # the CCD's liveliness, as the real one
        self.goals: list[Goal] = []
        self.poses: list[Pose] = []
        self.lifecycle: list[str] = []  # "join", "pose", "leave" in the order heard
        self.joins: list[RobotDescription] = []
        self.leaves: list[RobotLeave] = []
        self.bus.subscribe(keys.robot_goal(robot_id), lambda k, p: self.goals.append(Goal.from_bytes(p)))
        self.bus.subscribe(keys.robot_pose(robot_id), self._pose)
        self.bus.subscribe(keys.robot_join(robot_id), self._join)
        self.bus.subscribe(keys.robot_leave(robot_id), self._leave)
        self.path = self.bus.publisher(keys.robot_path(robot_id))

    def _pose(self, key, payload) -> None:
        self.poses.append(Pose.from_bytes(payload))
        if self.lifecycle[-1:] != ["pose"]:
            self.lifecycle.append("pose")

    def _join(self, key, payload) -> None:
        self.joins.append(RobotDescription.from_bytes(payload))
        self.lifecycle.append("join")

    def _leave(self, key, payload) -> None:
        self.leaves.append(RobotLeave.from_bytes(payload))
        self.lifecycle.append("leave")

    def plan(self, plan_id: int, waypoints, reason=PlanReason.NEW_GOAL, *, final: bool = True,
             detail: str | None = None) -> None:
        msg = PathMsg(plan_id=plan_id, map_version=1, waypoints=waypoints,
                      cost=1.0, reason=reason, stamp=time.time(), ccd_epoch=self.epoch, final=final,
                      detail=detail or ("unreachable" if reason == PlanReason.NO_PATH else None))
        self.path.put(msg.to_bytes())

    def fleet(self, *robots: FleetRobot) -> None:
        self.bus.put(self.keys.ccd_fleet, FleetState(robots=list(robots), stamp=time.time(),
                                                     ccd_epoch=self.epoch).to_bytes())


@pytest.fixture
def cfg():
    return config_from_dict(SCENARIO)


@pytest.fixture
def keys(cfg):
    return Keys(cfg.network.prefix)


class Running:
    """A robot's drive loop on its own thread, as the CLI runs it on the main one."""

    def __init__(self, client: RobotClient, **run_kw) -> None:
        self.client = client
        self.stop = threading.Event()
        self.result: RunResult | None = None
        client.start()
        self.thread = threading.Thread(target=self._run, kwargs=run_kw, daemon=True)
        self.thread.start()

    def _run(self, **kw) -> None:
        self.result = self.client.run(self.stop, **kw)

    def join(self, timeout_s: float = 10.0) -> RunResult:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "the drive loop did not end"
        assert self.result is not None
        return self.result

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)


@pytest.fixture
def running():
    started: list[Running] = []

    def start(client: RobotClient, **kw) -> Running:
        r = Running(client, **kw)
        started.append(r)
        return r
    yield start
    for r in started:
        r.close()


def test_the_robot_sends_its_goal_until_a_plan_comes_then_follows_it_and_arrives(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    goal = Goal(x=0.625, y=0.125)
    robot = running(RobotClient(cfg, network.bus(), "r1", goal, (0.125, 0.125)), duration_s=10)
    assert isinstance(robot.client.navigation, CcdNavigation)
    wait_for_sync(lambda: len(ccd.goals) >= 4, timeout_s=3, what="the goal re-sent")
    assert all(g == goal for g in ccd.goals)
    assert ccd.poses and ccd.poses[0].x == pytest.approx(0.125)  # at rest at its start
    ccd.plan(1, [(0.125, 0.125), (0.375, 0.125), (0.625, 0.125)])
    wait_for_sync(lambda: robot.client.follower.plan_id == 1, timeout_s=3, what="the plan taken")
    network.settle()
    n_goals = len(ccd.goals)
    while robot.thread.is_alive():  # the CCD's periodic re-send keeps the plan valid
        ccd.plan(1, [(0.125, 0.125), (0.375, 0.125), (0.625, 0.125)], PlanReason.REFRESH)
        time.sleep(0.1)
    res = robot.join()
    network.settle()
    assert len(ccd.goals) == n_goals  # no goal once a plan came
    assert res.arrived and res.status == FollowerStatus.ARRIVED and res.mode == "global"
    x, y = res.trajectory[-1][1:3]
    assert abs(x - 0.625) <= cfg.robot.waypoint_tolerance_m + 1e-9 and abs(y - 0.125) < 1e-6
    assert res.cells_visited == [13, 14, 15]  # the bottom row, left to right
    assert [p[1:4] for p in res.plans] == [[1, "new_goal", 3]]  # refreshes are not new plans
    assert res.distance_m == pytest.approx(0.5, abs=0.05)
    assert ccd.poses[-1].x == pytest.approx(x, abs=1e-4)  # its poses went out (trajectory rounds to 0.1 mm)


def test_without_fresh_plans_the_robot_stops(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    robot = running(RobotClient(cfg, network.bus(), "r1", Goal(cell=4), (0.125, 0.125)), duration_s=10)
    wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
    ccd.plan(1, [(0.125, 0.125), (0.875, 0.125)])  # once, never refreshed
    wait_for_sync(lambda: robot.client.follower.status == FollowerStatus.STOPPED_STALE, timeout_s=3,
                  what="the stale rule")
    # braking done (on a loaded machine it can take longer than a fixed sleep), then a few steps at rest
    wait_for_sync(lambda: robot.client.state.vx == 0.0 and robot.client.state.vy == 0.0, timeout_s=5,
                  what="the robot at rest")
    time.sleep(0.3)
    robot.stop.set()
    res = robot.join()
    assert not res.arrived and res.status == FollowerStatus.STOPPED_STALE
    xs = np.array([p[1] for p in res.trajectory])
    assert 0.125 < xs[-1] < 0.875  # it set off, then stopped short of the goal
    assert np.ptp(xs[-5:]) < 1e-9  # at rest


def test_a_malformed_path_message_is_ignored_and_logged(cfg, network, keys, running, caplog):
    ccd = FakeCcd(network, keys)
    with caplog.at_level(logging.WARNING, logger="robot_client"):
        robot = running(RobotClient(cfg, network.bus(), "r1", Goal(x=0.375, y=0.125), (0.125, 0.125)),
                        duration_s=10)
        wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
        ccd.path.put(b"not json")
        ccd.path.put(b'{"plan_id": 1, "map_version": 0, "waypoints": [[0.1, 0.1]],'
                     b' "cost": 0, "reason": "because", "stamp": 0}')
        ccd.path.put(b'{"plan_id": 2, "map_version": 0, "waypoints": [[0.1]],'
                     b' "cost": 0, "reason": "new_goal", "stamp": 0}')  # a point with one coordinate
        wait_for_sync(lambda: caplog.text.count("ignored malformed message") == 3, timeout_s=3,
                      what="three warnings")
    assert robot.client.follower.plan_id is None
    n = len(ccd.goals)
    wait_for_sync(lambda: len(ccd.goals) > n, timeout_s=3, what="the goal still re-sent")
    ccd.plan(3, [(0.125, 0.125), (0.375, 0.125)])
    while robot.thread.is_alive():
        ccd.plan(3, [(0.125, 0.125), (0.375, 0.125)], PlanReason.REFRESH)
        time.sleep(0.1)
    res = robot.join()
    assert res.arrived and [p[1] for p in res.plans] == [3]


def test_a_no_path_plan_stops_the_robot(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    robot = running(RobotClient(cfg, network.bus(), "r1", Goal(x=0.875, y=0.125), (0.125, 0.125)),
                    duration_s=10)
    wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
    ccd.plan(1, [], PlanReason.NO_PATH)
    wait_for_sync(lambda: robot.client.follower.plan_id == 1, timeout_s=3, what="the plan taken")
    robot.stop.set()
    res = robot.join()
    assert res.status == FollowerStatus.STOPPED_NO_PATH and not res.arrived
    assert res.plans[0][1:4] == [1, "no_path", 0]


def test_the_local_only_robot_plans_alone_and_applies_world_commands(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    operator = network.bus()
    client = RobotClient(cfg, network.bus(), "r1", Goal(x=0.875, y=0.125), (0.125, 0.125),
                         local_only=True, epoch=time.time())
    nav = client.navigation
    assert isinstance(nav, LocalOnlyNavigation)
    robot = running(client, duration_s=15)
    wait_for_sync(lambda: client.result.plans, timeout_s=5, what="its first own plan")
    # a wall across the bottom row, ahead of it: it must see it and go round
    wall = WorldCommand(op="add", id="wall", shape={"type": "rect", "min": [0.45, 0.0], "max": [0.5, 0.55]})
    operator.put(keys.world_commands, wall.to_bytes())
    operator.put(keys.world_commands, b'{"op": "remove"}')  # malformed: logged, dropped
    res = robot.join(20)
    assert nav.commands_applied == 1 and nav.world.active_ids == ["wall"]
    assert res.arrived and res.mode == "local_only"
    assert len(res.plans) >= 2 and {p[2] for p in res.plans} == {PlanReason.LOCAL_REPLAN}
    assert max(p[2] for p in res.trajectory) > 0.55  # round the wall's top end
    assert ccd.goals == []  # it never asks the CCD
    network.settle()
    assert ccd.poses  # but publishes its poses


# ---- which CCD (issue 11) -----------------------------------------------------------------------------


def test_ccd_following_takes_only_the_live_ccd_it_follows():
    from robot_client.ccd_navigation import CcdFollowing
    f = CcdFollowing()
    assert not f.accepts("a")  # no token yet
    f.token("a", True)
    f.token("evil", True)
    assert f.accepts("a") and f.followed == "a"
    assert not f.accepts("evil") and not f.accepts(None)
    assert f.token("a", False) and f.followed is None  # the followed CCD went away
    f.token("b", True)
    assert f.accepts("b") and f.ignored == 3


def test_plans_of_a_foreign_epoch_are_ignored(cfg, network, keys):
    ccd = FakeCcd(network, keys)
    client = RobotClient(cfg, network.bus(), "r1", Goal(x=0.9, y=0.1), (0.1, 0.1))
    run = Running(client, duration_s=5.0)
    try:
        wait_for_sync(lambda: ccd.goals, timeout_s=10.0, what="the goal")
        forged = PathMsg(plan_id=2**53, map_version=1, waypoints=[(0.1, 0.1), (0.1, 0.9)], cost=1.0,
                         reason=PlanReason.NEW_GOAL, stamp=time.time(), ccd_epoch="evil")
        ccd.path.put(forged.to_bytes())
        ccd.plan(1, [(0.1, 0.1), (0.9, 0.1)])
        wait_for_sync(lambda: client.follower.plan_id == 1, timeout_s=10.0, what="the real plan")
        time.sleep(0.2)
        assert client.follower.plan_id == 1 and client.navigation.following.ignored >= 1
    finally:
        run.close()


# ---- the lifecycle and the fleet's plans -----------------------------------------------------------


def refresh_for(ccd: FakeCcd, robot: Running, seconds: float, plan_id: int, waypoints, every=None) -> None:
    """Keep ``plan_id`` alive (the stale rule here is 0.3 s); ``every()`` runs each 0.1 s too."""
    t_end = time.monotonic() + seconds
    while robot.thread.is_alive() and time.monotonic() < t_end:
        ccd.plan(plan_id, waypoints, PlanReason.REFRESH)
        if every is not None:
            every()
        time.sleep(0.1)


START, GOAL_XY = (0.125, 0.125), (0.875, 0.125)


def test_on_no_path_the_robot_waits_stopped_and_drives_on_when_a_plan_comes(cfg, network, keys, running, caplog):
    ccd = FakeCcd(network, keys)
    with caplog.at_level(logging.WARNING, logger="robot_client"):
        robot = running(RobotClient(cfg, network.bus(), "r1", Goal(x=GOAL_XY[0], y=GOAL_XY[1]), START),
                        duration_s=15)
        wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
        ccd.plan(1, [], PlanReason.NO_PATH, detail="goal_lethal")
        refresh_for(ccd, robot, 1.0, 1, [])
    assert robot.thread.is_alive(), "the robot gave up on a no_path"
    assert robot.client.follower.status == FollowerStatus.STOPPED_NO_PATH
    assert "no path (goal_lethal): stopped, waiting for a newer plan" in caplog.text
    network.settle()
    assert {(p.x, p.y) for p in ccd.poses} == {START}  # stopped where it stood
    ccd.plan(2, [START, GOAL_XY], PlanReason.MAP_CHANGED)  # the path is there again
    refresh_for(ccd, robot, 10.0, 2, [START, GOAL_XY])
    res = robot.join()
    assert res.arrived and [p[1:3] for p in res.plans] == [[1, "no_path"], [2, "map_changed"]]


def test_a_plan_that_is_not_final_holds_the_robot_at_its_end_not_arrived(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    robot = running(RobotClient(cfg, network.bus(), "r1", Goal(x=GOAL_XY[0], y=GOAL_XY[1]), START),
                    duration_s=15)
    wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
    hold = [START, (0.5, 0.125)]
    ccd.plan(1, hold, PlanReason.WAIT, final=False, detail="r2")
    refresh_for(ccd, robot, 2.0, 1, hold)  # 0.375 m at up to 0.5 m/s: there, and waiting
    client = robot.client
    assert robot.thread.is_alive() and not client.result.arrived
    assert client.follower.status == FollowerStatus.HOLDING and client.result.status == "holding"
    assert abs(client.state.x - 0.5) <= cfg.robot.waypoint_tolerance_m and client.state.speed == 0.0
    ccd.plan(2, [(0.5, 0.125), GOAL_XY], PlanReason.MAP_CHANGED)  # released: to the goal
    refresh_for(ccd, robot, 10.0, 2, [(0.5, 0.125), GOAL_XY])
    res = robot.join()
    assert res.arrived and res.ended == "arrived" and [p[2] for p in res.plans] == ["wait", "map_changed"]


def test_a_cancelled_goal_stops_the_robot_and_is_not_asked_for_again(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    robot = running(RobotClient(cfg, network.bus(), "r1", Goal(x=GOAL_XY[0], y=GOAL_XY[1]), START),
                    duration_s=15)
    wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
    ccd.plan(1, [START, GOAL_XY])
    refresh_for(ccd, robot, 0.5, 1, [START, GOAL_XY])
    ccd.plan(2, [], PlanReason.CANCELLED, detail="goal cancelled")  # an operator cancelled it
    wait_for_sync(lambda: robot.client.follower.status == FollowerStatus.CANCELLED, timeout_s=3,
                  what="the cancellation taken")
    network.settle()
    n = len(ccd.goals)
    time.sleep(1.0)  # no keep-alive: stale after 0.3 s, yet there is no goal to ask for
    network.settle()
    assert len(ccd.goals) == n and robot.thread.is_alive()
    assert robot.client.state.speed == 0.0 and not robot.client.result.arrived


def test_it_keeps_clear_of_another_robot_in_its_way_and_drives_on_when_it_is_gone(cfg, network, keys, running):
    ccd = FakeCcd(network, keys)
    other = network.bus()
    robot = running(RobotClient(cfg, network.bus(), "r1", Goal(x=GOAL_XY[0], y=GOAL_XY[1]), START),
                    duration_s=15)
    wait_for_sync(lambda: ccd.goals, timeout_s=3, what="the goal")
    path = [START, GOAL_XY]
    ccd.plan(1, path)  # a plan through r2 (a CCD that has not heard of r2 yet)
    where = {"r2": (0.75, 0.125)}

    def r2_is_there() -> None:
        x, y = where["r2"]
        other.put(keys.robot_pose("r2"), Pose(x=x, y=y, stamp=time.time()).to_bytes())
        ccd.fleet(FleetRobot(id="r2", radius_m=0.1, phase=RobotPhase.JOINED, x=x, y=y))

    refresh_for(ccd, robot, 2.0, 1, path, every=r2_is_there)
    client = robot.client
    assert robot.thread.is_alive() and not client.result.arrived and client.result.keep_clear_stops == 1
    assert client.state.speed == 0.0 and client.follower.status == FollowerStatus.FOLLOWING
    need = cfg.robot.radius_m + 0.1 + cfg.fleet.guard_margin_m
    closest = min(abs(0.75 - t[1]) for t in client.result.trajectory)
    assert need <= closest < need + cfg.fleet.guard_lookahead_m  # it stopped short, in time
    where["r2"] = (0.75, 0.8)  # r2 drives out of the way
    refresh_for(ccd, robot, 10.0, 1, path, every=r2_is_there)
    res = robot.join()
    assert res.arrived and res.keep_clear_stops == 1


def test_the_cli_joins_with_its_radius_and_leaves_on_the_time_limit_and_on_sigint(cfg, network, keys, monkeypatch, capsys):
    from robot_client import cli
    from wsn_common.io.cli import SessionSpec

    monkeypatch.setattr(SessionSpec, "open", lambda self, net: network.bus())
    sigint_after: list[float] = []  # SIGINT / SIGTERM set the CLI's stop event: played by a timer

    def install_stop_signals(stop: threading.Event, extra=None) -> None:
        for delay_s in sigint_after:
            threading.Timer(delay_s, stop.set).start()
    monkeypatch.setattr(cli, "install_stop_signals", install_stop_signals)
    ccd = FakeCcd(network, keys)
    argv = ["run", "--config-json", json.dumps(SCENARIO), "--robot-id", "r1", "--start", "0.125,0.125",
            "--goal", "0.875,0.125", "--radius-m", "0.11"]
    assert cli.main(argv + ["--duration", "0.5"]) == 1  # no plan: the time limit
    network.settle()
    assert ccd.joins[0] == RobotDescription(radius_m=0.11, max_speed_mps=cfg.robot.max_speed_mps)
    lc = list(ccd.lifecycle)  # joined first (again with each goal re-sent), posed, left last, once
    assert lc[0] == "join" and "pose" in lc and lc[-1] == "leave" and lc.count("leave") == 1
    assert ccd.leaves == [RobotLeave(reason="time_limit")]
    assert "r1: idle, 0.00 m in 0.00 s, 0 plans" in capsys.readouterr().out  # the summary line as before
    sigint_after.append(0.5)
    assert cli.main(argv) == 1  # no --duration: only the stop event ends it
    network.settle()
    lc = ccd.lifecycle[len(lc):]
    assert lc[0] == "join" and "pose" in lc and lc[-1] == "leave" and lc.count("leave") == 1
    assert ccd.leaves[-1] == RobotLeave(reason="stopped")
    with pytest.raises(SystemExit) as e:
        cli.main(argv + ["--radius-m", "0"])
    assert e.value.code == 2 and "--radius-m 0.0" in capsys.readouterr().err
