"""Issue 12: under a reading flood a navigation pass woken by a map change runs before the next
step of readings, not behind it (``core_feed._apply_step``, ``map_feed._changed``).

A step holds the loop for about ``ccd.max_step_s``; a pass that waits behind one more step is
that much later with every reroute. Here a map listener stands for the navigation: it schedules
its pass with ``call_soon`` (as a woken task is), and every step is recorded. Through the
in-memory transport, with a backlog deep enough that steps chain.
"""

from __future__ import annotations

import asyncio
import time


from conftest import wait_for
from memory_ccd import played_map_service
from test_map_service import small_cfg


async def test_a_pass_woken_by_a_step_runs_before_the_next_step():
    # steps of a handful of readings, no notify bound: every step that changes the map tells the listener
    cfg = small_cfg(ccd={"max_readings_per_step": 64, "map_notify_interval_s": 0.0, "backlog_latest_first": False})
    async with played_map_service(cfg) as (net, service, node):
        loop = asyncio.get_running_loop()
        events: list[str] = []
        step = service.backlog.step

        def recorded_step(n):
            events.append("step")
            return step(n)

        service.backlog.step = recorded_step

        def listener(region) -> None:  # the navigation: told now, its pass runs when the loop lets it
            events.append("told")
            loop.call_soon(events.append, "pass")

        service.map_listeners.append(listener)
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        t0 = time.time()
        for k in range(12):  # twelve rounds at once: a dozen chained steps
            node.put(node.round(t0 + 0.01 * k, range_m=0.05 + 0.01 * (k % 3)))
        net.settle()
        await wait_for(lambda: service.status().readings_applied + service.status().readings_dropped >= 12 * 64,
                       what="every round taken")
        await asyncio.sleep(0.05)
        assert events.count("step") >= 6 and events.count("told") >= 3, events
        late = [i for i, e in enumerate(events) if e == "told" and events[i + 1:i + 2] != ["pass"]]
        assert not late, f"a pass ran behind another step (at {late}): {events}"


async def test_a_burst_schedules_its_step_instead_of_applying_it_in_the_drain():
    cfg = small_cfg()
    async with played_map_service(cfg) as (net, service, node):
        await wait_for(lambda: service.status().sensors_alive == 64, what="placements accepted")
        applied = service.status().readings_applied
        service.accept_burst([("node0", node.round(time.time()))])
        # scheduled on the loop, not applied inside the call: a pass queued ahead runs first
        assert service.status().readings_applied == applied
        await wait_for(lambda: service.status().readings_applied == applied + 64, what="the step ran")
