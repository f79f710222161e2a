"""The radio link model (sensor_nodes.radio_link): loss, delay, reproducibility, the delay line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensor_nodes.radio_link import DelayLine, RadioLink
from wsn_common.errors import ConfigError


@pytest.mark.parametrize("loss", [0.0, 0.05, 0.3, 1.0])
def test_loss_rate_is_within_binomial_bounds(loss):
    n = 20_000
    link = RadioLink(loss, seed=3)
    fate = link.send(n, 0.0)
    lost = n - int(fate.delivered.sum())
    sd = math.sqrt(n * loss * (1 - loss))
    assert abs(lost - n * loss) <= 5 * sd + 1e-9
    assert link.lost == lost and link.sent == n
    assert np.isnan(fate.arrival_s[~fate.delivered]).all()


def test_the_same_seed_gives_the_same_fates_in_any_chunking():
    a = RadioLink(0.2, 0.01, 0.03, seed=[1, 2])
    b = RadioLink(0.2, 0.01, 0.03, seed=[1, 2])
    c = RadioLink(0.2, 0.01, 0.03, seed=[1, 3])
    fa = a.send(500, 10.0)
    fb = [b.send(1, 10.0) for _ in range(500)]
    assert np.array_equal(fa.delivered, np.concatenate([f.delivered for f in fb]))
    assert np.allclose(fa.arrival_s, np.concatenate([f.arrival_s for f in fb]), equal_nan=True)
    assert not np.array_equal(fa.delivered, c.send(500, 10.0).delivered)


def test_delays_are_fixed_plus_uniform_jitter():
    link = RadioLink(0.0, 0.05, 0.02, seed=0)
    fate = link.send(10_000, 100.0)
    delay = fate.arrival_s - 100.0
    assert fate.delivered.all()
    assert delay.min() >= 0.05 and delay.max() < 0.07
    assert delay.mean() == pytest.approx(0.06, abs=1e-3)
    assert RadioLink(0.1).immediate and not link.immediate


def test_bad_parameters_are_refused():
    for args in ((1.5,), (-0.1,), (0.1, -1.0), (0.1, 0.0, -1.0)):
        with pytest.raises(ConfigError):
            RadioLink(*args)


def test_the_delay_line_releases_in_arrival_order():
    line: DelayLine[str] = DelayLine()
    line.push(0.3, "c")
    line.push(0.1, "a")
    line.push(0.2, "b1")
    line.push(0.2, "b2")
    assert line.next_due() == 0.1 and len(line) == 4
    assert line.pop_due(0.05) == []
    assert line.pop_due(0.2) == ["a", "b1", "b2"]
    assert line.pop_due(1.0) == ["c"] and line.next_due() is None
