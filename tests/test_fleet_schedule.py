"""Velocity tuning of one robot along its path against reservations (ccd_server.fleet.schedule)."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.fleet.schedule import (ReservationTable, arc_lengths, blockers, conflicts, prefix, stationary,
                                       tune, working_path)
from wsn_common.errors import PlanningError

R = 0.08
SPEED = 0.5
STEP = 0.1
H = 80
MARGIN = 0.06


def _line(a: tuple[float, float], b: tuple[float, float], n: int = H + 1, t0: int = 0) -> np.ndarray:
    """A schedule moving from a to b at constant speed over n - 1 steps, starting at step t0."""
    f = np.clip((np.arange(n) - t0) / max(n - 1 - t0, 1), 0.0, 1.0)[:, None]
    return np.asarray(a, dtype=float) * (1 - f) + np.asarray(b, dtype=float) * f


def _separations(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distances at every step and half-step of two schedules."""
    d_steps = np.hypot(*(x - y).T)
    d_half = np.hypot(*(0.5 * (x[1:] + x[:-1]) - 0.5 * (y[1:] + y[:-1])).T)
    return np.concatenate([d_steps, d_half])


def test_free_robot_drives_straight_at_top_speed() -> None:
    path = np.array([[1.0, 1.0], [2.5, 1.0], [2.5, 2.53]])  # 3.03 m: not a whole number of steps
    prof = tune(path, R, SPEED, STEP, ReservationTable(H), MARGIN)
    length = 1.5 + 1.53
    assert prof.feasible and not prof.waits and prof.reaches_end
    arrival = int(np.argmax(prof.s_m >= length - 1e-9))
    assert arrival == int(np.ceil(length / (SPEED * STEP)))  # 61 steps
    np.testing.assert_allclose(prof.s_m[:arrival], np.arange(arrival) * SPEED * STEP)
    np.testing.assert_allclose(prof.xy[-1], path[-1])
    steps = np.hypot(*np.diff(prof.xy, axis=0).T)
    assert steps.max() <= SPEED * STEP + 1e-9
    np.testing.assert_allclose(prof.hold_path(), path)


def test_crossing_robot_waits_and_keeps_separation() -> None:
    table = ReservationTable(H)
    other = _line((1.5, -1.5), (1.5, 2.5))  # crosses our path at x = 1.5 at t = 3 s
    table.add("other", other, R)
    path = np.array([[0.0, 0.0], [4.0, 0.0]])  # alone, we would be at x = 1.5 at t = 3 s
    prof = tune(path, R, SPEED, STEP, table, MARGIN)
    assert prof.feasible
    assert prof.waits, "it has to let the crossing robot through"
    d = _separations(prof.xy, other)
    assert d.min() >= 2 * R + MARGIN - 1e-9
    free = tune(path, R, SPEED, STEP, ReservationTable(H), MARGIN)
    assert _separations(free.xy, other).min() < 2 * R + MARGIN  # the crossing does matter
    assert prof.s_m[-1] > 1.5 + 2 * R + MARGIN  # it crossed after the other robot passed
    assert 0.0 < prof.hold_s_m < 1.5
    hold = prof.hold_path()
    np.testing.assert_allclose(hold[-1], [prof.hold_s_m, 0.0])
    assert blockers(path, R, SPEED, STEP, table, MARGIN) == ("other",)
    assert conflicts(prof.xy, R, table, MARGIN) == []


def test_choice_matches_brute_force() -> None:
    """On a small instance every stay/advance sequence is tried: the tuner's schedule has the most
    progress, then the earliest arrival there, then advances earliest."""
    n = 12
    table = ReservationTable(n)
    other = _line((0.25, -0.3), (0.25, 0.3), n + 1)
    table.add("other", other, R)
    path = np.array([[0.0, 0.0], [0.4, 0.0]])
    prof = tune(path, R, SPEED, STEP, table, MARGIN)
    ds = SPEED * STEP
    last = int(round(0.4 / ds))
    seqs = (np.arange(2 ** n)[:, None] >> np.arange(n - 1, -1, -1)[None, :]) & 1
    s_idx = np.minimum(np.concatenate([np.zeros((len(seqs), 1), int), np.cumsum(seqs, axis=1)], axis=1), last)
    xy = np.stack([s_idx * ds, np.zeros_like(s_idx, dtype=float)], axis=2)
    lim = min(2 * R + MARGIN, float(np.hypot(*(xy[0, 0] - other[0])))) - 1e-9
    d = np.hypot(*(xy - other[None]).transpose(2, 0, 1))
    dh = np.hypot(*(0.5 * (xy[:, 1:] + xy[:, :-1]) - 0.5 * (other[1:] + other[:-1])[None]).transpose(2, 0, 1))
    ok = (d >= lim).all(axis=1) & (dh >= lim).all(axis=1)
    assert ok.any() and not ok.all()  # the instance constrains the robot
    best_s = s_idx[ok, -1].max()
    cand = s_idx[ok & (s_idx[:, -1] == best_s)]
    arrival = np.argmax(cand == best_s, axis=1)
    cand = cand[arrival == arrival.min()]
    want = cand[np.lexsort(cand.T[::-1])[-1]]  # lexicographically largest: advances earliest
    assert prof.feasible
    np.testing.assert_allclose(prof.s_m, want * ds)


def test_head_on_sweep_is_infeasible() -> None:
    table = ReservationTable(H)
    table.add("other", _line((0.0, 0.0), (4.0, 0.0)), R)  # drives over where we stand
    prof = tune(np.array([[3.0, 0.0], [0.0, 0.0]]), R, SPEED, STEP, table, MARGIN)
    assert not prof.feasible
    assert blockers(np.array([[3.0, 0.0], [0.0, 0.0]]), R, SPEED, STEP, table, MARGIN,
                    include_standing=True) == ("other",)


def test_too_close_pair_may_move_apart_but_not_closer() -> None:
    table = ReservationTable(H)
    table.add("other", stationary((0.2, 0.0), H), R)  # 0.2 < 2 R + margin = 0.22
    away = tune(np.array([[0.0, 0.0], [-2.0, 0.0]]), R, SPEED, STEP, table, MARGIN)
    assert away.feasible and not away.waits
    assert away.xy[-1, 0] == pytest.approx(-2.0)
    toward = tune(np.array([[0.0, 0.0], [2.0, 0.0]]), R, SPEED, STEP, table, MARGIN)
    assert toward.feasible, "staying where it is must stay allowed"
    np.testing.assert_allclose(toward.xy, stationary((0.0, 0.0), H))
    assert toward.first_wait == 0
    side = tune(np.array([[0.0, 0.0], [0.0, 1.0]]), R, SPEED, STEP, table, MARGIN)
    assert side.feasible and _separations(side.xy, table.schedule("other")).min() >= 0.2 - 1e-9


def test_pair_too_close_is_not_a_blanket_exemption() -> None:
    """The exemption of a too-close pair is only 'not closer': a moving reservation that comes
    closer than the t = 0 distance forbids standing."""
    table = ReservationTable(H)
    table.add("other", _line((0.2, 0.0), (0.1, 0.0)), R)
    prof = tune(np.array([[0.0, 0.0], [0.0, 0.0]]), R, SPEED, STEP, table, MARGIN)
    assert not prof.feasible


def test_polyline_helpers() -> None:
    p = working_path((0.0, 0.0), np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 2.0]]))
    np.testing.assert_allclose(p, [[0, 0], [1, 0], [1, 2]])
    p2 = working_path((0.0, -0.01), np.array([[0.0, 0.0], [1.0, 0.0]]))
    np.testing.assert_allclose(p2[0], [0.0, -0.01])
    assert arc_lengths(p)[-1] == pytest.approx(3.0)
    np.testing.assert_allclose(prefix(p, 1.5), np.array([[0, 0], [1, 0], [1, 0.5]]))
    np.testing.assert_allclose(prefix(p, 1.0), [[0, 0], [1, 0]])
    np.testing.assert_allclose(prefix(p, 0.0), [[0, 0]])
    np.testing.assert_allclose(prefix(p, 5.0), p)


def test_table_rejects_bad_schedules() -> None:
    table = ReservationTable(H, capacity=1)
    table.add("a", stationary((0.0, 0.0), H), R)
    table.add("b", stationary((1.0, 0.0), H), R)  # grows past its capacity
    assert table.ids == ["a", "b"] and table.xy.shape == (2, H + 1, 2)
    with pytest.raises(PlanningError):
        table.add("c", np.zeros((H, 2)), R)
    with pytest.raises(PlanningError):
        table.add("a", stationary((2.0, 0.0), H), R)
