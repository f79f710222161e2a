"""Scenario configuration: every problem becomes one ConfigError naming the field; overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from wsn_common.config import ScenarioConfig, apply_overrides, config_from_dict, config_from_json, dump_config, load_config
from wsn_common.errors import ConfigError, WsnError

CONFIGS = sorted((Path(__file__).resolve().parent.parent / "configs").glob("*.toml"))


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "scenario.toml"
    p.write_text(text, encoding="utf-8")
    return p


# ---- loading ------------------------------------------------------------------------------------


def test_defaults_without_a_file():
    cfg = load_config(None)
    assert isinstance(cfg, ScenarioConfig)
    assert cfg.area.width_m == 5.0 and cfg.area.cell_m == 0.25
    assert cfg.sensors.kind == "cell_corners"


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as e:
        load_config(missing)
    assert str(missing) in str(e.value) and "no such file" in str(e.value)


def test_config_error_is_a_wsn_error():
    assert issubclass(ConfigError, WsnError)


def test_bad_toml_names_the_file(tmp_path):
    p = write(tmp_path, "[area\nwidth_m = 1.0\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "invalid TOML" in str(e.value) and str(p) in str(e.value)


def test_not_utf8(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(p)


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path)


def test_unknown_key_names_it(tmp_path):
    p = write(tmp_path, "[area]\nwidth_m = 1.0\nheight_m = 1.0\nwidht_m = 2.0\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "area.widht_m" in str(e.value)


def test_unknown_section_names_it(tmp_path):
    p = write(tmp_path, "[robots]\nradius_m = 0.1\n")
    with pytest.raises(ConfigError, match="robots"):
        load_config(p)


def test_wrong_type_names_the_field(tmp_path):
    p = write(tmp_path, '[sensor_model]\nk_e = "lots"\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "sensor_model.k_e" in str(e.value)


def test_out_of_bounds_value_names_the_field(tmp_path):
    p = write(tmp_path, "[sensor_model]\nk_o = 1.5\n")
    with pytest.raises(ConfigError, match=r"sensor_model\.k_o"):
        load_config(p)


def test_every_error_is_one_line_per_field(tmp_path):
    p = write(tmp_path, "[robot]\nradius_m = -1\nmax_speed_mps = 0\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    lines = str(e.value).splitlines()
    assert len(lines) == 2
    assert any("robot.radius_m" in ln for ln in lines) and any("robot.max_speed_mps" in ln for ln in lines)
    assert all(ln.startswith(str(p)) for ln in lines)


# ---- cross-field rules ------------------------------------------------------------------------------


def test_area_not_a_whole_number_of_cells():
    with pytest.raises(ConfigError, match="width_m=1.1"):
        config_from_dict({"area": {"width_m": 1.1, "height_m": 1.0}})


def test_resolution_must_divide_the_cell():
    with pytest.raises(ConfigError, match="resolution_m=0.03 does not divide cell_m=0.25"):
        config_from_dict({"area": {"width_m": 1.0, "height_m": 1.0, "resolution_m": 0.03}})


@pytest.mark.parametrize("field", ["start_cell", "goal_cell"])
def test_robot_cell_beyond_the_area(field):
    # 1 m x 1 m with 0.25 m cells: 16 cells
    area = {"width_m": 1.0, "height_m": 1.0}
    assert config_from_dict({"area": area, "robot": {field: 16}}).robot.model_dump()[field] == 16
    with pytest.raises(ConfigError) as e:
        config_from_dict({"area": area, "robot": {field: 17}})
    assert f"robot.{field}=17" in str(e.value) and "16 cells" in str(e.value)


def test_obstacle_trigger_cell_beyond_the_area():
    ob = {"id": "late", "shape": {"type": "circle", "center": [0.5, 0.5], "radius": 0.1},
          "appear_when_robot_in_cell": 17}
    with pytest.raises(ConfigError, match="'late'.*cell 17"):
        config_from_dict({"area": {"width_m": 1.0, "height_m": 1.0}, "world": {"obstacles": [ob]}})


def test_obstacle_time_rules():
    shape = {"type": "rect", "min": [0.1, 0.1], "max": [0.2, 0.2]}
    with pytest.raises(ConfigError, match="not both"):
        config_from_dict({"world": {"obstacles": [
            {"id": "a", "shape": shape, "appear_s": 1.0, "appear_when_robot_in_cell": 3}]}})
    with pytest.raises(ConfigError, match="disappear_s must be after appear_s"):
        config_from_dict({"world": {"obstacles": [
            {"id": "a", "shape": shape, "appear_s": 2.0, "disappear_s": 2.0}]}})
    with pytest.raises(ConfigError, match="unique"):
        config_from_dict({"world": {"obstacles": [{"id": "a", "shape": shape}, {"id": "a", "shape": shape}]}})


def test_rect_must_be_ordered():
    with pytest.raises(ConfigError, match="min < max"):
        config_from_dict({"world": {"obstacles": [
            {"id": "a", "shape": {"type": "rect", "min": [0.2, 0.1], "max": [0.1, 0.2]}}]}})


def test_explicit_layout_rules():
    with pytest.raises(ConfigError, match="non-empty"):
        config_from_dict({"sensors": {"kind": "explicit"}})
    s = {"id": 3, "x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0}
    with pytest.raises(ConfigError, match="unique"):
        config_from_dict({"sensors": {"kind": "explicit", "sensors": [s, s]}})


def test_network_prefix_pattern():
    assert config_from_dict({"network": {"prefix": "lab/run_1"}}).network.prefix == "lab/run_1"
    with pytest.raises(ConfigError, match="network.prefix"):
        config_from_dict({"network": {"prefix": "bad prefix/*"}})


def test_models_are_frozen():
    cfg = load_config(None)
    with pytest.raises(Exception):
        cfg.area.width_m = 3.0  # type: ignore[misc]


# ---- overrides --------------------------------------------------------------------------------------


def test_override_values_are_json():
    out = apply_overrides({}, ["robot.radius_m=0.1", "planner.corridor_m=0", "sensor_model.angular_modulation=true",
                               "aggregation.drop_on_jump_m=null", "network.connect=[\"tcp/1.2.3.4:7447\"]"])
    assert out == {
        "robot": {"radius_m": 0.1},
        "planner": {"corridor_m": 0},
        "sensor_model": {"angular_modulation": True},
        "aggregation": {"drop_on_jump_m": None},
        "network": {"connect": ["tcp/1.2.3.4:7447"]},
    }


def test_override_bare_string():
    assert apply_overrides({}, ["aggregation.union=max"]) == {"aggregation": {"union": "max"}}
    assert apply_overrides({}, ["name = my run"]) == {"name": "my run"}


def test_override_does_not_mutate_its_input():
    data = {"robot": {"radius_m": 0.08}}
    out = apply_overrides(data, ["robot.radius_m=0.2"])
    assert data == {"robot": {"radius_m": 0.08}} and out == {"robot": {"radius_m": 0.2}}


@pytest.mark.parametrize("bad,what", [("robot.radius_m", "not of the form"), ("=3", "names no field"),
                                      ("name.sub=3", "'name' is not a section")])
def test_bad_override(bad, what):
    with pytest.raises(ConfigError, match=what):
        apply_overrides({"name": "x"}, [bad])


def test_override_applied_on_top_of_a_file(tmp_path):
    p = write(tmp_path, "[robot]\nradius_m = 0.05\n")
    cfg = load_config(p, ["robot.radius_m=0.07", "aggregation.union=max"])
    assert cfg.robot.radius_m == 0.07 and cfg.aggregation.union == "max"


def test_override_that_breaks_validation_names_the_field(tmp_path):
    p = write(tmp_path, "")
    with pytest.raises(ConfigError, match="robot.radius_m"):
        load_config(p, ["robot.radius_m=-0.1"])
    with pytest.raises(ConfigError, match="aggregation.union"):
        load_config(p, ["aggregation.union=median"])


# ---- shipped scenarios and JSON round trip -----------------------------------------------------------


def test_there_are_shipped_scenarios():
    assert CONFIGS, "configs/*.toml is empty"


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.name
    assert config_from_json(dump_config(cfg)) == cfg


# ---- non-finite numbers --------------------------------------------------------------------------


def test_infinite_area_is_a_config_error(tmp_path):
    p = write(tmp_path, "[area]\nwidth_m = inf\n")
    with pytest.raises(ConfigError, match="area.width_m"):
        load_config(p)


def test_nan_parameter_is_a_config_error(tmp_path):
    p = write(tmp_path, "[sensor_model]\nd_v_m = nan\n")
    with pytest.raises(ConfigError, match="sensor_model.d_v_m"):
        load_config(p)
