"""compile_kernels leaves no kernel of the navigation and the fleet to compile mid-service.

A kernel first called while the CCD serves compiles then (seconds on a machine without numba's
cache: a fresh clone) and stalls its loop: the warehouse's first two robots that met stalled
the coordinator for ~6 s (fleet tuning and retreat kernels, CostField.follow). The check runs
in a fresh interpreter, where only compile_kernels can have called a kernel before the
scenario: two robots sent head-on along a corridor, with the fleet on and the map changing.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

SCENARIO = textwrap.dedent("""
    import sys
    import numpy as np
    from numba.core.registry import CPUDispatcher
    from ccd_server.planning.navigation import Navigator
    from ccd_server.tools.warmup import compile_kernels
    from wsn_common.config import load_config
    from wsn_common.geometry import Grid
    from wsn_common.protocol import Goal, Pose
    from wsn_common.regions import DirtyRegion

    def calls():
        return {f"{v.__module__}.{k}": len(v.overloads) for name, mod in list(sys.modules.items())
                if name.startswith(("ccd_server", "wsn_common"))
                for k, v in vars(mod).items() if isinstance(v, CPUDispatcher)}

    cfg = load_config(sys.argv[1])
    compile_kernels(cfg)
    before = calls()
    area = cfg.area.model_copy(update={"width_m": cfg.area.cell_m * 6, "height_m": cfg.area.cell_m * 2})
    cfg = cfg.model_copy(update={"area": area, "fleet": cfg.fleet.model_copy(update={"enabled": True})})
    grid = Grid.from_config(area)
    nav = Navigator(cfg, grid)
    nav.map_changed(DirtyRegion.full(grid.shape), np.ones(grid.shape), np.zeros(grid.shape))
    r, w, h = cfg.robot.radius_m, area.width_m, area.height_m
    pos = {"a": np.array([r + 0.1, h / 2]), "b": np.array([w - r - 0.1, h / 2])}
    for rid, p in pos.items():
        nav.set_pose(rid, Pose(x=p[0], y=p[1], stamp=0.0), now=0.0)
    nav.set_goal("a", Goal(x=w - r - 0.1, y=h / 2), now=0.0)
    nav.set_goal("b", Goal(x=r + 0.1, y=h / 2), now=0.0)
    t = 0.0
    for i in range(200):
        t += 0.05
        for rid, msg in nav.due(t, 1):
            if len(msg.waypoints) > 1:  # drive 5 cm toward the next waypoint
                d = np.asarray(msg.waypoints[1], float) - pos[rid]
                n = float(np.hypot(*d))
                if n > 1e-9:
                    pos[rid] = pos[rid] + d / n * min(n, 0.05)
        for rid, p in pos.items():
            nav.set_pose(rid, Pose(x=p[0], y=p[1], stamp=t), now=t)
        s = np.ones((1, grid.shape[1]))
        s[0, i % grid.shape[1]] = 0.2
        nav.map_changed(DirtyRegion(0, 1, 0, grid.shape[1]), s, np.zeros_like(s))
    after = calls()
    print("LATE", sorted(k for k in after if after[k] > before.get(k, 0)))
""")


@pytest.mark.parametrize("config", ["configs/warehouse.toml", "configs/paper_dynamic.toml"])
def test_no_kernel_compiles_after_the_warm_up(config):
    out = subprocess.run([sys.executable, "-c", SCENARIO, config], capture_output=True, text=True,
                         timeout=600, check=True).stdout
    late = [line for line in out.splitlines() if line.startswith("LATE")]
    assert late == ["LATE []"], out
