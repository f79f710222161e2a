"""RobotBodies (pure): each robot's simulated radius and presence, time only as arguments."""

from __future__ import annotations

import pytest

from sensor_nodes.robots import Departure, Placed, RadiusSource, Removed, RobotBodies
from wsn_common.config import config_from_dict
from wsn_common.protocol import FleetRobot, FleetState, RobotPhase

CONFIG_R = 0.0125
CAP_R = 0.5
TIMEOUT_S = 3.0


@pytest.fixture
def bodies() -> RobotBodies:
    return RobotBodies(default_radius_m=CONFIG_R, max_radius_m=CAP_R, timeout_s=TIMEOUT_S)


def fleet(epoch: str | None, stamp: float, **radii: float) -> FleetState:
    return FleetState(robots=[FleetRobot(id=rid, radius_m=r, phase=RobotPhase.MOVING) for rid, r in radii.items()],
                      stamp=stamp, ccd_epoch=epoch)


def radius(bodies: RobotBodies, rid: str) -> float:
    return bodies.placed()[rid][2]


def test_from_config_takes_the_radius_cap_and_timeout_of_the_scenario():
    cfg = config_from_dict({"robot": {"radius_m": 0.03}, "ccd": {"max_robot_radius_m": 0.2, "robot_timeout_s": 1.5}})
    b = RobotBodies.from_config(cfg)
    assert (b.default_radius_m, b.max_radius_m, b.timeout_s) == (0.03, 0.2, 1.5)


# ---- radius --------------------------------------------------------------------------------------

def test_a_robot_that_declares_nothing_has_the_config_radius(bodies):
    (change,) = bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert change == Placed("r1", 0.5, 0.5, CONFIG_R, RadiusSource.CONFIG, arrived=True)
    assert bodies.placed() == {"r1": (0.5, 0.5, CONFIG_R)}


def test_a_join_before_the_first_pose_gives_the_declared_radius_at_arrival(bodies):
    assert bodies.declare("r1", 0.08, new_session=True) == []  # not in the world yet
    (change,) = bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert change.radius_m == 0.08 and change.source == RadiusSource.DECLARED and change.arrived


def test_a_declaration_after_arrival_resizes_the_disc(bodies):
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    (change,) = bodies.declare("r1", 0.08)  # e.g. a goal's radius_m
    assert change == Placed("r1", 0.5, 0.5, 0.08, RadiusSource.DECLARED, resized=True)
    assert bodies.declare("r1", 0.08) == []  # the same again changes nothing
    (move,) = bodies.pose("r1", 0.6, 0.5, stamp=2.0, now=10.1)
    assert move == Placed("r1", 0.6, 0.5, 0.08, RadiusSource.DECLARED)


def test_the_newest_declaration_wins(bodies):
    bodies.declare("r1", 0.08, new_session=True)
    bodies.declare("r1", 0.05)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert radius(bodies, "r1") == 0.05


def test_a_radius_above_the_cap_is_ignored_not_capped(bodies):
    bodies.declare("r1", 0.08, new_session=True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert bodies.declare("r1", CAP_R + 0.01) is None  # refused: the CCD refuses it too
    assert radius(bodies, "r1") == 0.08  # the previous declaration stands, no disc of CAP_R
    assert bodies.declare("r2", 9.0, new_session=True) is None
    bodies.pose("r2", 0.2, 0.2, stamp=1.0, now=10.0)
    assert radius(bodies, "r2") == CONFIG_R
    assert bodies.declare("r2", CAP_R) == [Placed("r2", 0.2, 0.2, CAP_R, RadiusSource.DECLARED, resized=True)]


def test_the_live_ccds_radius_overrides_the_declaration(bodies):
    bodies.ccd_token("ccdA", True)
    bodies.declare("r1", 0.05, new_session=True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    (change,) = bodies.fleet(fleet("ccdA", 100.0, r1=0.08))
    assert change == Placed("r1", 0.5, 0.5, 0.08, RadiusSource.CCD, resized=True)
    bodies.declare("r1", 0.03)  # a later declaration does not beat the CCD
    assert radius(bodies, "r1") == 0.08
    assert bodies.radius_of("r1") == (0.08, RadiusSource.CCD)
    assert bodies.fleet_epoch == "ccdA"


def test_a_fleet_state_of_no_live_ccd_is_not_followed(bodies):
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert bodies.fleet(fleet("evil", 100.0, r1=0.4)) is None
    assert bodies.fleet(fleet(None, 100.0, r1=0.4)) is None
    assert radius(bodies, "r1") == CONFIG_R and bodies.fleet_epoch is None


def test_an_older_fleet_state_of_the_followed_ccd_is_not_followed(bodies):
    bodies.ccd_token("ccdA", True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.fleet(fleet("ccdA", 100.0, r1=0.08))
    assert bodies.fleet(fleet("ccdA", 99.0, r1=0.05)) is None  # overtaken by the newer one
    assert radius(bodies, "r1") == 0.08
    assert bodies.fleet(fleet("ccdA", 101.0, r1=0.06)) == [
        Placed("r1", 0.5, 0.5, 0.06, RadiusSource.CCD, resized=True)]


def test_absence_from_the_fleet_does_not_remove_a_robot(bodies):
    bodies.ccd_token("ccdA", True)
    bodies.declare("r1", 0.05, new_session=True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.fleet(fleet("ccdA", 100.0, r1=0.08))
    # a restarted CCD knows no robots at first: the robot stays, with its declaration
    bodies.ccd_token("ccdB", True)
    changes = bodies.fleet(fleet("ccdB", 200.0))
    assert changes == [Placed("r1", 0.5, 0.5, 0.05, RadiusSource.DECLARED, resized=True)]
    assert not any(isinstance(c, Removed) for c in changes)
    assert "r1" in bodies.placed() and bodies.fleet_epoch == "ccdB"


def test_the_followed_ccd_going_drops_its_radii(bodies):
    bodies.ccd_token("ccdA", True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.fleet(fleet("ccdA", 100.0, r1=0.08))
    assert bodies.ccd_token("other", False) == []  # not the one followed
    assert bodies.ccd_token("ccdA", False) == [Placed("r1", 0.5, 0.5, CONFIG_R, RadiusSource.CONFIG, resized=True)]
    assert bodies.fleet_epoch is None and "r1" in bodies.placed()
    assert bodies.fleet(fleet("ccdA", 101.0, r1=0.08)) is None  # its token is gone


# ---- departure -----------------------------------------------------------------------------------

def test_a_leave_removes_the_robot_and_its_declaration(bodies):
    bodies.declare("r1", 0.08, new_session=True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert bodies.left("r1") == [Removed("r1", Departure.LEFT)]
    assert bodies.placed() == {}
    assert bodies.left("r1") == [] and bodies.left("never-seen") == []
    assert bodies.radius_of("r1") == (CONFIG_R, RadiusSource.CONFIG)


def test_a_new_pose_after_leaving_is_a_new_arrival(bodies):
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.left("r1")
    (change,) = bodies.pose("r1", 0.3, 0.3, stamp=5.0, now=14.0)
    assert change.arrived and change.radius_m == CONFIG_R
    assert bodies.placed() == {"r1": (0.3, 0.3, CONFIG_R)}


def test_a_late_pose_of_the_session_that_left_does_not_bring_a_ghost_back(bodies):
    bodies.pose("r1", 0.5, 0.5, stamp=2.0, now=10.0)
    bodies.pose("r1", 0.6, 0.5, stamp=1.5, now=10.0)  # out of order, still taken while present
    bodies.left("r1")
    assert bodies.pose("r1", 0.6, 0.5, stamp=2.0, now=10.1) == []  # a duplicate of the newest
    assert bodies.pose("r1", 0.6, 0.5, stamp=1.0, now=10.1) == []
    assert bodies.placed() == {}
    # a join starts a new session: its poses count even if its clock is behind the old one's
    bodies.declare("r1", 0.08, new_session=True)
    (change,) = bodies.pose("r1", 0.2, 0.2, stamp=0.5, now=10.2)
    assert change.arrived and change.radius_m == 0.08


def test_the_token_going_removes_the_robot(bodies):
    bodies.token("r1", True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert bodies.token("r1", False) == [Removed("r1", Departure.TOKEN_LOST)]
    assert bodies.placed() == {}
    assert bodies.token("r1", False) == []  # gone already


def test_a_token_never_seen_cannot_be_lost(bodies):
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert bodies.token("r1", False) == []
    assert "r1" in bodies.placed()


def test_a_token_reappearing_lifts_the_revival_guard(bodies):
    bodies.token("r1", True)
    bodies.pose("r1", 0.5, 0.5, stamp=5.0, now=10.0)
    bodies.token("r1", False)
    bodies.token("r1", True)  # the robot reconnects (a new session, clock behind)
    (change,) = bodies.pose("r1", 0.5, 0.5, stamp=4.0, now=11.0)
    assert change.arrived


def test_silence_removes_a_plain_client_after_the_timeout(bodies):
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.pose("r2", 0.2, 0.2, stamp=1.0, now=10.0)
    bodies.pose("r2", 0.2, 0.3, stamp=2.0, now=12.0)
    assert bodies.expire(10.0 + TIMEOUT_S) == []  # not longer than the timeout yet
    assert bodies.expire(10.0 + TIMEOUT_S + 0.01) == [Removed("r1", Departure.SILENT)]
    assert set(bodies.placed()) == {"r2"}
    assert bodies.expire(12.0 + TIMEOUT_S + 0.01) == [Removed("r2", Departure.SILENT)]
    assert bodies.expire(100.0) == []


def test_silence_does_not_remove_a_robot_whose_token_is_alive(bodies):
    bodies.token("r1", True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert bodies.expire(10.0 + 10 * TIMEOUT_S) == []
    assert bodies.token("r1", False) == [Removed("r1", Departure.TOKEN_LOST)]


def test_a_silent_robot_that_speaks_again_is_a_new_arrival(bodies):
    bodies.declare("r1", 0.08, new_session=True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.expire(20.0)
    (change,) = bodies.pose("r1", 0.5, 0.6, stamp=11.0, now=21.0)
    assert change.arrived and change.radius_m == CONFIG_R  # the declaration left with it


def test_a_departed_robot_stays_out_of_fleet_resizes(bodies):
    bodies.ccd_token("ccdA", True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    bodies.left("r1")
    assert bodies.fleet(fleet("ccdA", 100.0, r1=0.08)) == []  # the CCD's lag does not revive it
    assert bodies.placed() == {}


def test_robots_not_in_the_world_are_bounded(bodies):
    for i in range(RobotBodies.MAX_ABSENT + 50):
        bodies.declare(f"ghost{i}", 0.05, new_session=True)
    bodies.pose("r1", 0.5, 0.5, stamp=1.0, now=10.0)
    assert len(bodies._robots) == RobotBodies.MAX_ABSENT + 1
    assert bodies.radius_of("ghost0")[1] == RadiusSource.CONFIG  # the oldest were forgotten
    assert bodies.radius_of(f"ghost{RobotBodies.MAX_ABSENT + 49}")[1] == RadiusSource.DECLARED
    assert "r1" in bodies.placed()  # a robot in the world is never pruned


def test_declared_tells_the_taken_declaration(bodies):
    assert bodies.declared("r1") is None
    bodies.declare("r1", 0.08, new_session=True)
    bodies.declare("r1", 0.9)  # refused
    assert bodies.declared("r1") == 0.08


def test_a_robot_drives_on_between_its_poses():
    b = RobotBodies(default_radius_m=CONFIG_R, max_radius_m=CAP_R, timeout_s=TIMEOUT_S,
                    motion_horizon_s=0.25, max_speed_mps=2.0)
    b.pose("r1", 1.0, 1.0, stamp=10.0, now=10.0)
    assert b.driven_on(10.04)["r1"][:2] == (1.0, 1.0)  # one pose: standing
    b.pose("r1", 1.05, 1.0, stamp=10.05, now=10.05)
    x, y, r = b.driven_on(10.09)["r1"]
    assert x == pytest.approx(1.09) and y == 1.0 and r == CONFIG_R
    assert b.driven_on(11.0)["r1"][0] == pytest.approx(1.3)  # at most the horizon on
    assert b.placed()["r1"][:2] == (1.05, 1.0)  # where it said it is


def test_without_a_horizon_a_robot_stands_at_its_pose(bodies):
    bodies.pose("r1", 1.0, 1.0, stamp=10.0, now=10.0)
    bodies.pose("r1", 1.05, 1.0, stamp=10.05, now=10.05)
    assert bodies.driven_on(10.09)["r1"][:2] == (1.05, 1.0)


def test_a_robot_that_comes_back_does_not_drive_on_from_its_old_session(bodies):
    b = RobotBodies(default_radius_m=CONFIG_R, max_radius_m=CAP_R, timeout_s=TIMEOUT_S,
                    motion_horizon_s=0.25, max_speed_mps=2.0)
    b.pose("r1", 1.0, 1.0, stamp=10.0, now=10.0)
    b.pose("r1", 1.05, 1.0, stamp=10.05, now=10.05)
    b.left("r1")
    b.pose("r1", 1.1, 1.0, stamp=10.1, now=10.1)  # a new arrival 50 ms on
    assert b.driven_on(10.2)["r1"][:2] == (1.1, 1.0)
