"""``navigation.Corridor`` (a plan's corridor held over its bounding box) is the full-raster
dilation of the plan's path, cut to that box, and answers ``touches`` as that raster would."""

from __future__ import annotations

import numpy as np
import pytest

from ccd_server.planning.navigation import Corridor
from wsn_common.discs import dilate_disc


@pytest.mark.parametrize("seed", range(5))
def test_the_corridor_is_the_full_dilation_of_its_path(seed):
    rng = np.random.default_rng(seed)
    shape = (80, 90)
    # a random walk, touching the raster's edges now and then
    steps = rng.integers(-1, 2, size=(60, 2))
    path = np.clip(np.cumsum(steps, axis=0) + [int(rng.integers(0, 80)), int(rng.integers(0, 90))], 0,
                   [shape[0] - 1, shape[1] - 1])
    reach = float(rng.uniform(0.5, 6.0))
    full_mask = np.zeros(shape, dtype=bool)
    full_mask[path[:, 0], path[:, 1]] = True
    full = dilate_disc(full_mask, reach)
    cor = Corridor.around(path, reach, shape)
    local = np.zeros(shape, dtype=bool)
    local[cor.box.slices] = cor.mask
    np.testing.assert_array_equal(local, full)
    for _ in range(50):
        flat = rng.integers(0, shape[0] * shape[1], size=int(rng.integers(1, 6)))
        assert cor.touches(flat, shape[1]) == bool(full.reshape(-1)[flat].any())
