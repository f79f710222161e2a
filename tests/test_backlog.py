"""ReadingBacklog, sans-IO: batches of plain bytes in, bounded steps into MapCore, counters out."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.mapping.backlog import ReadingBacklog, StepSizer
from ccd_server.mapping.map_core import MapCore
from wsn_common.protocol import encode_readings

from test_map_core import CFG, announcement, one_round


@pytest.fixture
def core() -> MapCore:
    c = MapCore(CFG)
    half = len(c.sensors) // 2
    c.on_announcement(announcement(c, "n0", range(half)))
    c.on_announcement(announcement(c, "n1", range(half, len(c.sensors))))
    return c


def backlog(core: MapCore, *, pending: int = 1_000_000, per_step: int = 1_000_000) -> ReadingBacklog:
    return ReadingBacklog(core, max_pending_readings=pending, max_readings_per_step=per_step)


def assert_accounting(b: ReadingBacklog) -> None:
    """The module's invariant, and MapCore's: every reading pushed is pending or counted once."""
    c, k = b.counters, b.core.counters
    assert c.readings_in == b.pending_readings + c.readings_out
    assert c.readings_out == k.received == k.applied + k.filtered + k.rejected + k.dropped


def test_good_foreign_stale_short_and_garbage_batches_are_all_accounted(core):
    b = backlog(core)
    good = one_round(core, range(32), 0, 1.0, 0.2)
    foreign = one_round(core, range(32, 40), 1, 1.1, 0.2)  # n0 sends n1's sensors
    stale = one_round(core, range(4), 0, 1.2, 0.2)         # seq 0 again
    short = encode_readings([0, 1], [1, 1], [1.3, 1.3], [0.1, 0.1])[:-3]  # counts the 1 whole record it holds
    b.push([("n0", good), ("n0", foreign), ("n0", stale), ("n0", short), ("n0", b"garbage")])
    assert b.pending_batches == 5 and b.pending_readings == 32 + 8 + 4 + 1
    assert core.counters.received == 0  # nothing applied before a step
    assert_accounting(b)
    dirty = b.step()
    assert not dirty.is_empty and b.pending_batches == 0 and b.pending_readings == 0
    k = core.counters
    assert k.applied == 32 and k.batches == 5 and k.batches_malformed == 2
    assert k.rejected_reasons == {"sensor_not_hosted_by_node": 8, "stale_or_duplicate_seq": 4,
                                  "malformed_batch": 1}
    assert_accounting(b)


def test_a_step_takes_whole_batches_up_to_the_step_size(core):
    b = backlog(core, per_step=40)
    batches = [("n0", one_round(core, range(32), k, 1.0 + k, 0.2)) for k in range(4)]
    b.push(batches)
    b.step()  # 32 < 40: a second batch joins, never split
    assert core.counters.received == 64 and b.pending_batches == 2
    assert_accounting(b)
    b.step()
    assert core.counters.received == 128 and b.pending_batches == 0
    assert core.counters.lost == 0 and core.counters.rejected == 0
    assert_accounting(b)


def test_overload_sheds_the_oldest_and_keeps_sequence_numbers_consistent(core):
    b = backlog(core, pending=100)
    b.push([("n0", one_round(core, range(32), k, 1.0 + 0.01 * k, np.nan)) for k in range(10)])
    # 10 x 32 readings queued, 100 allowed: the 7 oldest batches go, the newest 3 (96) stay
    assert b.counters.batches_shed == 7 and b.pending_readings == 96
    k = core.counters
    assert k.dropped == 7 * 32 and k.applied == 0
    assert_accounting(b)
    b.step()
    assert k.applied == 96 and k.lost == 0 and k.rejected == 0
    b.push([("n0", one_round(core, range(32), 10, 1.2, np.nan))])  # follows on without a gap
    b.step()
    assert k.lost == 0 and k.rejected == 0 and k.applied == 128
    assert_accounting(b)


def test_the_newest_batch_is_kept_even_when_it_alone_exceeds_the_bound(core):
    b = backlog(core, pending=10)
    b.push([("n0", one_round(core, range(32), 0, 1.0, np.nan))])
    assert b.pending_batches == 1 and b.counters.batches_shed == 0
    b.step()
    assert core.counters.applied == 32
    assert_accounting(b)


def test_a_refused_batch_is_dropped_and_its_gap_counts_as_lost(core):
    b = backlog(core)
    b.push([("n0", one_round(core, range(32), 0, 1.0, np.nan))])
    b.refuse("n0", one_round(core, range(32), 1, 1.1, np.nan))  # the hard bound: the newest goes
    assert b.counters.batches_refused == 1 and core.counters.dropped == 32
    assert_accounting(b)
    b.step()
    b.push([("n0", one_round(core, range(32), 2, 1.2, np.nan))])
    b.step()
    k = core.counters
    assert k.applied == 64 and k.lost == 32  # seq 1 never advanced the registry
    assert_accounting(b)


def test_shutdown_accounts_for_everything_pending_and_unread(core):
    b = backlog(core, per_step=1)
    b.push([("n0", one_round(core, range(32), k, 1.0 + k, 0.2)) for k in range(3)])
    b.step()
    unread = [("n1", one_round(core, range(32, 64), 0, 1.0, 0.2)), ("n1", b"garbage")]
    b.shutdown(unread)
    assert b.pending_batches == 0 and b.pending_readings == 0
    k = core.counters
    assert k.applied == 32 and k.dropped == 2 * 32 + 32 and k.batches == 5
    assert_accounting(b)


def test_garbage_alone_moves_no_reading_counter(core):
    b = backlog(core)
    b.push([("n0", b""), ("n0", b"x" * 64)])
    b.step()
    assert core.counters.batches_malformed == 2 and core.counters.received == 0
    assert b.counters.readings_in == 0
    assert_accounting(b)




def test_batches_older_than_the_age_bound_are_shed_oldest_first_and_counted(core):
    b = ReadingBacklog(core, max_pending_readings=1_000_000, max_readings_per_step=1_000_000, max_age_s=1.0)
    b.push([("n0", one_round(core, range(32), k, 1.0 + 0.01 * k, np.nan)) for k in range(3)], now=10.0)
    b.push([("n0", one_round(core, range(32), 3 + k, 1.1 + 0.01 * k, np.nan)) for k in range(2)], now=10.8)
    assert b.shed_older_than(10.9) == 0 and b.oldest_arrival == 10.0
    assert b.shed_older_than(11.5) == 3  # the first burst is 1.5 s old, the second 0.7 s
    assert b.counters.batches_aged == b.counters.batches_shed == 3 and b.oldest_arrival == 10.8
    assert core.counters.dropped == 3 * 32
    assert_accounting(b)
    assert b.shed_older_than(100.0) == 1  # the newest batch is always kept
    b.step()
    k = core.counters
    assert k.applied == 32 and k.dropped == 4 * 32 and k.lost == 0 and k.rejected == 0
    assert_accounting(b)


def test_a_step_can_be_smaller_than_the_configured_bound(core):
    b = backlog(core, per_step=1000)
    b.push([("n0", one_round(core, range(32), k, 1.0 + k, 0.2)) for k in range(4)])
    b.step(40)  # two whole batches
    assert core.counters.received == 64 and b.pending_batches == 2
    b.step(10_000)  # capped by max_readings_per_step, here more than what is left
    assert core.counters.received == 128 and b.pending_batches == 0
    assert_accounting(b)


def test_step_sizer_aims_at_the_target_time_and_grows_gradually():
    s = StepSizer(0.02, 50_000, initial=1000)
    assert s.size == 1000
    s.observe(1000, 0.002)      # 2 us a reading: 10,000 would take 20 ms, but growth is capped at 2x
    assert s.size == 2000
    for _ in range(20):
        s.observe(s.size, s.size * 2e-6)
    assert s.size == 10_000
    s.observe(10_000, 0.2)      # the machine got loaded: 20 us a reading
    assert s.size < 10_000
    for _ in range(20):
        s.observe(s.size, s.size * 20e-6)
    assert 900 <= s.size <= 1100
    s.observe(0, 1.0)           # an empty step teaches nothing
    assert 900 <= s.size <= 1100
    fast = StepSizer(0.02, 500, initial=400)
    for _ in range(5):
        fast.observe(fast.size, 0.0)
    assert fast.size == 500     # never beyond max_readings


def test_shedding_keeps_every_nodes_newest_batch(core):
    """One node's burst must not shed another's only (oldest) batch: its area would expire."""
    b = ReadingBacklog(core, max_pending_readings=100, max_readings_per_step=1_000_000, max_age_s=0.5)
    b.push([("n1", one_round(core, range(32, 64), 0, 1.0, np.nan))], now=0.0)
    b.push([("n0", one_round(core, range(32), k, 1.0 + 0.01 * k, np.nan)) for k in range(6)], now=0.1)
    # 7 x 32 queued, 100 allowed: n0's 4 oldest go, n1's only batch (the oldest of all) stays
    assert b.counters.batches_shed == 4 and b.pending_batches == 3
    assert b.shed_older_than(1.0) == 1  # everything is old now: n0 keeps its newest, n1 its only one
    assert b.pending_batches == 2
    assert_accounting(b)
    b.step()
    k = core.counters
    assert k.applied == 64 and k.dropped == 5 * 32 and k.lost == 0 and k.rejected == 0
    assert_accounting(b)
