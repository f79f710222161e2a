"""Every decoder of the wire contract, fuzzed: random bytes and mutated valid messages.

A peer can send anything; what reaches a decoder must come out as a value or as a
``MessageError`` (counted and dropped by the shell), never as any other exception that could
kill a task. Also the CCD's whole intake of reading batches (``MapCore.on_batches``), which
must count every payload and never raise, and the key parsers that take ids from peers.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ccd_server.mapping.map_core import MapCore
from wsn_common.config import config_from_dict
from wsn_common.errors import MessageError
from wsn_common.protocol import (
    JSON_MESSAGES,
    READINGS_HEADER_SIZE,
    READING_SIZE,
    Keys,
    SensorAnnouncement,
    SensorInfo,
    decode_readings,
    encode_readings,
    peek_reading_count,
)
from wsn_common.regions import DirtyRegion
from wsn_common.tile_updates import TileUpdate, decode_tile_update, encode_tile_update

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# one valid sample of every JSON message (the PROTOCOL.md examples, and the smallest forms)
VALID_JSON: dict[str, bytes] = {
    "SensorAnnouncement": b'{"node_id": "node0", "stamp": 1.0, "sensors": [{"id": 0, "x_m": 0.0, "y_m": 5.0,'
                          b' "heading_rad": -0.785, "aperture_deg": 90.0, "max_range_m": 0.3}]}',
    "WorldCommand": b'{"op": "add", "id": "box1", "shape": {"type": "rect", "min": [1.0, 1.0], "max": [1.5, 2.0]}}',
    "WorldEvent": b'{"node_id": "node0", "obstacle_id": "box1", "op": "added", "scenario_t": 12.4, "stamp": 1.0}',
    "WorldState": b'{"node_id": "node0", "scenario_t": 12.5, "obstacles": [{"id": "b"}]}',
    "CcdStatus": json.dumps({
        "map_version": 1, "nodes_alive": 1, "sensors_alive": 1, "sensors_known": 1, "readings_received": 1,
        "readings_applied": 1, "readings_filtered": 0, "readings_rejected": 0, "readings_dropped": 0,
        "readings_lost": 0, "readings_pending": 0, "batches_malformed": 0, "uptime_s": 1.0,
        "messages_refused": {"sensors:no_token": 1}, "task_restarts": {"nav": 1}}).encode(),
    "MapUpdate": b'{"map_version": 3, "region": [0, 1, 0, 2], "shape": [2, 2], "resolution_m": 0.025,'
                 b' "safe_u8_b64": "AAE=", "stamp": 1.0}',
    "Tiling": b'{"spec": "2x1", "raster_shape": [200, 200], "stamp": 1.0, "ccd_epoch": "ab12",'
              b' "tiles": [{"id": "r0c0", "region": [0, 200, 0, 100]}]}',
    "RobotDiscs": b'{"discs": [[1.0, 2.0, 0.08]], "stamp": 1.0}',
    "Pose": b'{"x": 0.375, "y": 4.625, "theta": -0.785, "stamp": 1.0}',
    "Goal": b'{"x": 4.875, "y": 0.125, "radius_m": 0.08}',
    "PathMsg": b'{"plan_id": 5, "map_version": 1, "waypoints": [[1.0, 2.0], [3.0, 4.0]], "cost": 1.5,'
               b' "reason": "new_goal", "stamp": 1.0, "ccd_epoch": "ab12"}',
    "RobotDescription": b'{"radius_m": 0.08, "max_speed_mps": 0.5}',
    "RobotLeave": b'{"reason": "shift over"}',
    "GoalCancel": b'{}',
    "FleetState": b'{"robots": [{"id": "r1", "radius_m": 0.08, "phase": "moving", "x": 1.0, "y": 2.0,'
                  b' "goal": [3.0, 4.0], "plan_id": 7, "blocked_by": []}], "stamp": 1.0, "ccd_epoch": "ab12"}',
}


def test_every_json_message_has_a_valid_sample():
    assert set(VALID_JSON) == set(JSON_MESSAGES)
    for name, payload in VALID_JSON.items():
        JSON_MESSAGES[name].from_bytes(payload)


def only_message_errors(fn, payload) -> None:
    try:
        fn(payload)
    except MessageError:
        pass


@st.composite
def mutated(draw, valid: bytes) -> bytes:
    """A valid payload with a few bytes flipped, inserted, deleted, or truncated."""
    data = bytearray(valid)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "swap_json_value"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[i]
        elif op == "truncate":
            del data[i:]
        else:  # an odd JSON value where a value was
            odd = draw(st.sampled_from([b"1e999", b"-1", b"null", b"true", b'"x"', b"[]", b"{}",
                                        b"18446744073709551616", b"NaN", b'"\\ud800"']))
            data[i:i] = odd
    return bytes(data)


@pytest.mark.parametrize("name", sorted(JSON_MESSAGES))
@FUZZ
@given(data=st.data())
def test_json_decoders_raise_only_message_errors(name, data):
    model = JSON_MESSAGES[name]
    payload = data.draw(st.one_of(st.binary(max_size=200), mutated(VALID_JSON[name])))
    only_message_errors(model.from_bytes, payload)


@FUZZ
@given(payload=st.binary(max_size=300))
def test_the_readings_batch_decoder_raises_only_message_errors(payload):
    only_message_errors(decode_readings, payload)
    n = peek_reading_count(payload)
    assert n is None or 0 <= n <= max(0, (len(payload) - READINGS_HEADER_SIZE) // READING_SIZE)


GOOD_BATCH = encode_readings([0, 1, 2], [1, 2, 3], [1.0, 1.0, 1.0], [0.1, float("nan"), 0.2])
GOOD_UPDATE = encode_tile_update(TileUpdate(
    epoch=5, seq=3, base_seq=2, scale=1024.0, region=DirtyRegion(0, 2, 0, 2), full=False,
    index=(np.array([0, 3], np.uint32), np.array([1], np.uint32)),
    values=(np.array([7, -9], np.int64), np.array([2**40], np.int64))))


@FUZZ
@given(payload=st.one_of(mutated(GOOD_BATCH), st.binary(max_size=100).map(lambda b: GOOD_BATCH[:12] + b)))
def test_mutated_batches_decode_or_raise_message_errors(payload):
    only_message_errors(decode_readings, payload)
    n = peek_reading_count(payload)
    assert n is None or n * READING_SIZE <= len(payload)


@FUZZ
@given(payload=st.one_of(st.binary(max_size=200), mutated(GOOD_UPDATE)))
def test_the_tile_update_decoder_raises_only_message_errors(payload):
    only_message_errors(decode_tile_update, payload)


@FUZZ
@given(key=st.text(max_size=40))
def test_key_parsers_raise_only_message_errors(key):
    k = Keys("wsn")
    for fn in (k.robot_of, k.epoch_of, k.tile_of):
        only_message_errors(fn, key)
        only_message_errors(fn, f"wsn/robots/{key}/goal")
        only_message_errors(fn, f"wsn/ccd/alive/{key}")


CORE_CFG = config_from_dict({"area": {"width_m": 0.5, "height_m": 0.5}})


@pytest.fixture(scope="module")
def core() -> MapCore:
    """A CCD whose node n0 is alive and hosts every sensor, so batches reach every check."""
    c = MapCore(CORE_CFG, clock=lambda: 1.0)
    c.on_node_alive("n0")
    s = c.sensors
    c.on_announcement(SensorAnnouncement(node_id="n0", stamp=0.0, sensors=[
        SensorInfo(id=int(s.ids[i]), x_m=float(s.x_m[i]), y_m=float(s.y_m[i]), heading_rad=float(s.heading_rad[i]),
                   aperture_deg=float(np.rad2deg(s.aperture_rad[i])), max_range_m=float(s.max_range_m[i]))
        for i in range(len(s))]))
    assert c.registry.sensors_alive() == len(s)
    return c


@FUZZ
@given(payloads=st.lists(st.one_of(st.binary(max_size=120), mutated(GOOD_BATCH)), max_size=5))
def test_the_ccd_counts_any_batch_and_never_raises(core, payloads):
    before = core.counters.batches
    core.on_batches([("n0", p) for p in payloads])
    c = core.counters
    assert c.batches == before + len(payloads)
    assert c.received == c.applied + c.filtered + c.rejected + c.dropped
