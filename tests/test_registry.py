"""Sensor registry: who hosts which sensor, and which readings the CCD accepts."""

from __future__ import annotations

import numpy as np
import pytest

from wsn_common.config import config_from_dict
from wsn_common.geometry import scenario_sensors
from wsn_common.protocol import SensorAnnouncement, SensorInfo, decode_readings, encode_readings
from ccd_server.mapping.registry import (
    REASON_BAD_STAMP,
    REASON_NODE_DEAD,
    REASON_NOT_HOSTED,
    REASON_OUT_OF_RANGE,
    REASON_STALE_SEQ,
    REASON_SEQ_JUMP,
    REASON_STALE_STAMP,
    REASON_UNKNOWN_SENSOR,
    REFUSED_EMPTY,
    REFUSED_KEY_MISMATCH,
    REFUSED_NO_TOKEN,
    SensorRegistry,
)

# 0.5 m x 0.5 m: 2 x 2 cells, sensors 0..15 (4 per cell), max range 0.3 m
CFG = config_from_dict({"area": {"width_m": 0.5, "height_m": 0.5}})
SENSORS = scenario_sensors(CFG)
MAX_R = float(CFG.sensor_model.max_range_m)


def info(sid: int, **change) -> SensorInfo:
    i = int(SENSORS.index_of([sid])[0])
    d = dict(id=sid, x_m=float(SENSORS.x_m[i]), y_m=float(SENSORS.y_m[i]),
             heading_rad=float(SENSORS.heading_rad[i]),
             aperture_deg=float(np.rad2deg(SENSORS.aperture_rad[i])), max_range_m=float(SENSORS.max_range_m[i]))
    d.update(change)
    return SensorInfo(**d)


def announcement(node: str, ids, **change) -> SensorAnnouncement:
    return SensorAnnouncement(node_id=node, stamp=0.0, sensors=[info(s, **change) for s in ids])


def batch(sensor_id, seq, stamp=None, range_m=None) -> np.ndarray:
    """Wire round trip, as the CCD sees it."""
    sid = np.atleast_1d(sensor_id)
    n = sid.size
    seq = np.broadcast_to(seq, (n,))
    stamp = np.broadcast_to(1.0 if stamp is None else stamp, (n,))
    range_m = np.broadcast_to(0.1 if range_m is None else range_m, (n,))
    return decode_readings(encode_readings(sid, seq, stamp, range_m))


def announce(reg: SensorRegistry, ann: SensorAnnouncement):
    """An honest node: its liveliness token is seen before its announcement is applied."""
    reg.node_alive(ann.node_id)
    return reg.announce(ann)


@pytest.fixture
def reg() -> SensorRegistry:
    r = SensorRegistry(SENSORS, CFG.ccd.placement_tolerance_m)
    assert announce(r, announcement("n0", range(8))).accepted == list(range(8))
    return r


# ---- announcements -------------------------------------------------------------------------------------


def test_fresh_announcement_accepted(reg):
    assert reg.alive_nodes == {"n0"}
    np.testing.assert_array_equal(reg.hosted_by("n0"), SENSORS.index_of(range(8)))
    assert reg.sensors_known() == 8 and reg.sensors_alive() == 8


def test_unknown_sensor_id_rejected(reg):
    res = announce(reg, announcement("n1", [8]).model_copy(update={"sensors": [info(8), info(8, id=999)]}))
    assert res.accepted == [8]
    assert res.rejected == [(999, "unknown sensor id")]


@pytest.mark.parametrize("change,word", [
    ({"x_m": 0.01}, "position"),          # 1 cm off, tolerance 1 mm
    ({"heading_rad": 0.5}, "heading"),
    ({"aperture_deg": 60.0}, "aperture"),
    ({"max_range_m": 0.5}, "max range"),
])
def test_placement_mismatch_rejected_with_reason(change, word):
    reg = SensorRegistry(SENSORS, CFG.ccd.placement_tolerance_m)
    sid = 12  # cell 4 (bottom-right), top-left corner at (0.25, 0.25)
    res = announce(reg, announcement("n0", [sid], **change))
    assert res.accepted == []
    assert len(res.rejected) == 1 and res.rejected[0][0] == sid and word in res.rejected[0][1]
    assert reg.sensors_known() == 0


def test_placement_within_tolerance_and_heading_wrap_accepted():
    reg = SensorRegistry(SENSORS, 1e-3)
    i = int(SENSORS.index_of([0])[0])
    ann = SensorAnnouncement(node_id="n0", stamp=0.0, sensors=[
        info(0, x_m=float(SENSORS.x_m[i]) + 5e-4, heading_rad=float(SENSORS.heading_rad[i]) + 2 * np.pi)])
    assert announce(reg, ann).accepted == [0]


def test_sensor_of_another_live_node_rejected(reg):
    res = announce(reg, announcement("n1", [7, 8]))
    assert res.accepted == [8]
    assert res.rejected == [(7, "already hosted by node 'n0'")]
    assert int(SENSORS.index_of([7])[0]) in reg.hosted_by("n0")


def test_sensor_of_a_dead_node_can_be_taken_over(reg):
    gone = reg.node_dead("n0")
    np.testing.assert_array_equal(np.sort(gone), SENSORS.index_of(range(8)))
    assert reg.sensors_known() == 0 and reg.alive_nodes == set()
    assert announce(reg, announcement("n1", [7])).accepted == [7]


def test_re_announce_releases_dropped_sensors(reg):
    res = announce(reg, announcement("n0", [0, 1, 2]))
    assert res.accepted == [0, 1, 2]
    np.testing.assert_array_equal(reg.hosted_by("n0"), SENSORS.index_of([0, 1, 2]))
    # the released sensors are free for another node, and n0's readings of them are refused
    assert announce(reg, announcement("n1", [5])).accepted == [5]
    v = reg.validate("n0", batch([5], 0))
    assert v.index.size == 0 and v.rejected == {REASON_NOT_HOSTED: 1}


def test_node_dead_unknown_node():
    reg = SensorRegistry(SENSORS)
    assert reg.node_dead("ghost").size == 0


def test_sensors_alive_counts_only_live_nodes(reg):
    announce(reg, announcement("n1", [8, 9]))
    assert reg.sensors_alive() == 10
    reg.node_dead("n1")
    assert reg.sensors_alive() == 8 and reg.sensors_known() == 8


# ---- readings ----------------------------------------------------------------------------------------------


def test_good_batch_accepted(reg):
    v = reg.validate("n0", batch([0, 3, 7], [0, 0, 0], [1.0, 1.1, 1.2], [0.1, 0.2, MAX_R]))
    np.testing.assert_array_equal(v.index, SENSORS.index_of([0, 3, 7]))
    np.testing.assert_allclose(v.range_m, [0.1, 0.2, MAX_R], rtol=1e-6)
    np.testing.assert_allclose(v.stamp, [1.0, 1.1, 1.2])
    assert v.rejected == {} and v.n_rejected == 0 and v.lost == 0


def test_empty_batch(reg):
    v = reg.validate("n0", batch(np.zeros(0, int), 0))
    assert v.index.size == 0 and v.n_rejected == 0


def test_no_echo_nan_accepted(reg):
    v = reg.validate("n0", batch([2], 0, range_m=np.nan))
    assert v.index.tolist() == [int(SENSORS.index_of([2])[0])] and np.isnan(v.range_m[0])


def test_each_bad_reading_rejected_with_its_reason(reg):
    # sensor:     1000   9 (n0 hosts 0..7)   1        2         3      4
    sid = [1000, 9, 1, 2, 3, 4]
    stamp = [1.0, 1.0, np.nan, 1.0, np.inf, 1.0]
    rng = [0.1, 0.1, 0.1, MAX_R + 0.01, 0.1, -0.05]
    v = reg.validate("n0", batch(sid, 0, stamp, rng))
    assert v.rejected == {REASON_UNKNOWN_SENSOR: 1, REASON_NOT_HOSTED: 1, REASON_BAD_STAMP: 2,
                          REASON_OUT_OF_RANGE: 2}
    assert v.index.size == 0 and v.n_rejected == 6


def test_infinite_range_rejected(reg):
    v = reg.validate("n0", batch([0], 0, range_m=np.inf))
    assert v.rejected == {REASON_OUT_OF_RANGE: 1}


def test_readings_of_a_dead_or_unknown_node(reg):
    assert reg.validate("stranger", batch([0, 1], 0)).rejected == {REASON_NODE_DEAD: 2}
    reg.node_dead("n0")
    v = reg.validate("n0", batch([0, 1], 0))
    assert v.rejected == {REASON_NODE_DEAD: 2} and v.index.size == 0


def test_stale_and_duplicate_seq_rejected_across_batches(reg):
    assert reg.validate("n0", batch([0], 5)).index.size == 1
    v = reg.validate("n0", batch([0, 0], [5, 4]))  # a duplicate and an older one
    assert v.rejected == {REASON_STALE_SEQ: 2} and v.index.size == 0 and v.lost == 0
    assert reg.validate("n0", batch([0], 6)).rejected == {}


def test_duplicate_within_one_batch_rejected(reg):
    v = reg.validate("n0", batch([1, 1, 1], [3, 3, 4]))
    assert v.rejected == {REASON_STALE_SEQ: 1} and v.index.size == 2 and v.lost == 0


def test_sequence_gaps_counted_as_lost(reg):
    reg.validate("n0", batch([0, 1], [0, 10]))  # the first reading of a sensor is no gap
    v = reg.validate("n0", batch([0, 1], [3, 11]))  # sensor 0 missed seq 1 and 2
    assert v.lost == 2 and v.index.size == 2


def test_sequence_gaps_with_several_readings_of_one_sensor_in_one_batch(reg):
    reg.validate("n0", batch([2], 0))
    # sensor 2: 1, 4, 5, 9 -> missing 2, 3, 6, 7, 8; sensor 3 (first seen): 0, 2 -> missing 1
    v = reg.validate("n0", batch([2, 3, 2, 2, 3, 2], [1, 0, 4, 5, 2, 9]))
    assert v.lost == 5 + 1 and v.index.size == 6 and v.rejected == {}
    # readings keep the batch order of each sensor
    np.testing.assert_array_equal(v.index, SENSORS.index_of([2, 3, 2, 2, 3, 2]))
    assert reg.validate("n0", batch([2, 3], [10, 3])).lost == 0


def test_seq_restarts_when_a_sensor_changes_node(reg):
    reg.validate("n0", batch([7], 50))
    reg.node_dead("n0")
    announce(reg, announcement("n1", [7]))
    v = reg.validate("n1", batch([7], 0))  # a new node counts from 0 again
    assert v.index.size == 1 and v.rejected == {} and v.lost == 0


def test_rejected_readings_do_not_advance_the_sequence(reg):
    reg.validate("n0", batch([0], 1))
    assert reg.validate("n0", batch([0], 5, stamp=np.nan)).rejected == {REASON_BAD_STAMP: 1}
    v = reg.validate("n0", batch([0], 2))
    assert v.index.size == 1 and v.lost == 0


def test_stale_reading_in_a_batch_is_not_a_gap_anchor(reg):
    reg.validate("n0", batch([0], 4))
    v = reg.validate("n0", batch([0, 0, 0], [5, 3, 6]))
    assert v.rejected == {REASON_STALE_SEQ: 1}
    assert v.lost == 0


def test_reading_older_than_an_accepted_one_in_the_batch_is_stale(reg):
    reg.validate("n0", batch([0], 4))
    v = reg.validate("n0", batch([0, 0, 0], [5, 3, 4]))
    assert v.rejected == {REASON_STALE_SEQ: 2} and v.index.size == 1


def test_last_seq_is_the_newest_accepted(reg):
    reg.validate("n0", batch([0], 6))
    reg.validate("n0", batch([0, 0], [7, 3]))
    assert reg.validate("n0", batch([0], 7)).rejected == {REASON_STALE_SEQ: 1}


# ---- a registry that trusts no message blindly (issue 11) ------------------------------------------


def test_announcement_without_a_token_is_refused_and_changes_nothing():
    reg = SensorRegistry(SENSORS, 1e-3)
    res = reg.announce(announcement("evil", [0, 1]))
    assert res.refused == REFUSED_NO_TOKEN and res.accepted == []
    assert reg.sensors_known() == 0 and reg.alive_nodes == set()


def test_empty_announcement_is_refused_and_keeps_the_sensors(reg):
    res = reg.announce(SensorAnnouncement(node_id="n0", stamp=0.0, sensors=[]))
    assert res.refused == REFUSED_EMPTY
    assert reg.sensors_alive() == 8


def test_announcement_on_another_nodes_key_is_refused(reg):
    reg.node_alive("n1")
    res = reg.announce(announcement("n1", [9]), key_node_id="n0")
    assert res.refused == REFUSED_KEY_MISMATCH and reg.hosted_by("n1").size == 0


def test_sensors_of_a_node_whose_token_went_are_free_at_once(reg):
    reg.node_dead("n0")
    assert reg.sensors_alive() == 0
    assert announce(reg, announcement("n1", range(8))).accepted == list(range(8))


def test_a_forged_seq_jump_is_not_applied_and_does_not_lock_the_real_stream(reg):
    reg.validate("n0", batch([0, 1], 10))
    v = reg.validate("n0", batch([0, 1], 4_000_000_000, range_m=np.nan))
    assert v.index.size == 0 and v.rejected == {REASON_SEQ_JUMP: 2} and v.lost == 0
    v = reg.validate("n0", batch([0, 1], 11))  # the real stream goes on at once
    assert v.index.size == 2 and v.rejected == {} and v.lost == 0
    v = reg.validate("n0", batch([0, 1], 4_000_000_001, range_m=np.nan))  # the candidate was dropped
    assert v.rejected == {REASON_SEQ_JUMP: 2}


def test_a_jumped_stream_is_adopted_after_enough_consecutive_readings(reg):
    reg.validate("n0", batch([0], 10))
    confirm = reg.resync_confirm
    for k in range(confirm - 1):
        assert reg.validate("n0", batch([0], 5_000_000 + k)).rejected == {REASON_SEQ_JUMP: 1}
    v = reg.validate("n0", batch([0], 5_000_000 + confirm - 1))
    assert v.index.size == 1 and v.lost == 0
    assert reg.validate("n0", batch([0], 11)).rejected == {REASON_SEQ_JUMP: 1}  # the old one jumps now


def test_jumps_inside_one_batch_follow_the_same_rules(reg):
    reg.validate("n0", batch([0], 10))
    v = reg.validate("n0", batch([0, 0, 0, 1], [4_000_000_000, 11, 12, 0]))
    assert v.rejected == {REASON_SEQ_JUMP: 1} and v.index.size == 3 and v.lost == 0


def test_a_shed_forged_batch_does_not_move_the_stream(reg):
    reg.validate("n0", batch([0], 10))
    reg.skip("n0", batch([0], 4_000_000_000))
    v = reg.validate("n0", batch([0], 11))
    assert v.index.size == 1 and v.lost == 0


@pytest.mark.parametrize("stamp,reason", [
    (100.0 + 10.0, REASON_BAD_STAMP), (1e300, REASON_BAD_STAMP),
    (0.0, REASON_STALE_STAMP), (-1e6, REASON_STALE_STAMP), (100.0 - 2.0, REASON_STALE_STAMP),
])
def test_stamps_far_ahead_or_older_than_the_window_are_refused(stamp, reason):
    reg = SensorRegistry(SENSORS, 1e-3, future_tolerance_s=0.5, max_age_s=1.5)
    announce(reg, announcement("n0", [0]))
    v = reg.validate("n0", batch([0], 0, stamp=stamp), now=100.0)
    assert v.rejected == {reason: 1} and v.index.size == 0
    assert reg.validate("n0", batch([0], 0, stamp=100.3), now=100.0).index.size == 1


def test_an_announcement_that_overtakes_its_token_is_applied_when_the_token_comes():
    reg = SensorRegistry(SENSORS, 1e-3)
    assert reg.announce(announcement("n0", [0, 1])).refused == REFUSED_NO_TOKEN
    assert reg.sensors_known() == 0
    res = reg.node_alive("n0")
    assert res is not None and res.accepted == [0, 1] and reg.sensors_alive() == 2
    assert reg.node_alive("n0") is None  # applied once


@pytest.mark.parametrize("flood", [1, 3, 10])
def test_a_forged_stream_flooding_faster_than_the_node_never_takes_over(flood):
    reg = SensorRegistry(SENSORS, 1e-3, resync_confirm=3, resync_silence_s=0.5)
    announce(reg, announcement("n0", [0]))
    real = forged = 0
    for k in range(100):  # the node at 20 Hz, the forger `flood` times as often
        now = 0.05 * k
        real += reg.validate("n0", batch([0], k, stamp=now), now=now).index.size
        for j in range(flood):
            forged += reg.validate("n0", batch([0], 4_000_000_000 + k * flood + j, stamp=now), now=now).index.size
    assert real == 100 and forged == 0


def test_a_jumped_stream_takes_over_once_the_current_one_fell_silent():
    reg = SensorRegistry(SENSORS, 1e-3, resync_confirm=3, resync_silence_s=0.5)
    announce(reg, announcement("n0", [0]))
    reg.validate("n0", batch([0], 10, stamp=1.0), now=1.0)
    got = [reg.validate("n0", batch([0], 900_000 + k, stamp=t), now=t).index.size
           for k, t in enumerate([1.1, 1.2, 1.3, 1.6])]
    assert got == [0, 0, 0, 1]  # confirmed after 3, adopted once the old stream was silent 0.5 s
