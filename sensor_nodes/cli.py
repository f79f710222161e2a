"""``sensor-nodes``: run simulated sensor-node processes, and send world commands from the shell.

::

    sensor-nodes run --config FILE [--nodes K] [--node-index I] [--connect EP] [--listen EP]
    sensor-nodes world add ID (--rect X0,Y0,X1,Y1 | --circle X,Y,R | --polygon "X,Y X,Y X,Y ...")
    sensor-nodes world remove ID
    sensor-nodes world list

``run`` without ``--node-index`` starts K child processes (separate interpreters, never a fork
after Zenoh is up) that split the scenario's sensors in contiguous shares, and supervises them
(a dead child is restarted, at most ``nodes.restarts`` times in ``nodes.restart_window_s``);
with ``--node-index I`` it runs only the I-th share in this process. With ``--secure DIR`` node
process I uses the identity ``node{I}`` of DIR and ``world`` the operator's (``operator``, or
``operator0`` when there are several; ``--identity`` picks another).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import threading
import time

from wsn_common.io.cli import (
    add_command,
    add_common_options,
    install_stop_signals,
    load_scenario,
    make_parser,
    default_operator,
    network_overrides,
    run_cli,
    session_spec,
)
from wsn_common.security import node_identity
from wsn_common.io.supervisor import Supervisor
from wsn_common.config import ScenarioConfig, dump_config
from wsn_common.errors import ConfigError, MessageError
from wsn_common.geometry import scenario_sensors
from wsn_common.protocol import NODE_ID_PATTERN, CcdStatus, Keys, WorldCommand, WorldState

log = logging.getLogger("sensor_nodes")


# ---- run ---------------------------------------------------------------------------------------


def _run_one(cfg: ScenarioConfig, args) -> int:
    from sensor_nodes.node import SensorNode, node_id_for, node_share

    n = len(scenario_sensors(cfg))
    share = node_share(n, args.nodes, args.node_index)
    node_id = args.node_id or node_id_for(args.node_index)
    stop = threading.Event()
    install_stop_signals(stop)
    spec = session_spec(cfg, args, node_identity(args.node_index))  # --secure: child i is node{i}
    epoch = args.epoch if args.epoch is not None else time.time()
    with spec.open(cfg.network) as bus:
        node = SensorNode(cfg, node_id, share, bus, epoch=epoch,
                          seed=cfg.world.seed + args.node_index, batch_size=args.batch_size)
        node.start()
        counters = node.run(stop, rate_hz=args.rate, duration_s=args.duration, max_rounds=args.rounds)
        log.info("%s: stopped after %d rounds, %d readings sent", node_id, counters.rounds,
                 counters.readings_sent)
        if args.linger:
            time.sleep(args.linger)  # let the last samples leave before close() discards them
    return 0


def _spawn_children(cfg: ScenarioConfig, args) -> int:
    """Run the K shares as child processes until all exit or we are stopped; the exit status
    is the worst child's. A child that dies (not one that finished: status 0) is restarted
    with the same share, at most ``nodes.restarts`` times within ``nodes.restart_window_s``;
    its restart announces the same node id and sensors, with sequence numbers from 0 again,
    which the CCD takes as a stream reset (docs/PROTOCOL.md §4, §5), and runs with the same
    arguments (``--duration`` and ``--rounds`` count again from the restart)."""
    network_overrides(cfg, args)  # a malformed endpoint fails here, not once in every child
    # ... and so do a missing identity (--secure: child i is node{i}) and a bad --zenoh-config
    specs = [session_spec(cfg, args, node_identity(i)) for i in range(args.nodes)]
    options = specs[0].child_options
    epoch = args.epoch if args.epoch is not None else time.time()
    resolved = dump_config(cfg).encode()
    children = Supervisor(stop_grace_s=cfg.ccd.worker_stop_grace_s, kind="node process",
                          restarts=cfg.nodes.restarts, restart_window_s=cfg.nodes.restart_window_s,
                          restart_clean_exits=False)
    for i in range(args.nodes):
        cmd = [sys.executable, "-m", "sensor_nodes.cli", "run", "--config-json", "-",
               "--nodes", str(args.nodes), "--node-index", str(i), "--epoch", repr(epoch),
               "--log-level", args.log_level]
        for flag, value in (("--rate", args.rate), ("--duration", args.duration),
                            ("--rounds", args.rounds), ("--batch-size", args.batch_size),
                            ("--linger", args.linger)):
            if value is not None:
                cmd += [flag, str(value)]
        for ep in args.connect or []:
            cmd += ["--connect", ep]
        children.start(f"node{i}", cmd + list(options), stdin_payload=resolved)
    log.info("started %d node processes: %s", args.nodes, ", ".join(str(p) for p in children.pids().values()))
    stop = threading.Event()
    install_stop_signals(stop)
    rc = 0
    while not stop.is_set():
        for ev in children.check():
            if ev.restarted:
                log.warning("node process %d (%s) exited with status %d: restarted as pid %d "
                            "(%d restarts, at most %d in %.0f s)", ev.pid, ev.name, ev.returncode,
                            children.pid(ev.name), ev.restarts, ev.restart_budget,
                            cfg.nodes.restart_window_s)
            elif ev.returncode != 0:
                log.warning("node process %d (%s) exited with status %d: not restarted (%d restarts "
                            "in %.0f s is the budget)", ev.pid, ev.name, ev.returncode,
                            ev.restart_budget, cfg.nodes.restart_window_s)
        if children.all_exited():
            rc = max(abs(children.returncode(name) or 0) for name in children.pids())
            break
        stop.wait(0.2)
    children.stop()
    return rc


def cmd_run(args) -> int:
    cfg = load_scenario(args)
    if args.nodes is None:
        args.nodes = cfg.nodes.count
    if args.nodes < 1:
        raise ConfigError("--nodes must be >= 1")
    if args.node_index is not None:
        if not 0 <= args.node_index < args.nodes:
            raise ConfigError(f"--node-index {args.node_index} is not in 0..{args.nodes - 1}")
        if args.node_id is not None and not re.match(NODE_ID_PATTERN, args.node_id):
            raise ConfigError(f"--node-id {args.node_id!r} must match {NODE_ID_PATTERN}")
        if args.secure and args.node_id not in (None, node_identity(args.node_index)):
            raise ConfigError(f"--node-id {args.node_id!r}: with --secure node process {args.node_index} is "
                              f"{node_identity(args.node_index)} and may publish only as that node")
        return _run_one(cfg, args)
    if args.listen:
        raise ConfigError("--listen needs --node-index (each child would need its own endpoint)")
    return _spawn_children(cfg, args)


# ---- world ----------------------------------------------------------------------------------------


def _floats(text: str, n: int | None, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not a list of numbers") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{what}: expected {n} numbers, got {len(vals)}")
    return vals


def _shape_from_args(args) -> dict:
    given = [s for s in (args.rect, args.circle, args.polygon) if s is not None]
    if len(given) != 1:
        raise ConfigError("world add needs exactly one of --rect, --circle, --polygon")
    if args.rect is not None:
        x0, y0, x1, y1 = _floats(args.rect, 4, "--rect")
        return {"type": "rect", "min": [x0, y0], "max": [x1, y1]}
    if args.circle is not None:
        x, y, r = _floats(args.circle, 3, "--circle")
        return {"type": "circle", "center": [x, y], "radius": r}
    pts = _floats(args.polygon, None, "--polygon")
    if len(pts) < 6 or len(pts) % 2:
        raise ConfigError("--polygon needs at least three x,y points")
    return {"type": "polygon", "points": [pts[i:i + 2] for i in range(0, len(pts), 2)]}


def _query_states(bus, keys: Keys, timeout_s: float) -> list[WorldState]:
    """Every node's world state (``timeout_s``: how long this one query waits)."""
    states = []
    for _key, payload in bus.get(keys.world_state_all, timeout_s=timeout_s):
        try:
            states.append(WorldState.from_bytes(payload))
        except MessageError as err:
            log.warning("ignored a malformed world state: %s", err)
    return states


def _expected_nodes(bus, keys: Keys, timeout_s: float) -> int | None:
    """How many nodes the CCD sees alive (None when no CCD answers)."""
    for _key, payload in bus.get(keys.ccd_status, timeout_s=timeout_s):
        try:
            return CcdStatus.from_bytes(payload).nodes_alive
        except MessageError:
            return None
    return None


def _query_timeout_s(cfg: ScenarioConfig, deadline: float) -> float:
    """One query's wait: ``network.query_timeout_s``, but never past the command's deadline."""
    return max(0.1, min(cfg.network.query_timeout_s, deadline - time.time()))


def _wait_for_nodes(bus, keys: Keys, cfg: ScenarioConfig, deadline: float) -> list[WorldState]:
    """World states of every node: as many as the CCD sees alive, or (no CCD) as many as two
    queries in a row agree on. Gossip needs a moment to link this session to every node, and
    a command published before that would miss the nodes not linked yet."""
    expected = None
    states: list[WorldState] = []
    previous = -1
    while time.time() < deadline:
        if expected is None:
            expected = _expected_nodes(bus, keys, _query_timeout_s(cfg, deadline))
        states = _query_states(bus, keys, _query_timeout_s(cfg, deadline))
        n = len(states)
        if n and (n >= expected if expected else n == previous):
            return states
        previous = n
        time.sleep(0.2)
    return states


def cmd_world(args) -> int:
    cfg = load_scenario(args)
    keys = Keys(cfg.network.prefix)
    if args.action == "add":
        try:
            cmd = WorldCommand.model_validate({"op": "add", "id": args.id, "shape": _shape_from_args(args)})
        except Exception as err:  # pydantic ValidationError: a bad shape from the shell
            raise ConfigError(f"world add: {err}") from None
    elif args.action == "remove":
        cmd = WorldCommand(op="remove", id=args.id)
    else:
        cmd = None
    spec = session_spec(cfg, args, default_operator(args.secure) if args.secure else None)
    with spec.open(cfg.network) as bus:
        deadline = time.time() + args.timeout
        states = _wait_for_nodes(bus, keys, cfg, deadline)
        if not states:
            print(f"error: no sensor node answered within {args.timeout} s", file=sys.stderr)
            return 1
        if cmd is None:
            for st in sorted(states, key=lambda s: s.node_id):
                print(json.dumps({"node_id": st.node_id, "scenario_t": round(st.scenario_t, 3),
                                  "obstacles": st.obstacles}))
            return 0
        bus.put(keys.world_commands, cmd.to_bytes(), command=True)
        n_nodes = len(states)
        while time.time() < deadline:  # confirm every node applied it
            states = _query_states(bus, keys, _query_timeout_s(cfg, deadline))
            have = [any(o.get("id") == cmd.id for o in st.obstacles) for st in states]
            done = sum(have) if cmd.op == "add" else sum(not h for h in have)
            if done >= n_nodes:
                print(f"{cmd.op} {cmd.id}: applied on {done}/{n_nodes} nodes")
                return 0
            time.sleep(0.05)
        print(f"error: {cmd.op} {cmd.id} not confirmed by all {n_nodes} nodes within {args.timeout} s",
              file=sys.stderr)
        return 1


# ---- entry ------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    ap, sub = make_parser("sensor-nodes", __doc__)
    run = add_command(sub, "run", "start sensor-node processes")
    add_common_options(run)
    run.add_argument("--nodes", type=int, default=None, help="number of node processes (default: nodes.count)")
    run.add_argument("--node-index", type=int, default=None, help="run only this share, in this process")
    run.add_argument("--node-id", default=None, help="node id (default node<index>)")
    run.add_argument("--rate", type=float, default=None, help="rounds per second, 0 = as fast as possible (default: nodes.rate_hz)")
    run.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    run.add_argument("--rounds", type=int, default=None, help="stop after this many rounds")
    run.add_argument("--batch-size", type=int, default=None, help="readings per sample (default: one round)")
    run.add_argument("--epoch", type=float, default=None, help="UNIX time of scenario t=0 (default: now)")
    run.add_argument("--linger", type=float, default=0.2, help="seconds to wait before closing")
    run.set_defaults(func=cmd_run)

    world = add_command(sub, "world", "add, remove or list obstacles of the simulated world")
    wsub = world.add_subparsers(dest="action", required=True, metavar="ACTION", title="actions")
    for action, what in (("add", "add an obstacle on every node"), ("remove", "remove an obstacle"),
                         ("list", "print every node's obstacles")):
        p = add_command(wsub, action, what)
        add_common_options(p, config_required=False)
        p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the nodes")
        if action != "list":
            p.add_argument("id", help="the obstacle's id")
        if action == "add":
            p.add_argument("--rect", help="x0,y0,x1,y1 (metres)")
            p.add_argument("--circle", help="x,y,radius (metres)")
            p.add_argument("--polygon", help="'x,y x,y x,y ...' (metres)")
        p.set_defaults(func=cmd_world)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
