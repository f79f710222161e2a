"""A robot client for the CCD in plain Zenoh + JSON, to read next to docs/PROTOCOL.md §7.

It joins, sends a goal, follows the plans at constant speed with 20 Hz poses, and leaves. It stops
and waits on `no_path`/`cancelled`, and holds at the end of a plan not `final`. Zenoh + stdlib only.

    python examples/minimal_robot.py --connect tcp/127.0.0.1:7447 --start 0.375,4.625 --goal 400
"""

import argparse
import json
import math
import re
import sys
import threading
import time

import zenoh

RATE_HZ, GOAL_RESEND_S, STALE_S = 20.0, 0.5, 1.0  # stop without plan messages for STALE_S

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--connect", action="append", default=[], help="CCD endpoint (repeatable)")
ap.add_argument("--robot-id", default="mini")
ap.add_argument("--start", required=True, help="x,y in metres (world frame, origin bottom-left)")
ap.add_argument("--goal", required=True, help="cell ID, or x,y in metres")
ap.add_argument("--prefix", default="wsn")
ap.add_argument("--duration", type=float, default=60.0, help="give up after this many seconds")
ap.add_argument("--speed", type=float, default=0.3, help="m/s")
ap.add_argument("--radius-m", type=float, default=0.08, help="the robot's footprint radius")
ap.add_argument("--zenoh-config", default=None, help="Zenoh config file (secure init: DIR/robot-ID/zenoh.json5)")
args = ap.parse_args()
try:
    x, y = (float(v) for v in args.start.split(","))
    goal = {"cell": int(args.goal)} if "," not in args.goal else dict(zip("xy", map(float, args.goal.split(","))))
except ValueError:
    ap.error(f"--start {args.start!r} / --goal {args.goal!r}: expected x,y (metres) or a cell ID")

try:  # secured: --zenoh-config DIR/robot-ID/zenoh.json5 (secure init) is that identity, a CCD client
    conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    for key, value in [] if args.zenoh_config else [("mode", '"peer"'), ("scouting/multicast/enabled", "false"),
                                                    ("scouting/gossip/enabled", "true"), ("listen/endpoints", '["tcp/127.0.0.1:0"]')]:
        conf.insert_json5(key, value)  # not secured: peer, no multicast, gossip on, listen on loopback
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    session = zenoh.open(conf)
except zenoh.ZError as err:  # a malformed endpoint: one line, without Zenoh's Rust source paths
    print("error:", re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(err)), file=sys.stderr)
    raise SystemExit(2) from None
base, lock, last_goal, theta, arrived = f"{args.prefix}/robots/{args.robot_id}", threading.Lock(), -math.inf, 0.0, False
plan = {"id": None, "ep": None, "wps": [], "k": 0, "final": True, "heard": -math.inf}  # current plan, progress


def on_path(sample: zenoh.Sample) -> None:  # runs on a Zenoh thread
    try:
        msg = json.loads(sample.payload.to_bytes())
        pid, ep, wps = int(msg["plan_id"]), msg.get("ccd_epoch"), [(float(p[0]), float(p[1])) for p in msg["waypoints"]]
    except (ValueError, KeyError, TypeError, IndexError):
        return  # malformed: ignore
    with lock:  # late: an older plan of the same CCD (plan ids grow within one CCD epoch), ignored
        late = plan["id"] is not None and ep == plan["ep"] and pid < plan["id"]
        if not late and (pid, ep) != (plan["id"], plan["ep"]):  # new plan; waypoint 0 is where the CCD saw us
            plan.update(id=pid, ep=ep, wps=wps, k=min(1, len(wps) - 1) if wps else 0, final=msg.get("final", True))
            print(f"plan {pid} ({msg.get('reason')}, {msg.get('detail')}): {len(wps)} waypoints, final {plan['final']}", flush=True)
        plan["heard"] = plan["heard"] if late else time.time()  # the same id again is a keep-alive


with session:
    qos = dict(encoding=zenoh.Encoding.APPLICATION_JSON, priority=zenoh.Priority.REAL_TIME,
               congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    pub = {k: session.declare_publisher(f"{base}/{k}", **qos) for k in ("join", "pose", "goal", "leave")}
    session.declare_subscriber(f"{base}/path", on_path)
    pub["join"].put(join := json.dumps({"radius_m": args.radius_m, "max_speed_mps": args.speed}))  # who; then alive
    token = session.liveliness().declare_token(f"{base}/alive")  # gone when this session ends
    t0 = tick = time.time()
    while not arrived and time.time() - t0 < args.duration:
        now = time.time()
        with lock:
            if plan["id"] is None and now - last_goal >= GOAL_RESEND_S:  # until the first plan
                pub["join"].put(join)
                pub["goal"].put(json.dumps(goal))
                last_goal = now
            step = args.speed / RATE_HZ if now - plan["heard"] <= STALE_S else 0.0
            while step > 0 and plan["k"] < len(plan["wps"]):  # move along the plan
                wx, wy = plan["wps"][plan["k"]]
                d = math.hypot(wx - x, wy - y)
                theta = math.atan2(wy - y, wx - x) if d > 0 else theta
                if d <= step:
                    x, y, step = wx, wy, step - d
                    plan["k"] += 1
                    arrived = plan["k"] == len(plan["wps"]) and plan["final"]  # else: hold there
                else:
                    x, y, step = x + (wx - x) * step / d, y + (wy - y) * step / d, 0.0
        pub["pose"].put(json.dumps({"x": x, "y": y, "theta": theta, "stamp": now}))
        tick += 1.0 / RATE_HZ
        time.sleep(max(0.0, tick - time.time()))
    pub["leave"].put(json.dumps({"reason": "arrived" if arrived else "time limit"}))  # no pose after it
    print(json.dumps({"robot_id": args.robot_id, "arrived": arrived, "x": round(x, 3),
                      "y": round(y, 3), "elapsed_s": round(time.time() - t0, 2)}), flush=True)
    time.sleep(0.1)  # let the leave go out: close() discards queued samples
raise SystemExit(0 if arrived else 1)
