"""The hard separation guard and the separation of schedules (ccd_server.fleet.separation)."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.fleet.separation import guard_path, min_separation
from wsn_common.errors import PlanningError

R = 0.08
MARGIN = 0.02
NEED = 2 * R + MARGIN  # 0.18


def test_guard_cuts_where_the_disc_would_enter() -> None:
    path = np.array([[0.0, 0.0], [2.0, 0.0]])
    cut = guard_path((0.0, 0.0), path, R, [((1.0, 0.0), R)], MARGIN, 1.0)
    np.testing.assert_allclose(cut, [[0.0, 0.0], [1.0 - NEED, 0.0]])
    # beyond the lookahead the guard does not look
    np.testing.assert_allclose(guard_path((0.0, 0.0), path, R, [((1.0, 0.0), R)], MARGIN, 0.3), path)
    # a robot off to the side that the path passes clear of
    np.testing.assert_allclose(guard_path((0.0, 0.0), path, R, [((1.0, 0.2), R)], MARGIN, 1.0), path)


def test_guard_cuts_on_a_later_segment() -> None:
    path = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 1.0]])
    cut = guard_path((0.0, 0.0), path, R, [((0.5, 0.5), R)], MARGIN, 2.0)
    np.testing.assert_allclose(cut, [[0.0, 0.0], [0.5, 0.0], [0.5, 0.5 - NEED]])


def test_guard_stops_a_robot_whose_first_move_approaches() -> None:
    path = np.array([[0.0, 0.0], [1.0, 0.0]])
    cut = guard_path((0.0, 0.0), path, R, [((0.17, 0.0), R)], MARGIN, 1.0)  # already too close
    np.testing.assert_allclose(cut, [[0.0, 0.0]])
    cut = guard_path((0.0, 0.0), path, R, [((NEED, 0.0), R)], MARGIN, 1.0)  # exactly at the limit
    np.testing.assert_allclose(cut, [[0.0, 0.0]])


def test_guard_lets_a_too_close_robot_move_away() -> None:
    away = np.array([[0.0, 0.0], [-1.0, 0.0]])
    np.testing.assert_allclose(guard_path((0.0, 0.0), away, R, [((0.17, 0.0), R)], MARGIN, 1.0), away)
    # sideways and then back towards it: cut where it would get closer than it is now (0.17)
    turn = np.array([[0.0, 0.0], [0.0, 0.5], [0.17, 0.5], [0.17, -0.5]])
    cut = guard_path((0.0, 0.0), turn, R, [((0.17, 0.0), R)], MARGIN, 3.0)
    assert len(cut) == 4
    np.testing.assert_allclose(cut[-1], [0.17, 0.17])


def test_guard_prepends_the_position() -> None:
    cut = guard_path((0.0, 0.0), np.array([[0.01, 0.0], [1.0, 0.0]]), R, [], MARGIN, 1.0)
    np.testing.assert_allclose(cut, [[0.0, 0.0], [0.01, 0.0], [1.0, 0.0]])


def test_min_separation_checks_half_steps() -> None:
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[1.0, 0.1], [0.0, 0.1]])  # they pass each other between the steps
    assert min_separation({"a": a, "b": b}, {"a": R, "b": R}) == pytest.approx(0.1 - 2 * R)
    c = np.array([[5.0, 5.0], [5.0, 5.0]])
    assert min_separation({"a": a, "c": c}, {"a": R, "c": 0.1}) == pytest.approx(np.hypot(4, 5) - R - 0.1)
    assert min_separation({"a": a}, {"a": R}) == float("inf")
    with pytest.raises(PlanningError):
        min_separation({"a": a, "b": b[:1]}, {"a": R, "b": R})
