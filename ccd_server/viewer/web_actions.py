"""Operator actions from the web page, checked and turned into protocol messages. Pure.

A click on the page becomes a small JSON request: a goal for a robot, or a box obstacle. Every
request comes from a browser, i.e. from outside, so each field is checked here and a bad one is
an ``ActionRefused`` with the HTTP status and a sentence for the page (400 for a malformed or
out-of-area request, 409 while the viewer knows no map, 403 when the viewer may not act). The
result names the key and the message to publish (docs/PROTOCOL.md §7 ``Goal``, §8
``WorldCommand``); the web shell only publishes it.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

from ccd_server.viewer.state import GridInfo
from wsn_common.config import RectShape
from wsn_common.protocol import ROBOT_ID_PATTERN, Goal, Keys, Message, WorldCommand

_ROBOT_RE = re.compile(ROBOT_ID_PATTERN)
_OBSTACLE_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class ActionRefused(Exception):
    """A request the viewer will not carry out: ``status`` (HTTP) and ``reason`` (for the page).

    Not a ``WsnError``: it is an answer to a browser, never an error of this process."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass(frozen=True)
class Action:
    """What to publish: ``message`` on ``key`` (command QoS), and a line for the page."""

    key: str
    message: Message
    summary: str


def parse_body(body: bytes, max_bytes: int) -> dict:
    """The request's JSON object; ``ActionRefused(400)`` for anything else."""
    if len(body) > max_bytes:
        raise ActionRefused(400, f"request body over {max_bytes} bytes")
    try:
        doc = json.loads(body.decode("utf-8"), parse_constant=_no_constants)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as err:
        raise ActionRefused(400, f"request body is not JSON: {err}") from None
    if not isinstance(doc, dict):
        raise ActionRefused(400, "request body must be a JSON object")
    return doc


def _no_constants(name: str) -> float:
    raise ValueError(f"{name} is not a number")


def _number(doc: dict, name: str) -> float:
    v = doc.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ActionRefused(400, f"'{name}' must be a finite number")
    return float(v)


def _only(doc: dict, allowed: set[str]) -> None:
    extra = sorted(set(doc) - allowed)
    if extra:
        raise ActionRefused(400, f"unknown field(s): {', '.join(extra)}")


def _inside(grid: GridInfo | None, x: float, y: float) -> GridInfo:
    if grid is None:
        raise ActionRefused(409, "the viewer has no map yet, so it does not know the area")
    if not (0.0 <= x <= grid.width_m and 0.0 <= y <= grid.height_m):
        raise ActionRefused(400, f"({x:.3f}, {y:.3f}) m is outside the area "
                                 f"0..{grid.width_m:g} x 0..{grid.height_m:g} m")
    return grid


def goal_action(doc: dict, keys: Keys, grid: GridInfo | None) -> Action:
    """``{"robot_id": "r1", "x": 4.2, "y": 1.0}`` -> a ``Goal`` on that robot's goal key."""
    _only(doc, {"robot_id", "x", "y"})
    rid = doc.get("robot_id")
    if not isinstance(rid, str) or not _ROBOT_RE.match(rid):
        raise ActionRefused(400, f"'robot_id' must match {ROBOT_ID_PATTERN}")
    x, y = _number(doc, "x"), _number(doc, "y")
    _inside(grid, x, y)
    return Action(keys.robot_goal(rid), Goal(x=x, y=y), f"goal ({x:.2f}, {y:.2f}) m sent to {rid}")


def obstacle_action(doc: dict, keys: Keys, grid: GridInfo | None, *, default_size_m: float,
                    max_size_m: float, new_id: str) -> Action:
    """``{"x": 2.0, "y": 3.0, "size_m": 0.4, "id": "box1"}`` (size and id optional) -> a
    ``WorldCommand`` adding a square box centred there, cut to the area."""
    _only(doc, {"x", "y", "size_m", "id"})
    x, y = _number(doc, "x"), _number(doc, "y")
    g = _inside(grid, x, y)
    size = _number(doc, "size_m") if "size_m" in doc else default_size_m
    if not (0.0 < size <= max_size_m):
        raise ActionRefused(400, f"'size_m' must be in (0, {max_size_m:g}] m")
    oid = doc.get("id", new_id)
    if not isinstance(oid, str) or not _OBSTACLE_ID_RE.match(oid):
        raise ActionRefused(400, "'id' must be 1-64 letters, digits, '_' or '-'")
    h = size / 2.0
    lo = (max(0.0, x - h), max(0.0, y - h))
    hi = (min(g.width_m, x + h), min(g.height_m, y + h))
    if not (lo[0] < hi[0] and lo[1] < hi[1]):
        raise ActionRefused(400, "the box has no area inside the map")
    cmd = WorldCommand(op="add", id=oid, shape=RectShape(min=lo, max=hi))
    return Action(keys.world_commands, cmd, f"box {oid} of {size:.2f} m added at ({x:.2f}, {y:.2f}) m")


__all__ = ["Action", "ActionRefused", "goal_action", "obstacle_action", "parse_body"]
