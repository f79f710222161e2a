"""A burst of poses drained at once: only each robot's newest pose that will be taken reaches
the navigation (``NavService._superseded_poses``); refused and malformed ones are still counted,
and every other message keeps its place."""

from __future__ import annotations

import time

from ccd_server.service.nav_service import GoalArrived, NavService, PoseArrived
from wsn_common.config import config_from_dict
from wsn_common.protocol import Keys, Pose


def _service() -> NavService:
    """Only what ``_superseded_poses`` reads: the keys and the navigator's pose refusal."""
    from ccd_server.planning.navigation import Navigator
    from wsn_common.geometry import Grid

    cfg = config_from_dict({})
    svc = NavService.__new__(NavService)

    svc.keys = Keys(cfg.network.prefix)
    svc.nav = Navigator(cfg, Grid.from_config(cfg.area))
    return svc


def _pose(rid: str, x: float, stamp: float) -> PoseArrived:
    return PoseArrived(Keys().robot_pose(rid), Pose(x=x, y=0.5, stamp=stamp).to_bytes())


def test_only_the_newest_taken_pose_of_each_robot_in_a_burst_is_applied():
    svc = _service()
    now = time.time()
    a1, a2, a3 = _pose("a", 0.1, now), _pose("a", 0.2, now), _pose("a", 0.3, now)
    b1 = _pose("b", 0.4, now)
    goal = GoalArrived(Keys().robot_goal("a"), b"{}")
    assert svc._superseded_poses([a1, b1, goal, a2, a3], now) == {0, 3}
    assert svc._superseded_poses([a1, goal, b1], now) == set()  # no robot twice: nothing to skip
    assert svc._superseded_poses([], now) == set()


def test_a_refused_or_malformed_later_pose_supersedes_nothing():
    svc = _service()
    now = time.time()
    good = _pose("a", 0.1, now)
    future = _pose("a", 0.2, now + 10)  # refused: bad_stamp (counted by _on_messages)
    junk = PoseArrived(Keys().robot_pose("a"), b"{not json")
    assert svc._superseded_poses([good, future, junk], now) == set()
    assert svc._superseded_poses([future, good], now) == set()  # the refused one is still counted
    assert svc._superseded_poses([good, future, _pose("a", 0.3, now)], now) == {0}
