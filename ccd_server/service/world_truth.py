"""Simulation only: the nodes' simulated world, rasterised as the map file's ground truth."""

from __future__ import annotations

import numpy as np

from wsn_common.errors import MessageError
from wsn_common.geometry import Grid
from wsn_common.io.transport import Transport
from wsn_common.protocol import Keys, WorldState
from wsn_common.shapes import parse_shape, rasterize_shapes


def fetch_truth(bus: Transport, keys: Keys, grid: Grid, timeout_s: float) -> np.ndarray | None:
    """Blocking: the first node's world (``world/state``), rasterised; None without a reply.

    Returns
    -------
    np.ndarray of uint8, shape ``grid.shape``, or None
    """
    replies = bus.get(keys.world_state_all, timeout_s)
    if not replies:
        return None
    try:
        state = WorldState.from_bytes(replies[0][1])
    except MessageError:
        return None
    shapes = []
    for ob in state.obstacles:
        try:
            shapes.append(parse_shape(ob["shape"]))
        except (KeyError, ValueError, TypeError):  # a node sent a bad shape: skip it
            continue
    return rasterize_shapes(grid, shapes)


__all__ = ["fetch_truth"]
