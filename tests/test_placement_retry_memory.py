"""A CCD keeps asking a live node for its placements until it has taken them (``MapCoreFeed``).

A node publishes its placements once, when it starts, and a CCD that missed them asks when the
node's token appears; on a busy host that one query can miss its deadline, and then every
reading of the node was rejected (``sensor_not_hosted_by_node``) for as long as it lived (seen
live on tile r0c0 in 2 of ~10 loaded warehouse runs). Played over ``MemoryNetwork``.
"""

from __future__ import annotations

import threading

from ccd_server.service.map_service import MapService
from ccd_server.service.tile_worker import TileWorkerService
from wsn_common.geometry import Grid
from wsn_common.protocol import Keys
from wsn_common.tiling import TileLayout

from conftest import wait_for
from memory_ccd import PlayedNode
from test_map_service import small_cfg


class SlowNode(PlayedNode):
    """Holds a token and answers placement queries, but not the first ``missed`` of them (a
    reply past the deadline, as far as the asker can tell); never publishes them itself."""

    def __init__(self, cfg, network, missed: int) -> None:
        super().__init__(cfg, network)
        self.missed = missed
        self.asked = 0
        self._lock = threading.Lock()

    def _answer(self, key, params):
        with self._lock:
            self.asked += 1
            late = self.asked <= self.missed
        return None if late else (self.announcement(), True)

    def start(self) -> None:
        self.bus.queryable(self.keys.sensors(self.node_id), self._answer)
        self.token = self.bus.token(self.keys.node_token(self.node_id))


def fast_retry_cfg():
    cfg = small_cfg()
    return cfg.model_copy(update={"ccd": cfg.ccd.model_copy(update={"placement_retry_s": (0.05, 0.2)}),
                                  "network": cfg.network.model_copy(update={"query_timeout_s": 0.5})})


async def test_the_map_service_asks_again_until_it_takes_the_placements(network):
    cfg = fast_retry_cfg()
    service = MapService(cfg, network.bus())
    await service.start()
    node = SlowNode(cfg, network, missed=3)
    node.start()
    try:
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements taken after retries")
        assert node.asked == 4
        await wait_for(lambda: not service._asking, what="no more asking once taken")
        assert node.asked == 4
    finally:
        await service.stop()


async def test_a_tile_worker_asks_again_and_stops_when_the_node_goes(network):
    cfg = fast_retry_cfg()
    layout = TileLayout.of(Grid.from_config(cfg.area), "2x1")
    worker = TileWorkerService(cfg, network.bus(), layout.tile(layout.ids[0]))
    await worker.start()
    node = SlowNode(cfg, network, missed=10**6)  # never answers in time
    node.start()
    try:
        await wait_for(lambda: node.asked >= 3, what="asked again and again")
        assert worker.status().sensors_alive == 0
        node.token.undeclare()  # the node is gone
        await wait_for(lambda: not worker._asking, what="asking ends with the node")
        asked = node.asked
        await wait_for(lambda: True, timeout_s=0.5)
        assert node.asked == asked
    finally:
        await worker.stop()
