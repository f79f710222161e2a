"""The wire contract (wsn_common/protocol.py), its documentation and the minimal example client."""

from __future__ import annotations

import ast
import json
import math
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from wsn_common.errors import ConfigError, MessageError
from wsn_common.protocol import (
    JSON_MESSAGES,
    MAX_READINGS_PER_BATCH,
    READING_DTYPE,
    READING_SIZE,
    READINGS_HEADER_SIZE,
    CcdStatus,
    Goal,
    Keys,
    MapUpdate,
    NoPathDetail,
    PathMsg,
    PlanReason,
    Pose,
    SensorAnnouncement,
    WorldCommand,
    decode_readings,
    encode_readings,
    json_schemas,
    peek_reading_count,
)

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "PROTOCOL.md"
SCHEMAS = ROOT / "docs" / "schemas"
EXAMPLE = ROOT / "examples" / "minimal_robot.py"


# ---- readings codec ---------------------------------------------------------------------------


def test_record_and_header_sizes():
    assert READINGS_HEADER_SIZE == 12
    assert READING_SIZE == 20
    assert [READING_DTYPE.fields[n][1] for n in ("sensor_id", "seq", "stamp", "range_m")] == [0, 4, 8, 16]


def test_round_trip_with_no_echo():
    ids = np.array([7, 8, 4_000_000_000], dtype=np.int64)
    seq = np.array([42, 0, 2**32 - 1], dtype=np.int64)
    stamp = np.array([1700000000.5, 1700000000.75, 1.0])
    rng = np.array([0.125, np.nan, 0.3])  # sensor 8 heard no echo
    rec = decode_readings(encode_readings(ids, seq, stamp, rng))
    assert rec.dtype == READING_DTYPE and rec.shape == (3,)
    assert rec["sensor_id"].tolist() == ids.tolist()
    assert rec["seq"].tolist() == seq.tolist()
    assert rec["stamp"].tolist() == stamp.tolist()  # f64: exact
    assert rec["range_m"][0] == np.float32(0.125)
    assert math.isnan(rec["range_m"][1])
    assert rec["range_m"][2] == np.float32(0.3)


def test_empty_batch_is_a_bare_header():
    payload = encode_readings([], [], [], [])
    assert payload == b"WSNR\x01\x00\x00\x00\x00\x00\x00\x00"
    rec = decode_readings(payload)
    assert rec.shape == (0,) and rec.dtype == READING_DTYPE
    assert peek_reading_count(payload) == 0


def test_byte_layout_is_little_endian_by_hand():
    payload = encode_readings([7], [42], [1700000000.5], [0.125])
    assert payload[:12] == struct.pack("<4sBBHI", b"WSNR", 1, 0, 0, 1)
    assert payload[12:] == struct.pack("<IIdf", 7, 42, 1700000000.5, 0.125)
    # and a batch packed by hand (as another language would) decodes
    hand = struct.pack("<4sBBHI", b"WSNR", 1, 0, 0, 2) + struct.pack("<IIdf", 3, 9, 2.5, 0.25) \
        + struct.pack("<IIdf", 4, 1, 2.5, float("nan"))
    rec = decode_readings(hand)
    assert rec["sensor_id"].tolist() == [3, 4] and rec["seq"].tolist() == [9, 1]
    assert rec["range_m"][0] == 0.25 and math.isnan(rec["range_m"][1])


def test_doc_hex_example_matches_the_encoder():
    text = DOC.read_text(encoding="utf-8")
    block = re.search(r"```\n(57 53 4e 52 .*?)```", text, re.S).group(1)
    hexes = " ".join(line.split("   ")[0] for line in block.strip().splitlines())
    doc_bytes = bytes.fromhex(hexes)
    assert doc_bytes == encode_readings([7, 8], [42, 0], [1700000000.5] * 2, [0.125, np.nan])


def test_decoded_records_are_a_private_copy():
    payload = bytearray(encode_readings([1], [0], [1.0], [0.1]))
    rec = decode_readings(payload)
    payload[12] = 99  # the buffer is reused by the transport
    assert rec["sensor_id"][0] == 1
    rec["seq"][0] = 5  # and the copy is writable
    assert rec["seq"][0] == 5


def test_encoder_refuses_oversized_batches():
    n = MAX_READINGS_PER_BATCH + 1
    with pytest.raises(ConfigError):
        encode_readings(np.zeros(n, np.uint32), np.zeros(n, np.uint32), np.zeros(n), np.zeros(n))


GOOD = encode_readings([1, 2], [0, 0], [1.0, 1.0], [0.1, np.nan])


@pytest.mark.parametrize(
    "payload, count",
    [
        (b"", None),                                     # empty
        (GOOD[:11], None),                               # shorter than the header
        (b"WSNX" + GOOD[4:], None),                      # bad magic
        (GOOD[:4] + b"\x02" + GOOD[5:], 2),              # bad version
        (GOOD[:-1], 1),                                  # one byte short: 1 whole record left
        (GOOD + b"\x00", 2),                             # one byte too many
        (GOOD[:-READING_SIZE], 1),                       # a whole record missing
        (GOOD[:8] + struct.pack("<I", 3) + GOOD[12:], 2),  # count says 3, carries 2
        (GOOD[:8] + struct.pack("<I", 2**32 - 1), 0),    # a bare header claiming 2**32 - 1
    ],
)
def test_malformed_batches_raise_message_error(payload, count):
    with pytest.raises(MessageError):
        decode_readings(payload)
    assert peek_reading_count(payload) == count  # what the CCD counts: never more than it carries


# ---- JSON messages ----------------------------------------------------------------------------

POSE = {"x": 1.0, "y": 2.0, "theta": 0.5, "stamp": 1700000000.0}
PATH = {"plan_id": 3, "map_version": 10, "waypoints": [[0.5, 0.5], [1.0, 0.5]], "cost": 0.5,
        "reason": "new_goal", "stamp": 1700000000.0}
SAMPLES = {
    "Pose": POSE,
    "Goal": {"cell": 400},
    "PathMsg": PATH,
    "WorldCommand": {"op": "remove", "id": "box1"},
    "SensorAnnouncement": {"node_id": "node0", "stamp": 1.0, "sensors": [
        {"id": 0, "x_m": 0.0, "y_m": 5.0, "heading_rad": -0.785, "aperture_deg": 90.0, "max_range_m": 0.3}]},
    "WorldEvent": {"node_id": "node0", "obstacle_id": "b", "op": "added", "scenario_t": 1.0, "stamp": 2.0},
    "WorldState": {"node_id": "node0", "scenario_t": 1.0, "obstacles": []},
    "MapUpdate": {"map_version": 1, "region": [0, 1, 0, 2], "shape": [200, 200], "resolution_m": 0.025,
                  "safe_u8_b64": "AP8=", "stamp": 1.0},
    "CcdStatus": {"map_version": 0, "nodes_alive": 0, "sensors_alive": 0, "sensors_known": 0,
                  "readings_received": 0, "readings_applied": 0, "readings_filtered": 0,
                  "readings_rejected": 0, "readings_dropped": 0, "readings_lost": 0,
                  "readings_pending": 0, "batches_malformed": 0, "uptime_s": 0.0},
    "Tiling": {"spec": "2x1", "raster_shape": [200, 200], "stamp": 1.0,
               "tiles": [{"id": "r0c0", "region": [0, 200, 0, 100]}, {"id": "r0c1", "region": [0, 200, 100, 200]}]},
    "RobotDiscs": {"discs": [[1.0, 2.0, 0.08]], "stamp": 1.0},
    "RobotDescription": {"radius_m": 0.08, "max_speed_mps": 0.5},
    "RobotLeave": {"reason": "shift over"},
    "GoalCancel": {},
    "FleetState": {"robots": [{"id": "r1", "radius_m": 0.08, "phase": "waiting", "x": 1.0, "y": 2.0,
                               "goal": [3.0, 4.0], "blocked_by": ["r2"]}],
                   "stamp": 1.0, "ccd_epoch": "3f9c2a7d41b06e85"},
}


def test_samples_cover_every_message():
    assert set(SAMPLES) == set(JSON_MESSAGES)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_json_round_trip(name):
    model = JSON_MESSAGES[name]
    msg = model.from_bytes(json.dumps(SAMPLES[name]).encode())
    again = model.from_bytes(msg.to_bytes())
    assert again == msg
    assert b"null" not in msg.to_bytes()  # optional fields are omitted, not null


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_unknown_fields_are_refused(name):
    data = dict(SAMPLES[name], colour="red")
    with pytest.raises(MessageError, match="colour"):
        JSON_MESSAGES[name].from_bytes(json.dumps(data).encode())


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_refused(token):
    with pytest.raises(MessageError, match="x"):
        Pose.from_bytes(f'{{"x": {token}, "y": 1.0, "stamp": 1.0}}'.encode())
    with pytest.raises(MessageError):
        Goal.from_bytes(f'{{"x": 1.0, "y": {token}}}'.encode())
    with pytest.raises(MessageError):
        PathMsg.from_bytes(json.dumps(PATH).replace("0.5]]", f"{token}]]").encode())
    with pytest.raises(ValidationError):  # the CCD cannot build one either
        Pose(x=float("nan"), y=0.0, stamp=1.0)


@pytest.mark.parametrize("payload", [b"", b"not json", b"\xff\xfe", b"[1, 2]", b'"x"', b"{"])
def test_garbage_is_a_message_error(payload):
    with pytest.raises(MessageError):
        Pose.from_bytes(payload)


@pytest.mark.parametrize(
    "goal",
    [
        {},                                   # neither point nor cell
        {"x": 1.0},                           # x without y
        {"y": 1.0},                           # y without x
        {"x": 1.0, "y": 1.0, "cell": 3},      # both
        {"x": 1.0, "cell": 3},                # half a point and a cell
        {"cell": 0},                          # cell IDs start at 1
        {"cell": -5},
        {"cell": 3, "radius_m": 0},           # footprint radius must be positive
        {"cell": 3, "radius_m": 10.5},        # and at most 10 m
    ],
)
def test_bad_goals_are_refused(goal):
    with pytest.raises(MessageError):
        Goal.from_bytes(json.dumps(goal).encode())


def test_good_goals():
    assert Goal.from_bytes(b'{"cell": 1}').cell == 1
    g = Goal.from_bytes(b'{"x": 4.875, "y": 0.125, "radius_m": 0.08}')
    assert (g.x, g.y, g.radius_m, g.cell) == (4.875, 0.125, 0.08, None)
    assert json.loads(Goal(cell=400).to_bytes()) == {"cell": 400}


def test_world_command_shape_rules():
    add = {"op": "add", "id": "p", "shape": {"type": "circle", "center": [2.5, 2.5], "radius": 0.3}}
    assert WorldCommand.from_bytes(json.dumps(add).encode()).shape.radius == 0.3
    with pytest.raises(MessageError):
        WorldCommand.from_bytes(b'{"op": "add", "id": "p"}')  # add needs a shape
    with pytest.raises(MessageError):
        WorldCommand.from_bytes(json.dumps(dict(add, op="remove")).encode())  # remove takes none
    with pytest.raises(MessageError):
        WorldCommand.from_bytes(json.dumps(dict(add, op="move")).encode())
    bad_rect = {"op": "add", "id": "r", "shape": {"type": "rect", "min": [2, 1], "max": [1, 2]}}
    with pytest.raises(MessageError):
        WorldCommand.from_bytes(json.dumps(bad_rect).encode())


def test_announcement_and_path_field_rules():
    ann = SAMPLES["SensorAnnouncement"]
    with pytest.raises(MessageError):
        SensorAnnouncement.from_bytes(json.dumps(dict(ann, node_id="a/b")).encode())
    bad_sensor = dict(ann["sensors"][0], aperture_deg=0)
    with pytest.raises(MessageError):
        SensorAnnouncement.from_bytes(json.dumps(dict(ann, sensors=[bad_sensor])).encode())
    with pytest.raises(MessageError):
        PathMsg.from_bytes(json.dumps(dict(PATH, plan_id=-1)).encode())
    with pytest.raises(MessageError):
        PathMsg.from_bytes(json.dumps(dict(PATH, waypoints=[[1.0, 2.0, 3.0]])).encode())
    no_path = PathMsg.from_bytes(json.dumps(dict(PATH, waypoints=[], reason="no_path", cost=1e300)).encode())
    assert no_path.waypoints == []
    with pytest.raises(MessageError):
        MapUpdate.from_bytes(json.dumps(dict(SAMPLES["MapUpdate"], region=[0, 1, 2])).encode())
    assert CcdStatus.from_bytes(json.dumps(SAMPLES["CcdStatus"]).encode()).robots == []


# ---- keys -------------------------------------------------------------------------------------


def test_default_keys():
    k = Keys()
    assert (k.readings("node0"), k.node_token("node0"), k.sensors("node0")) == (
        "wsn/readings/node0", "wsn/nodes/node0", "wsn/sensors/node0")
    assert (k.world_commands, k.world_events("n"), k.world_state("n")) == (
        "wsn/world/obstacles", "wsn/world/events/n", "wsn/world/state/n")
    assert (k.ccd_map, k.ccd_status, k.ccd_map_updates) == (
        "wsn/ccd/map", "wsn/ccd/status", "wsn/ccd/map/updates")
    assert (k.robot_pose("r1"), k.robot_goal("r1"), k.robot_path("r1")) == (
        "wsn/robots/r1/pose", "wsn/robots/r1/goal", "wsn/robots/r1/path")
    assert (k.readings_all, k.robot_pose_all) == ("wsn/readings/*", "wsn/robots/*/pose")


def test_prefix_is_normalised_and_may_have_levels():
    k = Keys("/lab/a/")
    assert k.prefix == "lab/a"
    assert k.robot_goal("r_2") == "lab/a/robots/r_2/goal"
    assert k.robot_of("lab/a/robots/r_2/goal") == "r_2"
    assert k.last_segment(k.readings("n-1")) == "n-1"


def test_robot_of():
    k = Keys()
    assert k.robot_of("wsn/robots/mini/pose") == "mini"
    assert k.robot_of(k.robot_path("A-9")) == "A-9"
    for key in ("wsn/robots", "wsn/robots/r1", "wsn/sensors/r1/pose", "wsn/readings/node0"):
        with pytest.raises(MessageError):
            k.robot_of(key)


@pytest.mark.parametrize("bad", ["", "a b", "a/b", "*", "**", "r$1", "x" * 65])
def test_bad_ids_are_refused(bad):
    k = Keys()
    for helper in (k.readings, k.node_token, k.sensors, k.world_events, k.world_state,
                   k.robot_pose, k.robot_goal, k.robot_path):
        with pytest.raises(MessageError):
            helper(bad)


# ---- schemas and docs -------------------------------------------------------------------------


def test_committed_schemas_equal_generated_ones():
    fresh = json_schemas()
    committed = {p.name[: -len(".schema.json")]: json.loads(p.read_text(encoding="utf-8"))
                 for p in SCHEMAS.glob("*.schema.json")}
    regenerate = "regenerate: python -m wsn_common.protocol --write-schemas docs/schemas"
    assert set(committed) == set(fresh), regenerate
    for name, schema in fresh.items():
        assert committed[name] == json.loads(json.dumps(schema)), f"{name}.schema.json is stale; {regenerate}"


def test_doc_names_every_key_and_message():
    text = DOC.read_text(encoding="utf-8")
    for key in ("{p}/readings/{node_id}", "{p}/nodes/{node_id}", "{p}/sensors/{node_id}",
                "{p}/world/obstacles", "{p}/world/events/{node_id}", "{p}/world/state/{node_id}",
                "{p}/ccd/map", "{p}/ccd/status", "{p}/ccd/map/updates",
                "{p}/robots/{robot_id}/pose", "{p}/robots/{robot_id}/goal", "{p}/robots/{robot_id}/path",
                "{p}/robots/{robot_id}/join", "{p}/robots/{robot_id}/leave", "{p}/robots/{robot_id}/cancel",
                "{p}/robots/{robot_id}/alive", "{p}/ccd/fleet"):
        assert f"`{key}`" in text, key
    for name in JSON_MESSAGES:
        assert f"`{name}`" in text, name


def doc_table_after(anchor: str) -> list[str]:
    """First-column values (backticks stripped) of the first table after ``<a id="anchor">``."""
    lines = DOC.read_text(encoding="utf-8").splitlines()
    start = lines.index(f'<a id="{anchor}"></a>')
    rows, in_table = [], False
    for line in lines[start + 1:]:
        if line.startswith("|"):
            in_table = True
            rows.append(line)
        elif in_table:
            break
    assert len(rows) >= 3 and set(rows[1]) <= set("|-: "), f"no table after {anchor}"
    return [r.split("|")[1].strip().strip("`") for r in rows[2:]]


@pytest.mark.parametrize("anchor, enum", [("plan-reasons", PlanReason), ("no-path-details", NoPathDetail)])
def test_doc_tables_list_exactly_the_enum_values(anchor, enum):
    listed = doc_table_after(anchor)
    assert len(listed) == len(set(listed)), f"duplicate rows in the {anchor} table"
    assert set(listed) == {m.value for m in enum}, f"docs/PROTOCOL.md {anchor} table vs {enum.__name__}"


def test_path_messages_accept_only_the_plan_reasons():
    msg = dict(plan_id=1, map_version=0, waypoints=[], cost=-1.0, reason="no_path", stamp=0.0,
               detail=NoPathDetail.UNREACHABLE)
    assert PathMsg.model_validate(msg).reason is PlanReason.NO_PATH
    with pytest.raises(ValidationError):
        PathMsg.model_validate({**msg, "reason": "because"})


_DOC_PATH = re.compile(r"`((?:wsn_common|ccd_server|sensor_nodes|robot_client|examples)/[\w/]*\.py)"
                       r"(?::([\w.]+))?`")
_DOC_MODULE = re.compile(r"\b((?:wsn_common|ccd_server|sensor_nodes|robot_client)(?:\.\w+)+)")


def _defines(source: str, name: str) -> bool:
    return re.search(rf"^\s*(?:class|def)\s+{name}\b|^{name}\s*[:=]", source, re.M) is not None


def test_doc_module_paths_match_the_layout():
    text = DOC.read_text(encoding="utf-8")
    paths = _DOC_PATH.findall(text)
    assert len(paths) >= 10  # the doc does point into the code
    for path, names in paths:
        file = ROOT / path
        assert file.is_file(), f"docs/PROTOCOL.md names {path}, which does not exist"
        source = file.read_text(encoding="utf-8")
        for name in filter(None, (names or "").split(".")):
            assert _defines(source, name), f"docs/PROTOCOL.md names {path}:{names}; {name} is not in it"
    for dotted in _DOC_MODULE.findall(text):  # e.g. python -m wsn_common.protocol
        parts = dotted.split(".")
        as_file = ROOT.joinpath(*parts).with_suffix(".py")
        assert as_file.is_file() or (ROOT.joinpath(*parts) / "__init__.py").is_file(), \
            f"docs/PROTOCOL.md names module {dotted}, which does not exist"


# ---- the minimal example client ---------------------------------------------------------------


def test_example_is_small_and_self_contained():
    source = EXAMPLE.read_text(encoding="utf-8")
    assert len(source.splitlines()) < 100
    imported = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "no relative imports"
            imported.add(node.module.split(".")[0])
    assert not imported & {"ccd_server", "sensor_nodes", "robot_client"}
    assert imported <= {"zenoh", "json"} | set(sys.stdlib_module_names)
    assert "zenoh" in imported


def test_example_follows_a_plan_from_a_fake_ccd(endpoint, net):
    """Play the CCD: check the example's goal and poses against our models, send it a plan."""
    from wsn_common.io.zenoh_bus import Bus

    k = Keys("t1")
    start, goal = (1.0, 1.0), (1.3, 1.4)
    wps = [list(start), [1.3, 1.0], list(goal)]  # an L: right 0.3 m, then up 0.4 m
    lock = threading.Lock()
    goals, poses = [], []

    def on_goal(key, payload):
        with lock:
            goals.append((k.robot_of(key), Goal.from_bytes(payload)))

    def on_pose(key, payload):
        with lock:
            poses.append(Pose.from_bytes(payload))

    with Bus.open(net, listen=[endpoint], connect=[]) as ccd:
        ccd.subscribe(k.robot_goal_all, on_goal)
        ccd.subscribe(k.robot_pose_all, on_pose)
        proc = subprocess.Popen(
            [sys.executable, str(EXAMPLE), "--connect", endpoint, "--robot-id", "ex1", "--prefix", "t1",
             "--start", "1.0,1.0", "--goal", "1.3,1.4", "--speed", "1.0", "--duration", "15"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            plan = PathMsg(plan_id=5, map_version=1, waypoints=wps, cost=0.7, reason="new_goal", stamp=0.0)
            while proc.poll() is None:  # answer once a goal came, keep the plan alive
                with lock:
                    have_goal = bool(goals)
                if have_goal:
                    ccd.put(k.robot_path("ex1"), plan.model_copy(update={"stamp": time.time()}).to_bytes(),
                            command=True)
                time.sleep(0.2)
            out, err = proc.communicate(timeout=5)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["arrived"] is True
    assert (summary["x"], summary["y"]) == pytest.approx(goal, abs=1e-3)
    assert goals[0][0] == "ex1" and (goals[0][1].x, goals[0][1].y) == goal
    assert len(goals) <= 5  # re-sent only until the first plan
    assert (poses[0].x, poses[0].y) == start
    assert (poses[-1].x, poses[-1].y) == pytest.approx(goal, abs=1e-9)
    # it drove along the L (through the corner, never across the diagonal)
    assert max(p.x for p in poses) <= 1.3 + 1e-9
    assert any(p.x == pytest.approx(1.3) and p.y < 1.05 for p in poses)
    # 20 Hz poses: 0.7 m at 1 m/s is about 14 poses while moving
    moving = [p for p in poses if (p.x, p.y) != start and (p.x, p.y) != goal]
    assert 10 <= len(moving) <= 16


def test_tile_keys():
    k = Keys("site/a")
    assert k.tile_readings("r0c1", "node3") == "site/a/tiles/r0c1/readings/node3"
    assert k.tile_readings_all("r0c1") == "site/a/tiles/r0c1/readings/*"
    assert k.tile_of(k.tile_sums("r1c0")) == "r1c0"
    assert k.tile_of(k.tile_status("r1c0")) == "r1c0"
    with pytest.raises(MessageError):
        k.tile_of("site/a/robots/x/pose")
    with pytest.raises(MessageError):
        k.tile_sums("bad/id")


def test_robot_and_ccd_ids_from_keys_are_checked():
    k = Keys("wsn")
    assert k.robot_of("wsn/robots/r1/goal") == "r1"
    with pytest.raises(MessageError):
        k.robot_of("wsn/robots/r.odd/goal")
    assert k.epoch_of(k.ccd_alive("3f9c2a7d41b06e85")) == "3f9c2a7d41b06e85"
    for bad in ("wsn/ccd/alive", "wsn/ccd/alive/a/b", "wsn/ccd/alive/a.b", "other/ccd/alive/a"):
        with pytest.raises(MessageError):
            k.epoch_of(bad)
