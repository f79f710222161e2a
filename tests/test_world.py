"""The simulated world: timed and triggered obstacles, commands, robots, ground truth."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from wsn_common.config import AreaConfig, WorldConfig
from wsn_common.geometry import Grid, SensorArray
from wsn_common.cone_geometry import first_hit_distance
from wsn_common.world import World, WorldEvent

GRID = Grid.from_config(AreaConfig())  # the paper's 5 m x 5 m, 0.25 m cells, 0.025 m raster

BOX = {"type": "rect", "min": [1.0, 2.0], "max": [1.5, 2.25]}


def world(*obstacles) -> World:
    return World(WorldConfig(obstacles=list(obstacles)), GRID)


def test_timed_obstacle_appears_and_disappears():
    w = world({"id": "box", "shape": BOX, "appear_s": 1.0, "disappear_s": 3.0},
              {"id": "wall", "shape": {"type": "rect", "min": [0, 0], "max": [5, 0.1]}})
    assert w.active_ids == ["wall"]  # present from the start: active at construction, no event
    assert w.advance(0.5) == []
    assert w.advance(1.0) == [WorldEvent("box", "appeared", 1.0)]
    assert w.active_ids == ["box", "wall"]
    assert w.advance(2.9) == []
    assert w.advance(3.0) == [WorldEvent("box", "disappeared", 3.0)]
    assert w.active_ids == ["wall"]


def test_cell_trigger_fires_once_when_a_robot_enters_the_cell():
    w = world({"id": "late", "shape": BOX, "appear_when_robot_in_cell": 41, "disappear_s": 10.0})
    w.advance(2.0)
    x40, y40 = GRID.cell_center(40)
    assert w.set_robot("r1", x40, y40, 0.08) == []
    assert w.active_ids == []
    x41, y41 = GRID.cell_center(41)  # cell 41: first cell of the third row
    assert w.set_robot("r1", x41, y41, 0.08) == ["late"]
    assert w.active_ids == ["late"]  # at once; the event comes with the next advance
    w.set_robot("r1", x40, y40, 0.08)  # leaving the cell does not undo it
    assert w.advance(2.5) == [WorldEvent("late", "appeared", 2.0)]
    assert w.set_robot("r2", x41, y41, 0.08) == []  # already triggered
    assert w.advance(10.0) == [WorldEvent("late", "disappeared", 10.0)]


def test_observe_robot_cell_triggers_without_a_disc():
    w = world({"id": "late", "shape": BOX, "appear_when_robot_in_cell": 7})
    assert w.observe_robot_cell("remote", 6) == []
    assert w.observe_robot_cell("remote", 7) == ["late"]
    assert w.robots == {}
    assert w.advance(0.1) == [WorldEvent("late", "appeared", 0.0)]


def test_add_replace_and_remove_commands():
    w = world({"id": "box", "shape": BOX, "appear_s": 5.0})
    w.advance(1.0)
    circle = {"type": "circle", "center": [3.0, 3.0], "radius": 0.2}
    assert w.add("c", circle) is False
    assert w.add("box", {"type": "rect", "min": [0.0, 0.0], "max": [0.5, 0.5]}) is True
    assert w.remove("nope") is False
    assert w.advance(1.5) == [WorldEvent("c", "added", 1.0), WorldEvent("box", "added", 1.0)]
    assert w.snapshot() == [  # a replaced obstacle moves to the end of the obstacle order
        {"id": "c", "shape": {"type": "circle", "center": [3.0, 3.0], "radius": 0.2}},
        {"id": "box", "shape": {"type": "rect", "min": [0.0, 0.0], "max": [0.5, 0.5]}},
    ]
    assert w.remove("box") is True
    assert w.advance(6.0) == [WorldEvent("box", "removed", 1.5)]  # and it does not re-appear
    assert w.active_ids == ["c"]


def test_removing_a_scheduled_obstacle_emits_nothing_and_it_never_appears():
    w = world({"id": "box", "shape": BOX, "appear_s": 5.0})
    assert w.remove("box") is True
    assert w.advance(6.0) == []
    assert w.snapshot() == []


def test_malformed_add_raises_and_changes_nothing():
    w = world({"id": "box", "shape": BOX})
    with pytest.raises(ValidationError):
        w.add("box", {"type": "rect", "min": [1.0, 1.0], "max": [0.5, 2.0]})
    with pytest.raises(ValidationError):
        w.add("x", {"type": "blob"})
    assert w.snapshot() == [{"id": "box", "shape": BOX}]
    assert w.advance(1.0) == []


def test_geometry_robots_and_exclusion():
    w = world({"id": "box", "shape": BOX},
              {"id": "post", "shape": {"type": "circle", "center": [4.0, 4.0], "radius": 0.1}},
              {"id": "tri", "shape": {"type": "polygon", "points": [[3, 1], [4, 1], [3.5, 2]]}})
    w.set_robot("r1", 2.0, 2.0, 0.08)
    w.set_robot("r2", 2.5, 2.5, 0.08)
    g = w.geometry()
    assert g.n_polygons == 2 and g.segments.shape == (7, 4)
    np.testing.assert_allclose(g.circles, [[4.0, 4.0, 0.1], [2.0, 2.0, 0.08], [2.5, 2.5, 0.08]])
    np.testing.assert_allclose(w.geometry(exclude_robot="r1").circles[1:], [[2.5, 2.5, 0.08]])
    assert w.geometry(include_robots=False).circles.shape == (1, 3)
    assert w.remove_robot("r2") is True and w.remove_robot("r2") is False
    assert w.geometry().circles.shape == (2, 3)


def test_sonar_geometry_sees_the_world():
    # sensor on the box's bottom-right corner side: at (1.7, 2.1) heading -x, box edge at x=1.5
    w = world({"id": "box", "shape": BOX})
    one = lambda v: np.array([v], dtype=float)
    s = SensorArray(np.array([0]), one(1.7), one(2.1), one(math.pi), one(math.pi / 2), one(0.3))
    assert first_hit_distance(s, w.geometry())[0] == pytest.approx(0.2)
    w.set_robot("r1", 1.62, 2.1, 0.05)
    assert first_hit_distance(s, w.geometry())[0] == pytest.approx(0.03)
    assert first_hit_distance(s, w.geometry(exclude_robot="r1"))[0] == pytest.approx(0.2)


def test_rasterize_rect_circle_polygon_and_not_robots():
    w = world({"id": "box", "shape": BOX})
    w.set_robot("r1", 4.0, 1.0, 0.2)
    img = w.rasterize()
    assert img.shape == (200, 200) and img.dtype == np.uint8
    # x in [1.0, 1.5] -> cols 40..59; y in [2.0, 2.25] -> rows (5 - y)/0.025 - 0.5: 110..119
    rows, cols = np.nonzero(img)
    assert img.sum() == 200
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (110, 119, 40, 59)

    w = world({"id": "c", "shape": {"type": "circle", "center": [2.5, 2.5], "radius": 0.5}},
              {"id": "tri", "shape": {"type": "polygon", "points": [[0, 0], [1, 0], [0, 1]]}})
    img = w.rasterize()
    circle = img[:, 50:]  # the triangle lies in cols < 40
    assert circle.sum() * 0.025 ** 2 == pytest.approx(math.pi * 0.25, rel=0.01)
    tri = img[160:, :40]  # bottom-left: rows 160..199 are y < 1
    assert tri.sum() * 0.025 ** 2 == pytest.approx(0.5, rel=0.03)
    i, j = GRID.point_index(0.1, 0.1)
    assert tri[i - 160, j] == 1
    i, j = GRID.point_index(0.6, 0.6)  # beyond the hypotenuse x + y = 1
    assert img[i, j] == 0


def test_rasterize_on_a_coarser_grid():
    w = world({"id": "box", "shape": BOX})
    coarse = Grid(5.0, 5.0, 0.25, 0.25)
    img = w.rasterize(coarse)
    assert img.shape == (20, 20)
    assert img.sum() == 2  # point centres (1.125, 2.125) and (1.375, 2.125)
    assert img[11, 4] == 1 and img[11, 5] == 1


def test_same_calls_same_world():
    def run():
        w = world({"id": "a", "shape": BOX, "appear_s": 1.0},
                  {"id": "b", "shape": BOX, "appear_when_robot_in_cell": 1})
        events = []
        for k in range(30):
            w.set_robot("r", 0.05 * k, 4.9, 0.05)
            events += w.advance(0.1 * k)
        return events, w.snapshot()

    assert run() == run()
    events, _ = run()
    assert [e.obstacle_id for e in events] == ["b", "a"]
