"""The chaos soak's invariant checks, on hand-made samples (pure)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccd_server.tools import chaos_invariants as inv
from wsn_common.geometry import Grid

RECT = {"type": "rect", "min": [1.0, 1.0], "max": [2.0, 1.5]}


def test_shape_distance_for_each_shape():
    assert inv.shape_distance_m(RECT, 1.5, 1.2) == 0.0
    assert inv.shape_distance_m(RECT, 2.3, 1.2) == pytest.approx(0.3)
    assert inv.shape_distance_m(RECT, 2.3, 1.9) == pytest.approx(0.5)
    circle = {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}
    assert inv.shape_distance_m(circle, 2.0, 0.0) == pytest.approx(1.0)
    assert inv.shape_distance_m(circle, 0.5, 0.0) == 0.0
    tri = {"type": "polygon", "points": [[0, 0], [2, 0], [0, 2]]}
    assert inv.shape_distance_m(tri, 0.5, 0.5) == 0.0
    assert inv.shape_distance_m(tri, 2.0, 2.0) == pytest.approx(math.sqrt(2))
    with pytest.raises(ValueError):
        inv.shape_distance_m({"type": "blob"}, 0, 0)


def test_obstacle_contact_is_the_disc_not_the_centre():
    obs = {"box": RECT}
    assert inv.obstacle_contacts(0.0, {"r0": (2.1, 1.2)}, obs, 0.08) == []
    hit = inv.obstacle_contacts(1.0, {"r0": (2.05, 1.2)}, obs, 0.08)
    assert [v.kind for v in hit] == ["obstacle_contact"] and "r0" in hit[0].detail
    assert inv.obstacle_contacts(1.0, {"r0": (2.05, 1.2)}, obs, 0.08, tolerance_m=0.05) == []


def test_robot_contact_at_the_sum_of_radii():
    assert inv.robot_contacts(0.0, {"a": (0, 0), "b": (0.17, 0)}, 0.08) == []
    v = inv.robot_contacts(0.0, {"a": (0, 0), "b": (0.15, 0), "c": (3, 3)}, 0.08)
    assert len(v) == 1 and "a and b" in v[0].detail


def _drive(watch, t0, t1, v_mps, x0=0.0, dt=0.05):
    out, x, t = [], x0, t0
    while t < t1 - 1e-9:
        t += dt
        x += v_mps * dt
        out += watch.on_pose("r0", t, x, 0.0, t)
    return out, x


def test_stale_watch_moving_after_the_stale_period_plus_braking():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    ok, x = _drive(w, 0.0, 1.7, 0.5)  # within 1.0 + 0.5 + grace
    assert ok == []
    late, _ = _drive(w, 1.7, 2.1, 0.5, x)
    assert late and late[0].kind == "moving_without_plan"


def test_stale_watch_a_stopped_robot_is_fine_and_fresh_plans_extend():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    _drive(w, 0.0, 1.0, 0.5)
    w.on_plan(1.0, True)
    assert _drive(w, 1.0, 2.7, 0.5)[0] == []  # the refresh at 1.0 s holds it until 2.75 s
    assert _drive(w, 2.5, 5.0, 0.0)[0] == []  # standing still


def test_stale_watch_no_path_means_stop_now():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    w.on_plan(0.2, False)
    bad, _ = _drive(w, 0.2, 1.2, 0.5)
    assert bad and bad[0].t > 0.2 + 0.5 + 0.25 - 1e-9


def _judge(w, events):
    out = []
    for t, kind, _rid, what in inv.in_judging_order(events):
        if kind == "path":
            w.on_plan(t, what)
        else:
            out += w.on_pose("r0", what[0], what[1], 0.0, t)
    return out


def test_a_keep_alive_that_reaches_the_watcher_just_after_the_pose_it_caused_is_no_violation():
    """A resumed CCD's keep-alive and the robot's first pose after it, in one sampling batch,
    the pose first (other links): judged plans first, nothing to flag; a robot that moves with
    no plan in the batch is still flagged."""
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    assert _drive(w, 0.0, 3.0, 0.0)[0] == []  # standing, its plan stale from 1.0 s
    resume = [(3.051, "pose", "r0", (3.05, 0.0125)), (3.101, "pose", "r0", (3.10, 0.0375)),
              (3.102, "path", "r0", True)]
    assert _judge(w, resume) == []
    w2 = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w2.on_plan(0.0, True)
    _drive(w2, 0.0, 3.0, 0.0)
    bad = _judge(w2, resume[:2])
    assert bad and bad[0].kind == "moving_without_plan"


def test_stale_watch_after_the_ccd_is_back_waits_for_the_watchers_link():
    """A robot that drives on right after the CCD is resumed may have heard a keep-alive the
    watcher's link was not back for: not judged until the watcher hears the CCD again, and for
    relink_s (and braking time) after that, then again."""
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    _drive(w, 0.0, 3.0, 0.0)  # standing, its plan stale from 1.0 s
    w.ccd_back(3.0)
    w.link_seen(3.05)  # another robot's plan, heard 50 ms after the CCD came back
    deadline = 3.05 + w.relink_s + 0.5 + w.grace_s
    ok, x = _drive(w, 3.0, deadline - 0.06, 0.5)  # poses every 0.05 s, the last at 4.75
    assert ok == []
    late, _ = _drive(w, 4.75, 4.95, 0.5, x)
    assert late and late[0].kind == "moving_without_plan"


def test_stale_watch_is_blind_until_the_watcher_links_again():
    """The watcher heard nothing for seconds after the CCD came back (its own link did not
    return; CI, 2026-12-25): a robot driving on the CCD's plans is not judged until then, and
    once the watcher renews its session it is judged again, so a CCD that truly says nothing
    still has its moving robots caught."""
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    _drive(w, 0.0, 3.0, 0.0)
    w.ccd_back(3.0)
    ok, x = _drive(w, 3.0, 6.0, 0.5)  # far past the old relink_s window
    assert ok == []
    w.link_seen(6.0)  # renewed, and still no plan for this robot
    ok, x = _drive(w, 6.0, 6.0 + w.relink_s + 0.5 + w.grace_s - 0.01, 0.5, x)
    assert ok == []
    late, _ = _drive(w, 6.0 + w.relink_s + 0.5 + w.grace_s - 0.01, 8.0, 0.5, x)
    assert late and late[0].kind == "moving_without_plan"


def test_stale_watch_link_seen_without_a_ccd_back_changes_nothing():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    w.link_seen(1.0)
    ok, x = _drive(w, 0.0, 1.7, 0.5)
    assert ok == []
    late, _ = _drive(w, 1.7, 2.1, 0.5, x)
    assert late and late[0].kind == "moving_without_plan"


def test_stale_watch_before_a_first_plan_is_not_judged():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_leg_start(0.0)
    assert _drive(w, 0.0, 3.0, 0.5)[0] == []


def test_cone_masks_cover_the_cone_and_not_behind_it():
    g = Grid(1.0, 1.0, 0.25, 0.025)
    xs, ys = g.x_m, g.y_m
    masks = inv.cone_masks(xs, ys, np.array([0.5]), np.array([0.5]), np.array([0.0]),
                           np.array([np.pi / 2]), np.array([0.3]), 0.0)
    cover = np.zeros(g.shape, dtype=bool).ravel()
    cover[masks[0]] = True
    cover = cover.reshape(g.shape)
    r_in, c_in = g.point_index(0.7, 0.5)  # ahead, within range
    r_back, c_back = g.point_index(0.3, 0.5)  # behind
    r_far, c_far = g.point_index(0.95, 0.5)  # beyond range
    assert cover[r_in, c_in] and not cover[r_back, c_back] and not cover[r_far, c_far]


def test_unseen_safe_only_where_no_live_sensor_covers():
    safe = np.zeros((4, 4))
    masks = [np.array([0, 1]), np.array([2, 3])]
    safe.ravel()[[0, 3]] = 0.9
    assert inv.unseen_safe(0.0, safe, 0.5, masks, np.array([True, True])) == []
    v = inv.unseen_safe(0.0, safe, 0.5, masks, np.array([True, False]))
    assert len(v) == 1 and v[0].kind == "unseen_safe" and v[0].detail.startswith("1 raster points")
    safe.ravel()[10] = np.nan  # NaN is not safe
    assert len(inv.unseen_safe(0.0, safe, 0.5, masks, np.array([True, False]))) == 1


def test_downtime_certainly_dead_needs_the_grace_and_the_whole_query():
    d = inv.Downtime()
    d.down(10.0, "pause")
    grace = {"kill": 0.5, "pause": 1.5}
    assert not d.certainly_dead(11.0, 11.2, grace)  # within the lease
    assert d.certainly_dead(12.0, 12.1, grace)
    d.up(12.05)
    assert not d.certainly_dead(12.0, 12.1, grace)  # back before the reply
    assert not d.certainly_dead(13.0, 13.1, grace)


def test_missing_arrivals_after_the_last_fault():
    arr = {"a": [5.0, 30.0], "b": [5.0]}
    v = inv.missing_arrivals(100.0, 20.0, 40.0, ["a", "b"], arr)
    assert [x.detail.split()[0] for x in v] == ["b"]
    assert inv.missing_arrivals(100.0, 20.0, 5.0, ["a"], arr)[0].kind == "no_arrival"


def test_accounting_exact_at_rest():
    st = dict(readings_received=10, readings_applied=6, readings_filtered=1, readings_rejected=1,
              readings_dropped=2, readings_pending=0)
    assert inv.accounting(0.0, st) == []
    assert inv.accounting(0.0, {**st, "readings_received": 11})[0].kind == "accounting"
    assert inv.accounting(0.0, {**st, "readings_pending": 3})


def test_leaks_judged_after_warmup_only():
    steady = [(t, 40, 100.0) for t in range(0, 100, 5)]
    assert inv.leaks(0.0, "ccd", steady, 30.0, 32, 64.0) == []
    growing = [(t, 40 + t, 100.0 + 2 * t) for t in range(0, 100, 5)]
    kinds = sorted(v.kind for v in inv.leaks(0.0, "ccd", growing, 30.0, 32, 64.0))
    assert kinds == ["fd_leak", "rss_leak"]
    assert inv.leaks(0.0, "robot", growing[:3], 30.0, 1, 1.0) == []  # too short to judge


def test_orphans_only_same_command_line():
    seen = {10: "python -m a", 11: "python -m b"}
    assert [v.detail for v in inv.orphans(0.0, seen, {10: "python -m a", 11: "bash"})] == [
        "pid 10 still running: python -m a"]


def test_percentiles():
    assert inv.percentiles([]) == {"p50": None, "p95": None, "max": None}
    p = inv.percentiles([1.0, 2.0, 3.0, 4.0])
    assert p["p50"] == 2.5 and p["max"] == 4.0


def test_free_mask_and_reachable_see_a_sealing_wall():
    wall = {"type": "rect", "min": [2.4, 0.0], "max": [2.6, 5.0]}
    free = inv.free_mask(5.0, 5.0, 0.05, [wall], 0.1)
    assert not inv.reachable(free, 0.05, (1.0, 2.5), (4.0, 2.5))
    gap = {"type": "rect", "min": [2.4, 0.0], "max": [2.6, 4.5]}
    free = inv.free_mask(5.0, 5.0, 0.05, [gap], 0.1)
    assert inv.reachable(free, 0.05, (1.0, 2.5), (4.0, 2.5))
    assert not inv.reachable(free, 0.05, (2.5, 2.0), (4.0, 2.5))  # start inside the wall


def test_stale_watch_judges_a_late_delivered_pose_by_its_stamp():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    w.on_pose("r0", 1.0, 0.0, 0.0, 1.0)
    # stamped 1.1 s (still allowed to move), delivered 1 s late: not a violation
    assert w.on_pose("r0", 1.1, 0.05, 0.0, 2.1) == []
    for k in range(2, 9):  # poses every 0.1 s up to 1.8 s, delivered on time
        w.on_pose("r0", 1.0 + 0.1 * k, 0.05 * k, 0.0, 1.0 + 0.1 * k)
    assert w.on_pose("r0", 1.9, 0.45, 0.0, 1.9)[0].kind == "moving_without_plan"


def test_stale_watch_no_speed_across_a_stalled_loop():
    w = inv.StaleWatch(stale_s=1.0, brake_s=0.5)
    w.on_plan(0.0, True)
    w.on_pose("r0", 0.5, 0.0, 0.0, 0.5)
    # the next pose 3 s later, 0.1 m on: the move may have come before the plan went stale
    assert w.on_pose("r0", 3.5, 0.1, 0.0, 3.5) == [] and w.gaps_s == [3.0]
    # braking resumes with the loop: allowed for brake_s + grace after the stall
    assert w.on_pose("r0", 3.6, 0.15, 0.0, 3.6) == []
    x = 0.15
    for k in range(1, 8):
        x += 0.02
        found = w.on_pose("r0", 3.6 + 0.1 * k, x, 0.0, 3.6 + 0.1 * k)
    assert found and found[0].kind == "moving_without_plan"  # still moving 0.7 s after the stall
