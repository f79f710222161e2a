"""A robot client for the CCD in plain Zenoh + JSON, to read next to docs/PROTOCOL.md.

It sends a goal, follows the CCD's waypoint plans at constant speed and publishes its pose at
20 Hz. Only ``zenoh`` and the standard library: port it to any language Zenoh speaks.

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

RATE_HZ, GOAL_RESEND_S = 20.0, 0.5

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--connect", action="append", default=[], help="CCD endpoint (repeatable)")
ap.add_argument("--robot-id", default="mini")
ap.add_argument("--start", required=True, help="x,y in metres (world frame, origin bottom-left)")
ap.add_argument("--goal", required=True, help="cell ID, or x,y in metres")
ap.add_argument("--prefix", default="wsn")
ap.add_argument("--duration", type=float, default=60.0, help="give up after this many seconds")
ap.add_argument("--speed", type=float, default=0.3, help="m/s")
ap.add_argument("--stale-s", type=float, default=1.0, help="stop without plan messages this long")
ap.add_argument("--zenoh-config", default=None, help="Zenoh config file (secure init: DIR/robot-ID/zenoh.json5)")
args = ap.parse_args()
try:
    x, y = (float(v) for v in args.start.split(","))
    gx = args.goal.split(",")
    goal = {"cell": int(gx[0])} if len(gx) == 1 else {"x": float(gx[0]), "y": float(gx[1])}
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
base, lock = f"{args.prefix}/robots/{args.robot_id}", threading.Lock()
plan = {"id": None, "ep": None, "wps": [], "k": 0, "heard": -math.inf}  # current plan, progress


def on_path(sample: zenoh.Sample) -> None:  # runs on a Zenoh thread
    try:
        msg = json.loads(sample.payload.to_bytes())
        pid, ep, wps = int(msg["plan_id"]), msg.get("ccd_epoch"), [(float(p[0]), float(p[1])) for p in msg["waypoints"]]
    except (ValueError, KeyError, TypeError, IndexError):
        return  # malformed: ignore
    with lock:
        if plan["id"] is not None and ep == plan["ep"] and pid < plan["id"]:
            return  # late: an older plan of the same CCD (plan ids grow within one CCD epoch)
        if (pid, ep) != (plan["id"], plan["ep"]):  # new plan; waypoint 0 is where the CCD saw us
            plan.update(id=pid, ep=ep, wps=wps, k=min(1, len(wps) - 1) if wps else 0)
            print(f"plan {pid} ({msg.get('reason')}): {len(wps)} waypoints", flush=True)
        plan["heard"] = time.time()  # the same id again is a keep-alive


with session:
    qos = dict(encoding=zenoh.Encoding.APPLICATION_JSON, priority=zenoh.Priority.REAL_TIME,
               congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    pose_pub, goal_pub = (session.declare_publisher(f"{base}/{k}", **qos) for k in ("pose", "goal"))
    session.declare_subscriber(f"{base}/path", on_path)
    t0 = tick = time.time()
    last_goal, theta, arrived = -math.inf, 0.0, False
    while not arrived and time.time() - t0 < args.duration:
        now = time.time()
        with lock:
            if plan["id"] is None and now - last_goal >= GOAL_RESEND_S:  # until the first plan
                goal_pub.put(json.dumps(goal))
                last_goal = now
            step = args.speed / RATE_HZ if now - plan["heard"] <= args.stale_s else 0.0
            while step > 0 and plan["k"] < len(plan["wps"]):  # move along the plan
                wx, wy = plan["wps"][plan["k"]]
                d = math.hypot(wx - x, wy - y)
                if d > 0:
                    theta = math.atan2(wy - y, wx - x)
                if d <= step:
                    x, y, step = wx, wy, step - d
                    plan["k"] += 1
                    arrived = plan["k"] == len(plan["wps"])
                else:
                    x, y, step = x + (wx - x) * step / d, y + (wy - y) * step / d, 0.0
        pose_pub.put(json.dumps({"x": x, "y": y, "theta": theta, "stamp": now}))
        tick += 1.0 / RATE_HZ
        time.sleep(max(0.0, tick - time.time()))
    print(json.dumps({"robot_id": args.robot_id, "arrived": arrived, "x": round(x, 3),
                      "y": round(y, 3), "elapsed_s": round(time.time() - t0, 2)}), flush=True)
    time.sleep(0.1)  # let the last pose leave: close() discards queued samples
raise SystemExit(0 if arrived else 1)
