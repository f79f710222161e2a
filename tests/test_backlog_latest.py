"""ReadingBacklog's latest-first shedding under overload, sans-IO: bytes in, counters out.

Under a flood a step that cannot take everything applies the newest batch of every stream
(node x sensors) and sheds what those supersede, counted as dropped: the map follows the newest
readings instead of ones ``max_age_s`` old, and every reading stays accounted for exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.mapping.backlog import ReadingBacklog, stream_of
from ccd_server.mapping.map_core import MapCore
from wsn_common.protocol import decode_readings, encode_readings

from test_backlog import assert_accounting
from test_map_core import CFG, announcement, one_round


@pytest.fixture
def core() -> MapCore:
    c = MapCore(CFG)
    half = len(c.sensors) // 2
    c.on_announcement(announcement(c, "n0", range(half)))
    c.on_announcement(announcement(c, "n1", range(half, len(c.sensors))))
    return c


def latest(core: MapCore, *, per_step: int, pending: int = 1_000_000, max_age_s: float = float("inf")):
    """A latest-first backlog whose ``applied`` list records every batch handed to the core."""
    b = ReadingBacklog(core, max_pending_readings=pending, max_readings_per_step=per_step,
                       max_age_s=max_age_s, latest_first=True)
    applied: list[tuple[str, bytes]] = []
    on_batches = core.on_batches

    def spy(batches):
        applied.extend(batches)
        return on_batches(batches)

    core.on_batches = spy  # type: ignore[method-assign]
    return b, applied


def stamps_of(batches) -> list[float]:
    return [float(decode_readings(p)["stamp"][0]) for _n, p in batches]


def test_stream_of_reads_node_count_and_first_and_last_sensor_from_the_bytes(core):
    a = one_round(core, range(32), 0, 1.0, 0.2)
    assert stream_of("n0", a) == stream_of("n0", one_round(core, range(32), 7, 9.0, np.nan))
    ids = core.sensors.ids
    assert stream_of("n0", a) == ("n0", 32, int(ids[0]), int(ids[31]))
    assert stream_of("n1", a) != stream_of("n0", a)                       # another node
    assert stream_of("n0", one_round(core, range(16), 0, 1.0, 0.2)) != stream_of("n0", a)  # other sensors
    assert stream_of("n0", one_round(core, range(16, 32), 0, 1.0, 0.2)) != stream_of("n0", a)
    # unreadable headers: one garbage stream per node, whatever the bytes
    assert stream_of("n0", b"garbage") == stream_of("n0", b"") == ("n0",)
    short = encode_readings([0, 1], [1, 1], [1.3, 1.3], [0.1, 0.1])[:-3]  # 1 whole record
    assert stream_of("n0", short) == ("n0", 1, 0, 0)


def test_an_overloaded_step_applies_the_newest_round_of_every_node_and_sheds_the_rest(core):
    b, applied = latest(core, per_step=64)
    b.push([(node, one_round(core, rng, k, 1.0 + 0.01 * k, 0.2))
            for k in range(5) for node, rng in (("n0", range(32)), ("n1", range(32, 64)))])
    assert b.pending_readings == 10 * 32
    assert_accounting(b)
    b.step()  # 320 queued, 64 a step: the 4 older rounds of each node are superseded
    assert [n for n, _p in applied] == ["n0", "n1"] and stamps_of(applied) == [1.04, 1.04]
    assert b.last_step_readings == 64  # what the step sizer learns from: applied, not shed
    k = core.counters
    assert b.counters.batches_superseded == b.counters.batches_shed == 8
    assert k.applied == 64 and k.dropped == 8 * 32 and k.lost == 0 and k.rejected == 0
    assert b.pending_batches == 0
    assert_accounting(b)
    # the shed readings advanced the sequence numbers: the next round follows without a gap
    b.push([("n0", one_round(core, range(32), 5, 1.1, 0.2))])
    b.step()
    assert k.lost == 0 and k.rejected == 0 and k.applied == 96
    assert_accounting(b)


def test_a_step_that_can_take_everything_sheds_nothing(core):
    b, applied = latest(core, per_step=1_000_000)
    b.push([("n0", one_round(core, range(32), k, 1.0 + 0.01 * k, 0.2)) for k in range(5)])
    b.step()
    assert len(applied) == 5 and b.counters.batches_shed == 0
    assert core.counters.applied == 5 * 32 and core.counters.dropped == 0
    assert_accounting(b)


def test_fifo_without_latest_first_applies_the_oldest(core):
    b = ReadingBacklog(core, max_pending_readings=1_000_000, max_readings_per_step=32)
    b.push([("n0", one_round(core, range(32), k, 1.0 + 0.01 * k, 0.2)) for k in range(5)])
    b.step()
    assert core.counters.applied == 32 and b.pending_batches == 4 and b.counters.batches_shed == 0
    assert_accounting(b)


def test_streams_take_turns_when_a_step_holds_only_one_batch(core):
    """The newest batch takes its stream's place in line: a stream is never starved by its own
    newer batches arriving before its turn."""
    b, applied = latest(core, per_step=1)
    seq = {"n0": 0, "n1": 0}

    def burst():
        items = []
        for node, rng in (("n0", range(32)), ("n1", range(32, 64))):
            items.append((node, one_round(core, rng, seq[node], 1.0 + 0.01 * seq[node], 0.2)))
            seq[node] += 1
        b.push(items)

    for _ in range(10):
        burst()
        b.step()
    nodes = [n for n, _p in applied]
    assert nodes.count("n0") == 5 and nodes.count("n1") == 5
    assert all(nodes[i] != nodes[i + 1] for i in range(len(nodes) - 1))
    k = core.counters
    assert k.lost == 0 and k.rejected == 0
    assert_accounting(b)
    b.shutdown()
    assert b.pending_readings == 0 and k.received == b.counters.readings_in
    assert_accounting(b)


def test_a_node_with_two_sensor_sets_keeps_the_newest_batch_of_each(core):
    """Tiled routing splits a node's round into one batch per tile: each is its own stream."""
    b, applied = latest(core, per_step=32)
    b.push([("n0", one_round(core, rng, k, 1.0 + 0.01 * k, 0.2))
            for k in range(3) for rng in (range(16), range(16, 32))])
    b.step()  # 96 queued, 32 a step: the older two rounds of both halves are superseded
    assert b.counters.batches_superseded == 4 and b.pending_batches == 0
    assert stamps_of(applied) == [1.02, 1.02]
    assert sorted(int(decode_readings(p)["sensor_id"][0]) for _n, p in applied) == \
        sorted([int(core.sensors.ids[0]), int(core.sensors.ids[16])])
    k = core.counters
    assert k.applied == 32 and k.dropped == 64 and k.lost == 0 and k.rejected == 0
    assert_accounting(b)
    # only each half's newest shed batch advanced its sequence numbers: enough for both halves
    b.push([("n0", one_round(core, rng, 3, 1.03, 0.2)) for rng in (range(16), range(16, 32))])
    b.step()
    assert k.applied == 64 and k.lost == 0 and k.rejected == 0
    assert_accounting(b)


def test_garbage_supersedes_garbage_and_is_still_counted(core):
    """A node cannot make its garbage unsheddable by varying it: one garbage stream per node."""
    b, _applied = latest(core, per_step=1)
    short = encode_readings([0, 1], [1, 1], [1.3, 1.3], [0.1, 0.1])[:-3]  # its header counts 2, holds 1
    b.push([("n0", b"garbage"), ("n0", b"x" * 64), ("n0", one_round(core, range(32), 0, 1.0, 0.2)),
            ("n0", one_round(core, range(32), 1, 1.1, 0.2)), ("n0", b"more garbage")])
    b.push([("n1", short)])
    b.step()  # n0's newest garbage (no reading: the step goes on) and its newest round
    assert b.counters.batches_superseded == 3  # two garbage, one older round
    k = core.counters
    assert k.batches_malformed == 3 and k.dropped == 32 and k.applied == 32 and b.pending_batches == 1
    assert_accounting(b)
    while b.pending_batches:
        b.step()
    assert k.applied == 32 and k.rejected_reasons == {"malformed_batch": 1} and k.batches_malformed == 4
    assert k.lost == 0
    assert_accounting(b)


def test_age_and_size_bounds_still_hold_with_latest_first(core):
    b, applied = latest(core, per_step=32, pending=100, max_age_s=0.5)
    b.push([("n1", one_round(core, range(32, 64), 0, 1.0, np.nan))], now=0.0)
    b.push([("n0", one_round(core, range(32), k, 1.0 + 0.01 * k, np.nan)) for k in range(6)], now=0.1)
    assert b.counters.batches_shed == 4 and b.pending_batches == 3  # size bound: n1's only batch stays
    assert b.shed_older_than(1.0) == 1  # every node keeps its newest
    assert b.counters.batches_aged == 1
    b.step()
    b.step()
    k = core.counters
    assert k.applied == 64 and k.dropped == 5 * 32 and k.lost == 0 and k.rejected == 0
    assert b.counters.batches_superseded == 0 and stamps_of(applied) == [1.0, 1.05]
    assert_accounting(b)


def flood(core: MapCore, *, latest_first: bool, seconds: float = 0.5) -> tuple[list[float], ReadingBacklog]:
    """A flood on a simulated clock: both nodes publish a round every 1 ms, the loop takes a
    burst, sheds what waited over 0.1 s and applies one step of 64 readings, which costs 10 ms.
    Returns the age of the newest reading of every applied step (apply time - its stamp)."""
    b = ReadingBacklog(core, max_pending_readings=1_000_000, max_readings_per_step=64, max_age_s=0.1,
                       latest_first=latest_first)
    ages: list[float] = []
    on_batches = core.on_batches

    def spy(batches):
        if batches:
            ages.append(now - max(stamps_of(batches)))
        return on_batches(batches)

    core.on_batches = spy  # type: ignore[method-assign]
    now, published, seq = 0.0, 0.0, 0
    while now < seconds:
        burst = []
        while published <= now:
            for node, rng in (("n0", range(32)), ("n1", range(32, 64))):
                burst.append((node, one_round(core, rng, seq, published, 0.2)))
            seq += 1
            published += 0.001
        b.push(burst, now)
        b.shed_older_than(now)
        b.step()
        now += 0.010
    return ages, b


@pytest.mark.parametrize("latest_first", [False, True])
def test_under_a_flood_latest_first_applies_fresh_readings_and_fifo_applies_old_ones(core, latest_first):
    ages, b = flood(core, latest_first=latest_first)
    k = core.counters
    assert k.lost == 0 and k.rejected == 0 and k.applied > 0
    assert_accounting(b)
    steady = ages[len(ages) // 4:]  # once the backlog has built up
    if latest_first:
        assert max(steady) <= 0.001 + 1e-9  # the newest round published before the step
        assert b.counters.batches_superseded > 0 and b.counters.batches_aged == 0
    else:
        assert min(steady) >= 0.09  # FIFO within the age bound: the oldest still within 0.1 s
        assert b.counters.batches_aged > 0
