"""What every process of the system shares: the wire contract and the pure helpers under it.

The contract: configuration (``config``), errors (``errors``), raster geometry and cell ids
(``geometry``, ``regions``), the messages and keys (``protocol``), the tile layout (``tiling``).
The pure helpers every process needs: cone geometry, obstacle shapes, raster discs, the
simulated world, grid search (D* Lite, A*). ``wsn_common.io`` is the only I/O part: the
transports (Zenoh and in memory), CLI helpers and child-process supervision.

Nothing here imports ``ccd_server``, ``sensor_nodes`` or ``robot_client``.
"""
