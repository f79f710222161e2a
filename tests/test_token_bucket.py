"""The rate bound of a tile worker's sends (wsn_common.token_bucket)."""

from __future__ import annotations

import pytest

from wsn_common.token_bucket import TokenBucket


def test_burst_one_is_the_plain_interval():
    b = TokenBucket(0.02, 1, now_s=0.0)
    assert b.wait_s(0.0) == 0.0
    b.spend(0.0)
    assert b.wait_s(0.0) == pytest.approx(0.02)
    assert b.wait_s(0.015) == pytest.approx(0.005)
    assert b.wait_s(0.02) == 0.0


def test_a_burst_goes_at_once_and_the_long_run_rate_is_one_per_interval():
    b = TokenBucket(0.02, 2, now_s=0.0)
    b.spend(0.0)
    assert b.wait_s(0.001) == 0.0  # the second of a pair: at once
    b.spend(0.001)
    assert b.wait_s(0.001) == pytest.approx(0.019)  # 1 ms refilled 1/20 of a token: 19 ms to go
    # a flood: sending whenever allowed gives one send per interval after the burst
    t, sends = 0.001, 0
    while t < 1.0:
        t += b.wait_s(t)
        b.spend(t)
        sends += 1
    assert sends == pytest.approx(1.0 / 0.02, abs=2)


def test_quiet_time_refills_no_more_than_the_burst():
    b = TokenBucket(0.02, 2, now_s=0.0)
    for _ in range(2):
        b.spend(0.0)
    assert b.wait_s(10.0) == 0.0
    b.spend(10.0)
    b.spend(10.0)
    assert b.wait_s(10.0) > 0.0  # ten quiet seconds bought two sends, not five hundred


@pytest.mark.parametrize("interval, burst", [(0.0, 1), (0.02, 0)])
def test_bad_settings_are_refused(interval, burst):
    with pytest.raises(ValueError):
        TokenBucket(interval, burst, now_s=0.0)
