"""A tiny run of the wireless study (ccd_server.tools.wireless_study) on a 2 m x 2 m pocket."""

from __future__ import annotations

import json

from ccd_server.tools.wireless_study import main

TINY = """
name = "tiny_pocket"
[area]
width_m = 2.0
height_m = 2.0
[aggregation]
window_readings = 5  # a short warm-up for the colouring_window cases
[planner]
safe_threshold = 0.5
[robot]
radius_m = 0.08
goal_cell = 58
[nodes]
rate_hz = 20.0
count = 2
# a wall across the robot's column (cells 10 -> 58, x 0.25-0.5), open on the right
[[world.obstacles]]
id = "wall"
shape = { type = "rect", min = [0.0, 0.9], max = [1.0, 1.0] }
appear_when_robot_in_cell = 10
"""


def test_a_tiny_study_writes_its_outputs_and_tells_the_conditions_apart(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY, encoding="utf-8")
    out = tmp_path / "out"
    assert main(["--config", str(cfg), "--quick", "--seeds", "1", "--appear-s", "0.5", "--horizon-s", "1.0",
                 "--jobs", "1", "--out", str(out)]) == 0
    data = json.loads((out / "wireless_study.json").read_text(encoding="utf-8"))
    assert (out / "wireless_study.png").stat().st_size > 0
    assert "| link loss |" in (out / "wireless_study.md").read_text(encoding="utf-8")
    cases = {(c["loss"], c["schedule"], c["crosstalk"]): c for c in data["cases"]}
    assert len(cases) == 12 and len(data["summary"]) == 12
    clean = cases[(0.0, "none", False)]
    assert clean["reroute_s"] is not None and clean["lost_share"] == 0.0
    assert clean["crosstalk_readings"] == 0 and clean["n_slots"] == 1
    assert cases[(0.3, "none", False)]["lost_share"] > 0.1
    assert cases[(0.0, "none", True)]["crosstalk_readings"] > 0
    for sched in ("colouring", "colouring_window"):
        c = cases[(0.0, sched, True)]
        assert c["n_slots"] > 1 and c["crosstalk_readings"] == 0
        assert c["sensor_rate_hz"] == 20.0 / c["n_slots"]
    again = tmp_path / "again"
    assert main(["--from-json", str(out / "wireless_study.json"), "--out", str(again)]) == 0
    assert (again / "wireless_study.md").read_text(encoding="utf-8") == \
        (out / "wireless_study.md").read_text(encoding="utf-8")


def test_a_bad_config_is_one_error_line(tmp_path, capsys):
    assert main(["--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")
