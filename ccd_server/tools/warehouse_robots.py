"""The warehouse's robots: N simulated robots in one process, cycling through pick goals.

::

    python -m ccd_server.tools.warehouse_robots --config configs/warehouse.toml --connect EP \\
        [--robots 20] [--seed 0] [--duration-s 300] [--trace FILE]

Why one process: twenty ``robot-client`` interpreters cost twenty times the import and session
memory (about 100 MB each) on a 2-core machine that also runs the CCD and its tile workers.
Each robot here is what ``robot-client run`` is, a ``robot_client.client.RobotClient`` (its own
``RobotLink`` to the CCD, the pure ``PlanFollower`` and kinematics, keep-clear), all over one
Zenoh session (``SharedSubscriptions``: one subscription per key for all of them, not 20) and
stepped by one loop at ``robot.pose_rate_hz``.

Robot ``k`` starts at depot spot ``k`` (``warehouse_trips.home_spots``: robot 0 at exactly the
depot, (5 m, 5 m)) and drives the legs of ``warehouse_trips.robot_legs``: pick, pick, dock
spot ``k`` (robot 0: exactly (45 m, 45 m)), pick, pick, depot spot ``k``, ... A leg ends when the
robot is within ``ARRIVE_M`` of its goal with the follower ``arrived``; a leg that takes longer
than ``LEG_TIMEOUT_S``, or whose goal the CCD answers ``no_path`` for ``NO_PATH_SKIP_S``, is
given up (counted) and the next one sent. SIGTERM (or the duration) ends the run: every robot
leaves the fleet and the trace (``--trace``: legs and decimated trajectories) is written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ccd_server.tools.warehouse_trips import DEPOT_XY, DOCK_XY, Leg, home_spots, pick_spots, robot_legs
from robot_client.client import RobotClient
from robot_client.follower import FollowerStatus
from robot_client.kinematics import step
from wsn_common.config import ScenarioConfig, load_config
from wsn_common.errors import ConfigError, MessageError
from wsn_common.io.shared_subscriptions import SharedSubscriptions
from wsn_common.io.transport import Transport
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import Goal, PlanReason

log = logging.getLogger("warehouse_robots")

SPACING_M = 3.0          # home spots this far apart: parked robots, their discs and echo arcs leave lanes
CLEARANCE_EXTRA_M = 0.15  # spots keep the robot's radius + this from every obstacle
PICK_CLEARANCE_M = 1.2   # pick spots keep this from every obstacle: the middle of a 3 m aisle
PICK_REACH_M = 1.6       # a pick spot lies this close to a rack
ARRIVE_M = 0.3
LEG_TIMEOUT_S = 120.0
NO_PATH_SKIP_S = 10.0
N_LEGS = 60
TRACE_EVERY_S = 0.5      # trajectory samples kept in the trace


class Picker:
    """One robot: its client and its legs."""

    def __init__(self, cfg: ScenarioConfig, bus: Transport, robot_id: str, start: tuple[float, float],
                 legs: list[Leg]) -> None:
        self.robot_id = robot_id
        self.legs = legs
        self.leg = 0
        self.client = RobotClient(cfg, bus, robot_id, self._goal(), start)
        self.leg_t0 = time.time()
        self.no_path_since: float | None = None
        self.done: list[dict] = []
        self.trajectory: list[list[float]] = []
        self._last_trace = -math.inf

    def _goal(self) -> Goal:
        x, y = self.legs[self.leg].xy
        return Goal(x=x, y=y)

    def start(self) -> None:
        self.client.start()
        self.leg_t0 = time.time()

    def _next_leg(self, now: float, arrived: bool) -> None:
        leg = self.legs[self.leg]
        self.done.append({"kind": leg.kind, "goal": list(leg.xy), "t0": self.leg_t0, "t1": now,
                          "arrived": arrived})
        self.leg = (self.leg + 1) % len(self.legs)
        goal = self._goal()
        self.client.goal = goal
        self.client.navigation.goal = goal  # type: ignore[attr-defined]  # CcdNavigation re-sends this one
        self.client.link.set_goal(goal=goal)
        self.leg_t0 = now
        self.no_path_since = None

    def step(self, now: float, dt: float, cfg: ScenarioConfig) -> None:
        """One control step: what ``RobotClient.run`` does per period, plus the leg logic."""
        c = self.client
        for update in c.navigation.plans(now, c.state, c.follower):
            try:
                c._take(update, now)
            except MessageError as err:
                log.warning("%s: ignored malformed message: %s", self.robot_id, err)
        c.navigation.after_plans(now, c.follower)
        command = c._keep_clear(c.follower.command(c.state, now), now)
        c.state = step(c.state, command, dt, cfg.robot)
        x = float(np.clip(c.state.x, 0, cfg.area.width_m))
        y = float(np.clip(c.state.y, 0, cfg.area.height_m))
        c.link.publish_pose(x, y, c.state.theta, now)
        if now - self._last_trace >= TRACE_EVERY_S:
            self.trajectory.append([round(now, 3), round(x, 3), round(y, 3)])
            self._last_trace = now
        gx, gy = self.legs[self.leg].xy
        if c.follower.status == FollowerStatus.ARRIVED and math.hypot(x - gx, y - gy) < ARRIVE_M:
            self._next_leg(now, arrived=True)
            return
        if c.follower.reason == PlanReason.NO_PATH:
            self.no_path_since = now if self.no_path_since is None else self.no_path_since
        else:
            self.no_path_since = None
        if now - self.leg_t0 > LEG_TIMEOUT_S or (
                self.no_path_since is not None and now - self.no_path_since > NO_PATH_SKIP_S):
            log.warning("%s: giving up leg %d (%s to %s)", self.robot_id, self.leg, self.legs[self.leg].kind,
                        self.legs[self.leg].xy)
            self._next_leg(now, arrived=False)

    def trace(self) -> dict:
        return {"legs": self.done, "trajectory": self.trajectory,
                "distance_m": float(self.client.follower.distance_travelled)}


def make_pickers(cfg: ScenarioConfig, bus: Transport, n: int, seed: int) -> list[Picker]:
    clearance = cfg.robot.radius_m + CLEARANCE_EXTRA_M
    depots = home_spots(cfg, DEPOT_XY, n, SPACING_M, clearance)
    docks = home_spots(cfg, DOCK_XY, n, SPACING_M, clearance)
    picks = pick_spots(cfg, PICK_CLEARANCE_M, PICK_REACH_M)
    rng = np.random.default_rng(seed)
    return [Picker(cfg, bus, f"r{k + 1}", depots[k], robot_legs(k, picks, depots[k], docks[k], N_LEGS, rng))
            for k in range(n)]


def run(cfg: ScenarioConfig, connect: str, n: int, seed: int, duration_s: float, stop: threading.Event) -> dict:
    with Bus.open(cfg.network, connect=[connect]) as bus:
        pickers = make_pickers(cfg, SharedSubscriptions(bus), n, seed)
        for p in pickers:
            p.start()
        dt = 1.0 / cfg.robot.pose_rate_hz
        t0 = time.time()
        next_t = time.monotonic()
        late = 0
        while not stop.is_set() and time.time() - t0 < duration_s:
            now = time.time()
            for p in pickers:
                p.step(now, dt, cfg)
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                late += 1
                next_t = time.monotonic()
        for p in pickers:
            p.client.leave("run ended")
        time.sleep(0.2)  # let the leave messages out before the session closes (docs/ZENOH.md)
        return {"t0": t0, "t1": time.time(), "late_steps": late,
                "robots": {p.robot_id: p.trace() for p in pickers}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--connect", required=True, help="the CCD's endpoint")
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration-s", type=float, default=300.0)
    ap.add_argument("--trace", default=None, help="write legs and trajectories here (JSON)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config)
        if args.robots < 1:
            raise ConfigError("--robots must be at least 1")
    except (ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        out = run(cfg, args.connect, args.robots, args.seed, args.duration_s, stop)
    except ValueError as err:  # not enough free spots for the robots
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.trace:
        Path(args.trace).write_text(json.dumps(out), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
