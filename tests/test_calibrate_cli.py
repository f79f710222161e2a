"""``ccd-server calibrate``: a tiny real sweep writes its table, JSON and plot; bad input is one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ccd_server.cli import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SMALL = ["--layouts", "3", "--area-cells", "3", "--delta-r", "0.05", "--modulation", "off,on",
         "--unions", "dombi", "--thresholds", "0.1,0.2,0.5", "--radii", "0.0125,0.04"]


def _run(tmp_path, *extra: str) -> tuple[int, dict]:
    out = tmp_path / "cal"
    code = main(["calibrate", "--config", str(CONFIGS / "paper_static.toml"), "--out", str(out),
                 *SMALL, *extra])
    return code, json.loads((out / "calibration.json").read_text())


def test_calibrate_writes_table_json_and_plot(tmp_path, capsys):
    code, doc = _run(tmp_path, "--workers", "1")
    assert code == 0
    cap = capsys.readouterr()
    assert "calibrate: 3/3 layouts" in cap.err  # progress on stderr
    assert (tmp_path / "cal" / "calibration.png").stat().st_size > 0
    assert (tmp_path / "cal" / "cspace.png").stat().st_size > 0  # Fig. 9 with the scenario's robot
    assert set(doc["table"]) == {"dr=0.05 mod=off dombi", "dr=0.05 mod=on dombi"}
    assert doc["layouts"] == 3 and doc["covered_cells"] == [2, 4, 5]
    assert doc["footprint_pad_m"] == pytest.approx(0.0125) and doc["margin"] == pytest.approx(0.1)
    for rows in doc["table"].values():
        assert [r["threshold"] for r in rows] == [0.1, 0.2, 0.5]
        for r in rows:
            assert r["false_safe_points"] == 0  # the map never calls an obstacle point safe
            assert 0.0 <= r["escape_share_robot"] <= 1.0
        # a higher threshold never keeps more: escape radii do not grow with T
        med = [r["escape_radius_m"]["mean"] for r in rows]
        assert med == sorted(med, reverse=True)
    assert 0.02 - 1e-3 <= doc["area_coverage"]["min"] <= doc["area_coverage"]["max"] <= 0.25 + 1e-3
    lines = [ln for ln in cap.out.splitlines() if ln.startswith("| dr=")]
    assert len(lines) == 6
    assert doc["chosen"] is None or doc["chosen"]["setting"] in doc["table"]


def test_calibrate_with_two_spawned_workers_gives_the_same_table(tmp_path, capsys):
    _, one = _run(tmp_path / "a", "--workers", "1")
    _, two = _run(tmp_path / "b", "--workers", "2")
    assert one["table"] == two["table"]  # layouts and noise are seeded, not tied to a process


@pytest.mark.parametrize("args, what", [
    (["--thresholds", "0.5,1.5"], "--thresholds"),
    (["--robot-radius", "0.03"], "--robot-radius"),
    (["--modulation", "maybe"], "--modulation"),
    (["--layouts", "0"], "--layouts"),
])
def test_bad_options_are_one_error_line_and_exit_2(tmp_path, capsys, args, what):
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--config", str(CONFIGS / "paper_static.toml"), "--out", str(tmp_path / "x"),
              *SMALL, *args])
    assert exc.value.code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and what in err[0], err
    assert not (tmp_path / "x" / "calibration.json").exists()


def test_cspace_panels_are_the_scenarios_threshold_0_5_and_the_lowest_clean_one():
    from ccd_server.tools.calibrate import cspace_panels
    from wsn_common.config import load_config

    cfg = load_config(CONFIGS / "paper_static.toml")

    def row(t, fs):
        return {"threshold": t, "false_safe_placements": fs, "false_safe_points": 0, "escape_share_robot": 0.5}

    key = f"dr={cfg.sensor_model.delta_r_m:g} mod=on dombi"
    doc = {"layouts": 7, "robot_radius_m": 0.04,
           "table": {key: [row(0.02, 3), row(0.05, 0), row(0.15, 0), row(0.5, 0)]}}
    thresholds, notes = cspace_panels(cfg, doc)
    assert thresholds == [0.02, 0.05, cfg.planner.safe_threshold, 0.5]
    assert set(notes) - {cfg.planner.safe_threshold} == {0.02, 0.05, 0.5}
    assert "7 layouts: 0 false-safe" in notes[0.05] and "7 layouts: 3 false-safe" in notes[0.02]
    assert cspace_panels(cfg, {"layouts": 1, "robot_radius_m": 0.04, "table": {}}) == (
        [cfg.planner.safe_threshold, 0.5], {})
