"""MapCore, sans-IO: wire bytes and announcements in, map, counters and the map file out."""

from __future__ import annotations

import io

import numpy as np
import pytest

from wsn_common.config import config_from_dict
from ccd_server.mapping.map_core import MapCore
from wsn_common.protocol import READINGS_HEADER_SIZE, SensorAnnouncement, SensorInfo, encode_readings
from wsn_common.cone_geometry import first_hit_circles

# 1 m x 1 m: 4 x 4 cells, 64 corner sensors, 40 x 40 raster points of 2.5 cm
CFG = config_from_dict({"area": {"width_m": 1.0, "height_m": 1.0}, "aggregation": {"window_s": 30.0}})
DOCUMENTED_KEYS = {"E", "O", "A", "I", "S", "U", "cell_id", "occupancy", "logodds", "truth", "x_m", "y_m",
                   "resolution_m", "safe_threshold", "robot_radius_m", "map_version", "occupancy_grid",
                   "origin_m", "frame_id"}


def announcement(core: MapCore, node: str, positions) -> SensorAnnouncement:
    """The node's announcement, its liveliness token seen first (as an honest node's is)."""
    core.on_node_alive(node)
    s = core.sensors
    return SensorAnnouncement(node_id=node, stamp=0.0, sensors=[
        SensorInfo(id=int(s.ids[i]), x_m=float(s.x_m[i]), y_m=float(s.y_m[i]),
                   heading_rad=float(s.heading_rad[i]), aperture_deg=float(np.rad2deg(s.aperture_rad[i])),
                   max_range_m=float(s.max_range_m[i]))
        for i in positions])


@pytest.fixture
def core() -> MapCore:
    c = MapCore(CFG)
    half = len(c.sensors) // 2
    assert len(c.on_announcement(announcement(c, "n0", range(half))).accepted) == half
    assert len(c.on_announcement(announcement(c, "n1", range(half, len(c.sensors)))).accepted) == half
    return c


def assert_accounting(core: MapCore) -> None:
    c = core.counters
    assert c.received == c.applied + c.filtered + c.rejected + c.dropped
    st = core.status()
    assert st.readings_received == (st.readings_applied + st.readings_filtered + st.readings_rejected
                                    + st.readings_dropped)
    assert sum(st.rejected_reasons.values()) == st.readings_rejected


def one_round(core: MapCore, positions, seq: int, stamp: float, ranges) -> bytes:
    ids = core.sensors.ids[np.asarray(positions)]
    n = ids.size
    return encode_readings(ids, np.full(n, seq), np.full(n, stamp), np.broadcast_to(ranges, (n,)))


# ---- accounting ----------------------------------------------------------------------------------------


def test_mixed_good_and_bad_batches_balance(core):
    good0 = one_round(core, range(32), 0, 1.0, 0.2)            # 32 applied
    good1 = one_round(core, range(32, 64), 0, 1.0, np.nan)     # 32 applied (no echo)
    foreign = one_round(core, range(32, 40), 1, 1.1, 0.2)      # n0 sends n1's sensors: 8 rejected
    stale = one_round(core, range(4), 0, 1.2, 0.2)             # seq 0 again: 4 rejected
    mixed = encode_readings([0, 1, 999, 2], [1, 1, 1, 1], [1.3, np.nan, 1.3, 1.3], [0.1, 0.1, 0.1, 5.0])
    short = mixed[:-3]                                         # readable header, wrong length: the 3 whole records it holds rejected
    garbage = b"nonsense"                                      # unreadable: counted as malformed only
    dirty = core.on_batches([("n0", good0), ("n1", good1), ("n0", foreign), ("n0", stale),
                             ("n0", mixed), ("n0", short), ("n0", garbage), ("ghost", good0)])
    assert not dirty.is_empty
    c = core.counters
    assert c.batches == 8 and c.batches_malformed == 2
    assert c.received == 32 + 32 + 8 + 4 + 4 + 3 + 32
    assert c.applied == 64 + 1 and c.filtered == 0
    assert c.rejected_reasons == {
        "sensor_not_hosted_by_node": 8, "stale_or_duplicate_seq": 4, "bad_stamp": 1,
        "unknown_sensor": 1, "range_out_of_bounds": 1, "malformed_batch": 3, "node_not_alive": 32,
    }
    assert_accounting(core)


def test_drop_batch_counts_its_readings(core):
    core.on_batches([("n0", one_round(core, range(10), 0, 1.0, 0.2))])
    core.drop_batch("n0", one_round(core, range(10), 1, 1.1, 0.2))
    core.drop_batch("n0", b"\x00" * (READINGS_HEADER_SIZE - 1))  # no header to count from
    c = core.counters
    assert (c.received, c.applied, c.dropped, c.batches, c.batches_malformed) == (20, 10, 10, 3, 1)
    assert_accounting(core)
    assert core.status().readings_dropped == 10
    # the shed round's sequence numbers still count: the next round is no gap, so not "lost"
    core.on_batches([("n0", one_round(core, range(10), 2, 1.2, 0.2))])
    assert c.lost == 0 and c.applied == 20


def test_sequence_gaps_are_lost_not_received(core):
    core.on_batches([("n0", one_round(core, [0], 0, 1.0, 0.2))])
    core.on_batches([("n0", one_round(core, [0], 5, 1.1, 0.2))])
    c = core.counters
    assert c.lost == 4 and c.received == 2 and core.status().readings_lost == 4
    assert_accounting(core)


def test_an_empty_burst_changes_nothing(core):
    v = core.version
    assert core.on_batches([]).is_empty
    assert core.on_batches([("n0", encode_readings([], [], [], []))]).is_empty
    assert core.version == v and core.counters.batches == 1
    assert_accounting(core)


# ---- robot echoes ------------------------------------------------------------------------------------------


ROBOT = (0.5, 0.5, 0.08)  # the area's centre, where four cells meet


def robot_ranges(core: MapCore) -> np.ndarray:
    """What each sensor reads with only the robot in the world (NaN = no echo)."""
    s = core.sensors
    r = first_hit_circles(s.x_m, s.y_m, s.heading_rad, s.aperture_rad, s.max_range_m, *ROBOT)
    return np.where(np.isfinite(r), r, np.nan)


def feed_rounds(core: MapCore, ranges: np.ndarray, rounds: int, seq0: int = 0, t0: float = 1.0) -> None:
    half = len(core.sensors) // 2
    for k in range(rounds):
        seq, t = seq0 + k, t0 + 0.1 * k
        core.on_batches([("n0", one_round(core, range(half), seq, t, ranges[:half])),
                         ("n1", one_round(core, range(half, 2 * half), seq, t, ranges[half:]))])


def disc_mask(core: MapCore, cx: float, cy: float, radius: float) -> np.ndarray:
    X, Y = core.grid.world_points()
    return np.hypot(X - cx, Y - cy) <= radius


def test_a_robot_standing_from_the_start_clears_the_log_odds_baseline_in_front_of_it(core):
    """The baseline gets what the fuzzy map gets: a robot-explained echo is free space up to it,
    so a baseline map used for planning does not keep the robot's own start boxed in."""
    core.set_robot_discs(np.array([ROBOT]))
    r = robot_ranges(core)
    feed_rounds(core, r, 3)  # the robot was there before any other reading
    in_front = disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + 0.08) & ~disc_mask(core, *ROBOT)
    at_robot = disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + CFG.sensor_model.delta_r_m)
    assert core.logodds.logodds[in_front].min() < 0.0
    assert core.logodds.logodds[at_robot].max() <= 0.0
    assert_accounting(core)


def test_robot_echoes_are_filtered_and_leave_no_occupied_evidence(core):
    n = len(core.sensors)
    feed_rounds(core, np.full(n, np.nan), 3)  # an empty world first: free space everywhere
    core.set_robot_discs(np.array([ROBOT]))
    r = robot_ranges(core)
    n_echo = int(np.isfinite(r).sum())
    assert n_echo >= 8  # the corner sensors of the four cells around the robot see it
    feed_rounds(core, r, 5, seq0=3, t0=1.3)
    c = core.counters
    assert c.filtered == 5 * n_echo and c.applied == 3 * n + 5 * (n - n_echo) and c.rejected == 0
    assert_accounting(core)
    assert core.status().readings_filtered == 5 * n_echo
    E, O = core.map.memberships()
    at_robot = disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + CFG.sensor_model.delta_r_m)
    assert O[at_robot].max() == 0.0
    # free space is still known in front of the robot, between it and the sensors
    in_front = disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + 0.08) & ~disc_mask(core, *ROBOT)
    assert E[in_front].min() > 0.0
    # and the log-odds baseline got no occupied evidence at the robot either
    assert core.logodds.logodds[at_robot].max() <= 0.0
    # the blinded sensors' earlier evidence is held: it outlives its own stamps (1.0 .. 1.2 s)
    blind = np.flatnonzero(np.isfinite(r))
    core.expire(1.2 + CFG.aggregation.window_s + 0.25)  # cutoff 1.45 s: the robot rounds ran to 1.7 s
    fill = core.map.window_fill()
    np.testing.assert_array_equal(fill[blind], 3)
    assert core.map.memberships()[0][in_front].min() > 0.0


def test_without_robot_discs_the_robot_is_an_obstacle(core):
    r = robot_ranges(core)
    feed_rounds(core, r, 5)
    c = core.counters
    assert c.filtered == 0 and c.applied == 5 * len(r)
    _E, O = core.map.memberships()
    assert O[disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + CFG.sensor_model.delta_r_m)].max() > 0.1


# ---- nodes -------------------------------------------------------------------------------------------------


def test_dead_node_is_forgotten(core):
    half = len(core.sensors) // 2
    core.on_batches([("n0", one_round(core, range(half), 0, 1.0, 0.2)),
                     ("n1", one_round(core, range(half, 2 * half), 0, 1.0, 0.2))])
    fill = core.map.window_fill()
    assert np.all(fill == 1)
    v = core.version
    dirty = core.on_node_dead("n0")
    assert not dirty.is_empty and core.version > v
    fill = core.map.window_fill()
    assert np.all(fill[:half] == 0) and np.all(fill[half:] == 1)
    st = core.status()
    assert st.nodes_alive == 1 and st.sensors_alive == half
    # its readings are now rejected
    core.on_batches([("n0", one_round(core, range(4), 1, 1.1, 0.2))])
    assert core.counters.rejected_reasons.get("node_not_alive") == 4
    assert_accounting(core)
    assert core.on_node_dead("n0").is_empty  # twice: nothing left to forget


def test_forgetting_every_node_returns_the_map_to_indeterminate(core):
    half = len(core.sensors) // 2
    core.on_batches([("n0", one_round(core, range(half), 0, 1.0, 0.2)),
                     ("n1", one_round(core, range(half, 2 * half), 0, 1.0, 0.2))])
    assert core.map.sets().S.max() > 0.0
    core.on_node_dead("n0")
    core.on_node_dead("n1")
    sets = core.map.sets()
    assert sets.E.max() == 0.0 and sets.O.max() == 0.0 and sets.S.max() == 0.0
    np.testing.assert_array_equal(sets.I, 1.0)


# ---- the map file ------------------------------------------------------------------------------------------


def test_to_npz_holds_the_documented_keys(core):
    core.on_batches([("n0", one_round(core, range(32), 0, 1.0, 0.2))])
    with np.load(io.BytesIO(core.to_npz())) as z:
        arrays = {k: z[k] for k in z.files}
    assert set(arrays) == DOCUMENTED_KEYS
    rows, cols = core.grid.shape
    for k in "EOAISU":
        assert arrays[k].shape == (rows, cols) and arrays[k].dtype == np.float64
        assert 0.0 <= arrays[k].min() and arrays[k].max() <= 1.0
    assert arrays["cell_id"].dtype == np.int32 and arrays["cell_id"][0, 0] == 1 and arrays["cell_id"][-1, -1] == 16
    assert arrays["occupancy"].dtype == np.uint8 and arrays["truth"].dtype == np.uint8
    assert arrays["logodds"].shape == (rows, cols) and np.abs(arrays["logodds"]).max() > 0
    assert arrays["x_m"].shape == (cols,) and arrays["y_m"].shape == (rows,) and arrays["y_m"][0] > arrays["y_m"][-1]
    assert arrays["map_version"].shape == () and arrays["map_version"].dtype == np.int64
    assert int(arrays["map_version"]) == core.version > 0
    assert float(arrays["resolution_m"]) == CFG.area.resolution_m
    assert float(arrays["safe_threshold"]) == CFG.planner.safe_threshold
    assert float(arrays["robot_radius_m"]) == CFG.robot.radius_m
    np.testing.assert_array_equal(arrays["S"], core.map.sets().S)


def test_without_baselines_the_baseline_arrays_are_zero():
    c = MapCore(CFG, with_baselines=False)
    c.on_announcement(announcement(c, "n0", range(len(c.sensors))))
    c.on_batches([("n0", one_round(c, range(len(c.sensors)), 0, 1.0, 0.2))])
    arrays = c.arrays()
    assert np.all(arrays["logodds"] == 0) and np.all(arrays["occupancy"] == 0)
    assert arrays["E"].max() > 0


# ---- a robot is never boxed in by evidence of its own echoes (issue 12) ----------------------------------


def safe_share_near_robot(core: MapCore, inner_m: float = 0.05, outer_m: float = 0.13) -> float:
    """Share of the points between ``inner_m`` and ``outer_m`` beyond the robot's surface that
    are safe (S >= planner.safe_threshold): the ring a standing robot must be able to leave by."""
    ring = (disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + outer_m)
            & ~disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + inner_m))
    S = core.map.sets().S
    return float((S[ring] >= CFG.planner.safe_threshold).mean())


RECOVERY_ROUNDS = 10  # the windows refill in this many rounds (k_e = 0.15 a reading)


def free_world_reference() -> float:
    """The same share where the CCD knew the robot before it ever saw it (what must be reached)."""
    ref = MapCore(CFG)
    half = len(ref.sensors) // 2
    ref.on_announcement(announcement(ref, "n0", range(half)))
    ref.on_announcement(announcement(ref, "n1", range(half, 2 * half)))
    ref.set_robot_discs(np.array([ROBOT]))
    feed_rounds(ref, robot_ranges(ref), RECOVERY_ROUNDS)
    return safe_share_near_robot(ref)


def test_echoes_applied_before_the_robot_was_known_are_dropped_once_it_is(core):
    """A new CCD (or a forgotten robot): the robot's echoes entered as obstacles, then its pose
    arrives while it stands still. Holding that evidence would box it in for good."""
    r = robot_ranges(core)
    feed_rounds(core, r, RECOVERY_ROUNDS)  # the robot is unknown: its echoes are an obstacle
    _E, O = core.map.memberships()
    assert O[disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + CFG.sensor_model.delta_r_m)].max() > 0.1
    core.set_robot_discs(np.array([ROBOT]))
    feed_rounds(core, r, RECOVERY_ROUNDS, seq0=RECOVERY_ROUNDS, t0=3.0)
    _E, O = core.map.memberships()
    assert O[disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + CFG.sensor_model.delta_r_m)].max() == 0.0
    reference = free_world_reference()
    assert reference >= 0.4  # the rest is the echo band and the cone edges
    assert safe_share_near_robot(core) >= reference - 1e-9
    c = core.counters
    assert c.filtered == RECOVERY_ROUNDS * int(np.isfinite(r).sum())
    assert_accounting(core)


def test_a_resynced_sensor_in_front_of_a_standing_robot_sees_free_space_again(core):
    """Its node re-accepted, a sensor's evidence is forgotten while the robot stands in its cone:
    the explained readings must refill the space in front of the robot, not leave it unknown."""
    core.set_robot_discs(np.array([ROBOT]))
    r = robot_ranges(core)
    feed_rounds(core, np.full(len(r), np.nan), RECOVERY_ROUNDS)
    feed_rounds(core, r, 2, seq0=RECOVERY_ROUNDS, t0=3.0)
    assert safe_share_near_robot(core) >= free_world_reference() - 1e-9  # held: seen past it
    half = len(core.sensors) // 2
    core.on_node_dead("n0")
    core.on_node_dead("n1")
    core.on_announcement(announcement(core, "n0", range(half)))
    core.on_announcement(announcement(core, "n1", range(half, 2 * half)))
    assert safe_share_near_robot(core) == 0.0  # nothing is seen: nothing is safe
    feed_rounds(core, r, RECOVERY_ROUNDS, seq0=0, t0=4.0)
    assert safe_share_near_robot(core) >= free_world_reference() - 1e-9
    # the blinded sensors' windows hold only free space up to the robot: no occupied arc
    blind = np.isfinite(r)
    assert np.all(core.map.window_fill()[blind] == RECOVERY_ROUNDS)
    _E, O = core.map.memberships()
    assert O[disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + CFG.sensor_model.delta_r_m)].max() == 0.0
    assert_accounting(core)


def test_an_obstacle_in_front_of_a_known_robot_is_still_an_obstacle(core):
    """An echo nearer than the robot by more than the margin is no robot's: applied as it is."""
    core.set_robot_discs(np.array([ROBOT]))
    r = robot_ranges(core)
    near = np.where(np.isfinite(r), r - 3 * CFG.ccd.robot_echo_margin_m, np.nan)
    feed_rounds(core, r, 2)
    feed_rounds(core, near, 2, seq0=2, t0=1.2)
    assert core.counters.filtered == 2 * int(np.isfinite(r).sum())
    _E, O = core.map.memberships()
    ring = (disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + 0.13)
            & ~disc_mask(core, ROBOT[0], ROBOT[1], ROBOT[2] + 0.05))
    assert O[ring].max() > 0.1
    assert safe_share_near_robot(core) == 0.0
