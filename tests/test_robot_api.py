"""robot_client.api.RobotLink over MemoryNetwork, with the CCD played by the test.

The played CCD holds a liveliness token ``ccd/alive/{epoch}`` like the real one, records every
robot message in publication order (the memory network delivers in that order) and publishes
plans and fleets. Time is a fake clock, ticked by hand, except where the link's helper thread
runs (the callback and asyncio tests).
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from robot_client.api import RobotLink
from robot_client.ccd_navigation import LinkCore, PlanEvent
from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError
from wsn_common.io.memory_bus import MemoryNetwork
from wsn_common.protocol import (FleetRobot, FleetState, Goal, GoalCancel, Keys, PathMsg, PlanReason, Pose,
                                 RobotDescription, RobotLeave, RobotPhase)

from conftest import wait_for_sync

CFG = ScenarioConfig()  # robot.goal_resend_s 0.5, robot.stale_plan_s 1.0, ccd.robot_timeout_s 3.0
KEYS = Keys(CFG.network.prefix)
MODELS = {"join": RobotDescription, "goal": Goal, "cancel": GoalCancel, "leave": RobotLeave, "pose": Pose}


class Clock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class PlayedCcd:
    """Hears the robots' lifecycle messages and poses; sends plans and fleets."""

    def __init__(self, network: MemoryNetwork, epoch: str = "e1", clock=time.time) -> None:
        """``clock`` stamps its messages: a CCD's clock runs at the rate of the robot's (the
        robot counts a plan as sent when its stamp says, ``PlanOrder``)."""
        self.bus = network.bus()
        self.epoch = epoch
        self.clock = clock
        self.token = self.bus.token(KEYS.ccd_alive(epoch))
        self.heard: list[tuple[str, str, object]] = []  # (kind, robot id, message)
        self.alive: list[tuple[str, bool]] = []
        for kind, model in MODELS.items():
            self.bus.subscribe(f"{KEYS.prefix}/robots/*/{kind}",
                               lambda key, p, kind=kind, model=model: self.heard.append(
                                   (kind, KEYS.robot_of(key), model.from_bytes(p))))
        self.bus.liveliness_subscribe(KEYS.robot_alive_all, lambda key, a: self.alive.append((key, a)))

    def kinds(self, robot_id: str = "r1", *, poses: bool = False) -> list[str]:
        return [k for k, rid, _ in self.heard if rid == robot_id and (poses or k != "pose")]

    def of(self, kind: str, robot_id: str = "r1") -> list:
        return [m for k, rid, m in self.heard if k == kind and rid == robot_id]

    def plan(self, plan_id: int, waypoints=((0.5, 0.5), (1.5, 0.5)), reason=PlanReason.NEW_GOAL, *,
             final: bool = True, detail: str | None = None, epoch: str | None = None, robot_id: str = "r1") -> None:
        msg = PathMsg(plan_id=plan_id, map_version=1, waypoints=list(waypoints), cost=1.0, reason=reason,
                      stamp=self.clock(), detail=detail, final=final,
                      ccd_epoch=self.epoch if epoch is None else epoch)
        self.bus.put(KEYS.robot_path(robot_id), msg.to_bytes())

    def fleet(self, *robots: FleetRobot) -> None:
        self.bus.put(KEYS.ccd_fleet, FleetState(robots=list(robots), stamp=time.time(),
                                                ccd_epoch=self.epoch).to_bytes())

    def gone(self) -> None:
        self.bus.close()  # a killed CCD: its token goes


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def link(network, clock):
    made: list[RobotLink] = []

    def make(**kw) -> RobotLink:
        args = dict(robot_id="r1", radius_m=0.12, max_speed_mps=0.4, cfg=CFG, transport=network.bus(),
                    background=False, clock=clock)
        args.update(kw)
        lk = RobotLink.connect(**args)
        made.append(lk)
        return lk
    yield make
    for lk in made:
        lk.close()


def test_join_publishes_a_description_and_declares_the_token_leave_undoes_both(network, link):
    ccd = PlayedCcd(network)
    lk = link()
    network.settle()
    assert ccd.kinds() == ["join"] and ccd.of("join")[0] == RobotDescription(radius_m=0.12, max_speed_mps=0.4)
    assert ccd.alive == [(KEYS.robot_alive("r1"), True)]
    lk.publish_pose(0.5, 0.5, 0.3)
    lk.leave("shift over")
    network.settle()
    assert ccd.kinds(poses=True) == ["join", "pose", "leave"]
    assert ccd.of("pose")[0] == Pose(x=0.5, y=0.5, theta=0.3, stamp=1000.0)  # stamped by the link's clock
    assert ccd.of("leave") == [RobotLeave(reason="shift over")]
    assert ccd.alive[-1] == (KEYS.robot_alive("r1"), False)
    with pytest.raises(RuntimeError, match="join"):
        lk.publish_pose(0.5, 0.5)  # a pose after leave would be a robot that came back
    lk.join()  # and it may come back on purpose
    network.settle()
    assert ccd.kinds()[-1] == "join" and ccd.alive[-1] == (KEYS.robot_alive("r1"), True)


def test_goals_and_cancels_are_valid_messages_and_bad_input_is_a_config_error(network, link):
    ccd = PlayedCcd(network)
    lk = link()
    assert lk.set_goal(cell=4) == Goal(cell=4)
    lk.set_goal(x=1.25, y=0.5)
    lk.cancel_goal("operator says so")
    network.settle()
    # the description goes with every goal: a lost join must not leave the CCD planning a wrong footprint
    assert ccd.kinds() == ["join", "join", "goal", "join", "goal", "cancel"]
    assert ccd.of("goal") == [Goal(cell=4), Goal(x=1.25, y=0.5)]
    assert ccd.of("cancel") == [GoalCancel(reason="operator says so")]
    for bad in (dict(), dict(cell=4, x=1.0, y=1.0), dict(x=1.0), dict(cell=0)):
        with pytest.raises(ConfigError, match="set_goal"):
            lk.set_goal(**bad)
    with pytest.raises(ConfigError, match="radius_m"):
        link(robot_id="r2", radius_m=0.0)
    with pytest.raises(ConfigError, match="robot_id"):
        link(robot_id="r/2")


def test_plans_come_out_of_tick_and_the_iterator_keep_alives_and_late_or_foreign_plans_do_not(network, link, clock):
    ccd = PlayedCcd(network)
    lk = link()
    lk.set_goal(cell=4)
    ccd.plan(5, detail=None)
    network.settle()
    (ev,) = lk.tick()
    assert isinstance(ev, PlanEvent) and ev.plan_id == 5 and ev.reason == PlanReason.NEW_GOAL
    assert ev.waypoints == ((0.5, 0.5), (1.5, 0.5)) and ev.points.shape == (2, 2) and ev.final
    assert ev.ccd_epoch == "e1" and ev.received_s == clock.t and not ev.stop
    assert lk.following.followed == "e1" and lk.current_plan == ev
    ccd.plan(5, reason=PlanReason.REFRESH)  # a keep-alive
    ccd.plan(4, reason=PlanReason.MAP_CHANGED)  # late
    ccd.plan(9, epoch="ghost")  # no such CCD token
    ccd.plan(6, [(1.0, 0.5)], PlanReason.WAIT, final=False, detail="r2")
    network.settle()
    got = list(lk.plans(timeout_s=0.2))  # the iterator starts with the current plan
    assert [(p.plan_id, p.reason, p.final) for p in got] == [(5, "new_goal", True), (6, "wait", False)]
    assert got[1].detail == "r2"
    assert lk.core.late == 1 and lk.following.ignored == 1
    ccd.plan(7, [], PlanReason.NO_PATH, detail="unreachable")
    network.settle()
    clock.t += 0.1
    t0 = time.monotonic()
    (no_path,) = list(lk.plans(timeout_s=0.3))  # plans()'s queue keeps what came in between
    assert time.monotonic() - t0 >= 0.29  # it waited out its time for more
    assert no_path.stop and no_path.detail == "unreachable"
    assert list(lk.plans(timeout_s=0)) == []


def test_plans_reach_an_on_plan_callback_on_the_helper_thread(network, link):
    ccd = PlayedCcd(network)
    lk = link()
    got: list[tuple[int, str]] = []
    unregister = lk.on_plan(lambda p: got.append((p.plan_id, threading.current_thread().name)))
    ccd.plan(1)
    wait_for_sync(lambda: got, timeout_s=3, what="the callback")
    assert got == [(1, "robot-link-r1")]
    unregister()
    ccd.plan(2)
    wait_for_sync(lambda: lk.current_plan and lk.current_plan.plan_id == 2, timeout_s=3, what="plan 2 taken")
    assert len(got) == 1


async def test_plans_reach_an_async_iterator(network, link):
    ccd = PlayedCcd(network)
    lk = link(clock=time.time)
    ccd.plan(1)
    plans = lk.aplans()
    first = await asyncio.wait_for(anext(plans), 3)
    assert first.plan_id == 1
    ccd.plan(2, [(0.5, 0.5), (0.5, 1.5)], PlanReason.MAP_CHANGED)
    second = await asyncio.wait_for(anext(plans), 3)
    assert (second.plan_id, second.reason, second.waypoints[-1]) == (2, "map_changed", (0.5, 1.5))
    other = lk.aplans()  # a second iterator starts with the current plan
    assert (await asyncio.wait_for(anext(other), 3)).plan_id == 2
    await asyncio.get_running_loop().run_in_executor(None, lk.close)
    with pytest.raises(StopAsyncIteration):
        await asyncio.wait_for(anext(plans), 3)  # the link closed: iteration ends


def test_a_new_ccd_hears_join_and_goal_at_once_after_the_followed_one_went(network, link, clock):
    old = PlayedCcd(network, epoch="old")
    lk = link()
    lk.set_goal(cell=4)
    old.plan(1_000)
    network.settle()
    assert [p.plan_id for p in lk.tick()] == [1_000]
    watcher = PlayedCcd(network, epoch="watcher")  # hears everything from now on
    old.gone()
    network.settle()
    clock.t += 0.1
    lk.tick()  # the followed CCD went: tell whoever comes next, at once
    network.settle()
    assert watcher.kinds() == ["join", "goal"]
    assert lk.following.followed is None
    clock.t += 0.1
    lk.tick()
    network.settle()
    assert watcher.kinds() == ["join", "goal"]  # not again within robot.goal_resend_s ...
    new = PlayedCcd(network, epoch="new")
    network.settle()
    clock.t += 0.1
    lk.tick()  # ... unless a CCD token appears: at once
    network.settle()
    assert new.kinds() == ["join", "goal"] and new.of("join")[0].radius_m == 0.12
    new.plan(1)  # a lower id of another epoch: a new plan
    network.settle()
    assert [(p.plan_id, p.ccd_epoch) for p in lk.tick()] == [(1, "new")]
    assert lk.following.followed == "new"


def _following_plan_1(network, link, clock):
    """A link with a goal that took plan 1 of a CCD stamping by ``clock``; and the clock's time then."""
    ccd = PlayedCcd(network, clock=clock)
    lk = link()
    t0 = clock.t
    lk.set_goal(x=1.5, y=0.5)
    ccd.plan(1)
    network.settle()
    lk.tick()
    return ccd, lk, t0


def test_stale_plans_bring_the_goal_back_at_most_every_goal_resend_s(network, link, clock):
    ccd, lk, t0 = _following_plan_1(network, link, clock)
    sent_at = []
    for k in range(1, 31):  # 3 s in steps of 0.1 s, no keep-alive
        clock.t = t0 + k / 10
        n = len(ccd.of("goal"))
        lk.tick()
        network.settle()
        if len(ccd.of("goal")) > n:
            sent_at.append(round(clock.t - t0, 3))
    assert sent_at == [1.1, 1.6, 2.1, 2.6]  # stale after robot.stale_plan_s, then every 0.5 s
    assert lk.core.resends == {"stale": 4}
    ccd.plan(1, reason=PlanReason.REFRESH)  # the CCD answers again
    network.settle()
    lk.tick()
    n = len(ccd.of("goal"))
    for k in range(31, 40):
        clock.t = t0 + k / 10
        ccd.plan(1, reason=PlanReason.REFRESH)
        network.settle()
        lk.tick()
    network.settle()
    assert len(ccd.of("goal")) == n  # fresh plans: no goal


def test_a_keep_alive_sent_before_a_silence_does_not_revive_a_stale_plan(network, link, clock):
    """A CCD paused by its host delivers what it had queued when it resumes: a keep-alive
    stamped before the pause, arriving after the plan went stale, leaves it stale (the robot
    stays stopped); the resumed CCD's own keep-alive makes it valid again."""
    ccd, lk, t0 = _following_plan_1(network, link, clock)
    queued = clock.t  # the CCD queues a keep-alive here, then is paused
    clock.t = t0 + 1.5
    lk.tick()
    assert lk.plan_stale()
    msg = PathMsg(plan_id=1, map_version=1, waypoints=[(0.5, 0.5), (1.5, 0.5)], cost=1.0,
                  reason=PlanReason.REFRESH, stamp=queued, ccd_epoch=ccd.epoch)
    ccd.bus.put(KEYS.robot_path("r1"), msg.to_bytes())  # delivered on resume, 1.5 s old
    network.settle()
    lk.tick()
    assert lk.plan_stale()
    ccd.plan(1, reason=PlanReason.REFRESH)  # the resumed CCD's own
    network.settle()
    lk.tick()
    assert not lk.plan_stale()


def test_without_a_goal_the_join_is_repeated_until_the_fleet_lists_the_robot(network, link, clock):
    ccd = PlayedCcd(network)
    lk = link()
    network.settle()
    lk.tick()
    for k in range(1, 11):
        clock.t += 0.1
        lk.tick()
    network.settle()
    # the join, again at once for the CCD token then seen (it may be new), then every 0.5 s
    assert len(ccd.of("join")) == 4
    ccd.fleet(FleetRobot(id="r1", radius_m=0.12, phase=RobotPhase.JOINED, x=0.5, y=0.5))
    network.settle()
    for k in range(10):
        clock.t += 0.1
        lk.tick()
    network.settle()
    assert len(ccd.of("join")) == 4 and lk.fleet is not None and lk.core.resends == {"not_in_fleet": 3}


def test_a_cancelled_plan_drops_the_goal_unless_a_goal_was_set_since(network, link, clock):
    ccd = PlayedCcd(network)
    lk = link()
    lk.set_goal(cell=4)
    ccd.plan(1)
    network.settle()
    lk.tick()
    lk.set_goal(cell=5)  # a new goal: a cancellation still on its way is of the old one
    ccd.plan(2, [], PlanReason.CANCELLED, detail="goal cancelled")
    network.settle()
    assert lk.tick()[0].reason == PlanReason.CANCELLED and lk.core.goal == Goal(cell=5)
    ccd.plan(3)  # the CCD's answer to cell 5 ...
    ccd.plan(4, [], PlanReason.CANCELLED)  # ... then an operator cancels it
    network.settle()
    assert [p.plan_id for p in lk.tick()] == [3, 4] and lk.core.goal is None
    ccd.gone()
    network.settle()
    clock.t += 0.1
    lk.tick()
    network.settle()
    n = len(ccd.of("goal"))
    watcher = PlayedCcd(network, epoch="e2")
    network.settle()
    clock.t += 0.1
    lk.tick()
    network.settle()
    assert watcher.kinds() == ["join"] and len(ccd.of("goal")) == n  # a new CCD hears no cancelled goal


def test_other_robots_discs_from_their_poses_and_the_fleet_for_keep_clear(network, link, clock):
    ccd = PlayedCcd(network)
    lk = link()
    other = network.bus()
    other.put(KEYS.robot_pose("r2"), Pose(x=1.0, y=0.5, stamp=0.0).to_bytes())
    other.put(KEYS.robot_pose("r3"), Pose(x=2.0, y=2.0, stamp=0.0).to_bytes())
    lk.publish_pose(0.5, 0.5)  # its own pose comes back on robots/*/pose: not another robot
    ccd.fleet(FleetRobot(id="r2", radius_m=0.2, phase=RobotPhase.MOVING, x=0.9, y=0.5),
              FleetRobot(id="r4", radius_m=0.1, phase=RobotPhase.ARRIVED, x=3.0, y=3.0),
              FleetRobot(id="r1", radius_m=0.12, phase=RobotPhase.JOINED))
    network.settle()
    lk.tick()
    discs = {d.robot_id: d for d in lk.others()}
    assert set(discs) == {"r2", "r3", "r4"}
    assert (discs["r2"].x, discs["r2"].radius_m) == (1.0, 0.2)  # its pose, the fleet's radius
    assert discs["r3"].radius_m == CFG.robot.radius_m  # not in the fleet: the default radius
    assert (discs["r4"].x, discs["r4"].y) == (3.0, 3.0)  # no pose heard: where the fleet says
    # driving at r2: 0.12 + 0.2 + guard margin; r2's disc begins 0.5 - 0.32 m ahead
    assert lk.keep_clear(0.5, 0.5, [(0.5, 0.5), (1.5, 0.5)], 1).robot_id == "r2"
    assert lk.keep_clear(0.5, 0.5, [(0.5, 0.5), (0.0, 0.5)], 1) is None  # driving away
    clock.t += CFG.ccd.robot_timeout_s + 0.1
    other.put(KEYS.robot_pose("r3"), Pose(x=2.0, y=2.0, stamp=0.0).to_bytes())
    network.settle()
    assert {d.robot_id for d in lk.others()} == {"r3"}  # r2 silent too long, the fleet too old


def test_the_pure_core_needs_no_transport():
    core = LinkCore("r1", CFG, RobotDescription(radius_m=0.1))
    assert core.due(0.0) == []  # not joined: nothing to say
    assert core.join(0.0) == [RobotDescription(radius_m=0.1)]
    core.on_token("e1", True, 0.1)
    assert core.wanted(0.1) == "not_in_fleet" and core.due(0.1) == [RobotDescription(radius_m=0.1)]
    assert core.set_goal(Goal(cell=3), 0.2) == [RobotDescription(radius_m=0.1), Goal(cell=3)]
    assert core.due(0.3) == []  # within robot.goal_resend_s of the last
    assert core.due(0.75) == [RobotDescription(radius_m=0.1), Goal(cell=3)] and core.resends["no_ccd"] == 1
    assert core.leave("bye") == [RobotLeave(reason="bye")] and core.due(5.0) == []
