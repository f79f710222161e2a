"""``robot-client``: drive a simulated robot along the CCD's plans.

::

    robot-client run --config FILE --robot-id ID --goal CELL|X,Y [--start CELL|X,Y]
                     [--radius-m R] [--connect EP] [--local-only] [--duration S] [--trace FILE]

The robot joins the CCD's fleet with its footprint (``--radius-m``, default ``robot.radius_m``)
and speed (``robot.max_speed_mps``) and leaves it however the run ends (arrival, the time
limit, SIGINT or SIGTERM). ``--local-only`` is the paper's baseline: the robot ignores the
CCD's global map and plans from its own short-range sensing (``robot.local_sensing_range_m``).
With ``--secure DIR`` the robot uses the identity ``robot-{ID}`` of DIR.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

from pydantic import ValidationError

from wsn_common.io.cli import (
    add_command,
    add_common_options,
    install_stop_signals,
    load_scenario,
    make_parser,
    run_cli,
    session_spec,
)
from wsn_common.config import ScenarioConfig
from wsn_common.security import robot_identity
from wsn_common.errors import ConfigError
from wsn_common.geometry import Grid
from wsn_common.protocol import Goal, ROBOT_ID_PATTERN, RobotDescription

log = logging.getLogger("robot_client")


def parse_place(text: str, grid: Grid, what: str) -> tuple[float, float, int | None]:
    """'121' (a cell ID) or 'x,y' (metres) -> (x, y, cell or None)."""
    text = text.strip()
    try:
        if "," in text:
            x, y = (float(v) for v in text.split(","))
            if not grid.contains(x, y):
                raise ConfigError(f"{what} ({x}, {y}) is outside the {grid.width_m} x {grid.height_m} m area")
            return x, y, None
        cell = int(text)
    except ValueError:
        raise ConfigError(f"{what} {text!r} is neither a cell ID nor x,y") from None
    if not 1 <= cell <= grid.n_cells:
        raise ConfigError(f"{what} cell {cell} is not in 1..{grid.n_cells}")
    x, y = grid.cell_center(cell)
    return x, y, cell


def with_radius(cfg: ScenarioConfig, radius_m: float | None) -> ScenarioConfig:
    """The scenario with ``robot.radius_m`` = ``--radius-m`` (checked as a join would be)."""
    if radius_m is None:
        return cfg
    try:
        RobotDescription(radius_m=radius_m)
    except ValidationError as err:
        raise ConfigError(f"--radius-m {radius_m}: {err.errors()[0]['msg']}") from None
    return cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"radius_m": float(radius_m)})})


def cmd_run(args) -> int:
    import re

    from robot_client.client import RobotClient

    cfg = with_radius(load_scenario(args), args.radius_m)
    if not re.match(ROBOT_ID_PATTERN, args.robot_id):
        raise ConfigError(f"--robot-id {args.robot_id!r} must match {ROBOT_ID_PATTERN}")
    grid = Grid.from_config(cfg.area)
    goal_text = args.goal or (str(cfg.robot.goal_cell) if cfg.robot.goal_cell else None)
    start_text = args.start or (str(cfg.robot.start_cell) if cfg.robot.start_cell else None)
    if goal_text is None:
        raise ConfigError("--goal is required (or robot.goal_cell in the scenario)")
    if start_text is None:
        raise ConfigError("--start is required (or robot.start_cell in the scenario)")
    gx, gy, gcell = parse_place(goal_text, grid, "--goal")
    sx, sy, _ = parse_place(start_text, grid, "--start")
    goal = Goal(cell=gcell) if gcell is not None else Goal(x=gx, y=gy)
    stop = threading.Event()
    install_stop_signals(stop)
    spec = session_spec(cfg, args, robot_identity(args.robot_id))  # --secure: robot-{id}
    with spec.open(cfg.network) as bus:
        client = RobotClient(cfg, bus, args.robot_id, goal, (sx, sy), local_only=args.local_only,
                             epoch=args.epoch)
        try:
            client.start()
            log.info("%s: %s mode, radius %.3f m, from (%.3f, %.3f) to %s", args.robot_id,
                     "local-only" if args.local_only else "global", cfg.robot.radius_m, sx, sy, goal_text)
            result = client.run(stop, duration_s=args.duration, stop_on_arrival=not args.stay)
        finally:  # however the run ends, the fleet learns the robot is gone
            client.leave(client.result.ended or "stopped")
        if args.trace:
            Path(args.trace).write_text(result.to_json(), encoding="utf-8")
        time.sleep(0.1)  # let the leave go out: closing the session discards what is queued
    print(f"{args.robot_id}: {'arrived' if result.arrived else result.status}, "
          f"{result.distance_m:.2f} m in {result.time_to_goal_s or 0:.2f} s, {len(result.plans)} plans")
    return 0 if result.arrived else 1


def build_parser() -> argparse.ArgumentParser:
    ap, sub = make_parser("robot-client", __doc__)
    r = add_command(sub, "run", "drive one simulated robot")
    add_common_options(r)
    r.add_argument("--robot-id", required=True, help="the robot's id in the key space (wsn/robots/ID/...)")
    r.add_argument("--goal", default=None, help="cell ID or x,y metres (default robot.goal_cell)")
    r.add_argument("--start", default=None, help="cell ID or x,y metres (default robot.start_cell)")
    r.add_argument("--radius-m", type=float, default=None,
                   help="the robot's footprint radius it joins with, metres (default robot.radius_m)")
    r.add_argument("--local-only", action="store_true", help="ignore the CCD: plan from own sensing")
    r.add_argument("--duration", type=float, default=None, help="give up after this many seconds")
    r.add_argument("--stay", action="store_true", help="keep running after arriving")
    r.add_argument("--epoch", type=float, default=None, help="UNIX time of scenario t=0 (default: now)")
    r.add_argument("--trace", default=None, help="write the run (trajectory, plans) as JSON here")
    r.set_defaults(func=cmd_run)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
