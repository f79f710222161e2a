"""The three CLIs: a bad scenario, override or option prints one ``error: ...`` line and exits 2.

Each ``cli.main`` runs in-process; ``Bus.open`` is replaced by a tripwire, so a test fails if an
error case would open a Zenoh session before reporting the problem.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from wsn_common.io import cli as cli_common

from ccd_server import cli as ccd_cli
from wsn_common.io.zenoh_bus import Bus
from robot_client import cli as robot_cli
from sensor_nodes import cli as nodes_cli

ROOT = Path(__file__).resolve().parent.parent
CONFIG = str(ROOT / "configs" / "paper_static.toml")  # 20 x 20 cells, robot.start_cell = 1, no goal_cell


@pytest.fixture(autouse=True)
def no_zenoh(monkeypatch):
    def tripwire(*args, **kwargs):
        raise AssertionError("an error case opened a Zenoh session")

    monkeypatch.setattr(Bus, "open", staticmethod(tripwire))
    # keep the root logger of the test run untouched
    monkeypatch.setattr(cli_common, "setup_logging", lambda level="INFO": None)


@pytest.fixture
def bad_toml(tmp_path) -> str:
    p = tmp_path / "broken.toml"
    p.write_text("[area\nwidth_m = 1\n", encoding="utf-8")
    return str(p)


def run_main(main, argv, capsys) -> str:
    """Run a CLI main, expect exit status 2, return its single stderr line."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


# ---- ccd-server build-map ------------------------------------------------------------------------------------


def build_map(*extra, out="/tmp/never-written.npz"):
    return ["build-map", "--rounds", "1", "--out", out, *extra]


@pytest.mark.parametrize("extra,words", [
    (["--config", "/nonexistent/scenario.toml"], ["/nonexistent/scenario.toml", "no such file"]),
    (["--config", CONFIG, "--set", "robot.radius_m"], ["robot.radius_m", "section.field=value"]),
    (["--config", CONFIG, "--set", "robot.radius_m=-0.1"], ["robot.radius_m", "greater than 0"]),
    (["--config", CONFIG, "--set", "robot.goal_cell=401"], ["robot.goal_cell=401", "400 cells"]),
    (["--config", CONFIG, "--set", "aggregation.unoin=max"], ["aggregation.unoin"]),
    ([], ["--config FILE is required"]),
])
def test_build_map_bad_config(extra, words, capsys):
    line = run_main(ccd_cli.main, build_map(*extra), capsys)
    for w in words:
        assert w in line


def test_build_map_bad_toml(bad_toml, capsys):
    line = run_main(ccd_cli.main, build_map("--config", bad_toml), capsys)
    assert bad_toml in line and "invalid TOML" in line


def test_build_map_bad_options(tmp_path, capsys):
    line = run_main(ccd_cli.main, ["build-map", "--config", CONFIG, "--rounds", "0", "--out", "x.npz"], capsys)
    assert "--rounds" in line
    missing = tmp_path / "no" / "such" / "map.npz"
    line = run_main(ccd_cli.main, build_map("--config", CONFIG, out=str(missing)), capsys)
    assert "--out" in line and str(missing.parent) in line
    assert not missing.parent.exists()


def test_ccd_run_bad_config(bad_toml, capsys):
    line = run_main(ccd_cli.main, ["run", "--config", bad_toml], capsys)
    assert "invalid TOML" in line


# ---- sensor-nodes run ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("extra,words", [
    (["--config", "/nonexistent/scenario.toml"], ["no such file"]),
    (["--config", CONFIG, "--set", "=3"], ["names no field"]),
    (["--config", CONFIG, "--set", "nodes.rate_hz=5000"], ["nodes.rate_hz"]),
    (["--config", CONFIG, "--nodes", "0"], ["--nodes must be >= 1"]),
    (["--config", CONFIG, "--listen", "tcp/127.0.0.1:0"], ["--listen needs --node-index"]),
])
def test_sensor_nodes_run_errors(extra, words, capsys):
    line = run_main(nodes_cli.main, ["run", *extra], capsys)
    for w in words:
        assert w in line


def test_sensor_nodes_node_index_out_of_range(capsys):
    line = run_main(nodes_cli.main, ["run", "--config", CONFIG, "--nodes", "2", "--node-index", "5"], capsys)
    assert "--node-index" in line


def test_sensor_nodes_bad_node_id(capsys):
    line = run_main(nodes_cli.main, ["run", "--config", CONFIG, "--nodes", "2", "--node-index", "0",
                                     "--node-id", "a/b"], capsys)
    assert "--node-id" in line


def test_sensor_nodes_bad_toml(bad_toml, capsys):
    assert "invalid TOML" in run_main(nodes_cli.main, ["run", "--config", bad_toml], capsys)


def test_sensor_nodes_world_add_bad_shape(capsys):
    line = run_main(nodes_cli.main, ["world", "add", "box", "--rect", "0,0,1"], capsys)
    assert "--rect" in line and "expected 4 numbers" in line


# ---- robot-client run ------------------------------------------------------------------------------------------


def robot(*extra):
    return ["run", "--config", CONFIG, "--robot-id", "r1", *extra]


@pytest.mark.parametrize("goal,words", [
    ("abc", ["--goal", "'abc'", "neither a cell ID nor x,y"]),
    ("401", ["--goal cell 401", "1..400"]),
    ("0", ["--goal cell 0"]),
    ("9,9", ["--goal", "outside", "5.0 x 5.0"]),
    ("1,2,3", ["--goal", "neither"]),
])
def test_robot_client_bad_goal(goal, words, capsys):
    line = run_main(robot_cli.main, robot("--goal", goal), capsys)
    for w in words:
        assert w in line


def test_robot_client_bad_start(capsys):
    assert "--start" in run_main(robot_cli.main, robot("--goal", "400", "--start", "x,1"), capsys)


def test_robot_client_goal_required(capsys):
    assert "--goal is required" in run_main(robot_cli.main, robot(), capsys)


def test_robot_client_bad_config_and_override(bad_toml, capsys):
    line = run_main(robot_cli.main, ["run", "--config", bad_toml, "--robot-id", "r1", "--goal", "2"], capsys)
    assert "invalid TOML" in line
    line = run_main(robot_cli.main, robot("--goal", "2", "--set", "robot.max_speed_mps=fast"), capsys)
    assert "robot.max_speed_mps" in line
    line = run_main(robot_cli.main, robot("--goal", "2", "--set", "area.resolution_m=0.03"), capsys)
    assert "resolution_m=0.03 does not divide" in line


def test_robot_client_bad_robot_id(capsys):
    assert "--robot-id" in run_main(robot_cli.main, ["run", "--config", CONFIG, "--robot-id", "a/b",
                                                     "--goal", "2"], capsys)


# ---- the real entry point ---------------------------------------------------------------------------------------


def test_entry_point_prints_no_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "robot_client.cli", "run", "--config", CONFIG, "--robot-id", "r1", "--goal", "9,9"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --goal (9.0, 9.0) is outside the 5.0 x 5.0 m area"]
    assert proc.stdout == ""


# ---- ccd-server run --tiles / tile-worker ---------------------------------------------------------------------


@pytest.mark.parametrize("spec,why", [("0x1", "COLSxROWS"), ("2by1", "COLSxROWS"), ("21x1", "only 20 x 20 cells"),
                                      ("9x9", "at most 64 tiles")])
def test_run_refuses_bad_tiles(spec, why, capsys):
    err = run_main(ccd_cli.main, ["run", "--config", CONFIG, "--tiles", spec], capsys)
    assert why in err


def test_tile_worker_needs_a_layout_and_a_tile_of_it(capsys):
    assert "needs --tiles" in run_main(ccd_cli.main, ["tile-worker", "--config", CONFIG, "--tile", "r0c0"], capsys)
    err = run_main(ccd_cli.main, ["tile-worker", "--config", CONFIG, "--tiles", "2x1", "--tile", "r1c0"], capsys)
    assert "no tile 'r1c0'" in err and "r0c0, r0c1" in err


def test_bad_tiles_in_the_scenario_file_name_the_field(capsys):
    err = run_main(ccd_cli.main, ["run", "--config", CONFIG, "--set", "ccd.tiles=\"2x\""], capsys)
    assert "ccd.tiles" in err


# ---- endpoints: malformed (checked before any session) and busy (Zenoh's error, one line) -------------------

REAL_BUS_OPEN = Bus.__dict__["open"]  # the classmethod, before the tripwire replaces it


@pytest.fixture
def busy_endpoint():
    """A loopback endpoint whose port another socket is listening on."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield f"tcp/127.0.0.1:{s.getsockname()[1]}"


MALFORMED = [("tcp/nonsense", "HOST:PORT"), ("foo", "PROTOCOL/ADDRESS"), ("tcp/127.0.0.1:70000", "port 70000")]
COMMANDS = {
    "ccd-server run": (ccd_cli.main, ["run", "--config", CONFIG]),
    "ccd-server tile-worker": (ccd_cli.main, ["tile-worker", "--config", CONFIG, "--tiles", "2x1", "--tile", "r0c0"]),
    "sensor-nodes run": (nodes_cli.main, ["run", "--config", CONFIG, "--nodes", "2"]),
    "sensor-nodes run --node-index": (nodes_cli.main, ["run", "--config", CONFIG, "--nodes", "2", "--node-index", "0"]),
    "sensor-nodes world list": (nodes_cli.main, ["world", "list"]),
    "robot-client run": (robot_cli.main, robot("--goal", "2")),
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("flag", ["--listen", "--connect"])
@pytest.mark.parametrize("ep,why", MALFORMED)
def test_a_malformed_endpoint_is_one_error_line(command, flag, ep, why, capsys):
    main, argv = COMMANDS[command]
    if command == "sensor-nodes run" and flag == "--listen":
        argv = argv + ["--node-index", "1"]  # without it --listen is refused for another reason
    line = run_main(main, [*argv, flag, ep], capsys)
    assert f"{flag} {ep!r}" in line and why in line, line


@pytest.mark.parametrize("command", ["ccd-server run", "ccd-server tile-worker", "sensor-nodes world list"])
def test_a_busy_port_is_one_error_line(command, busy_endpoint, monkeypatch, capsys):
    monkeypatch.setattr(Bus, "open", REAL_BUS_OPEN)  # the real session, so Zenoh reports the port
    main, argv = COMMANDS[command]
    line = run_main(main, [*argv, "--listen", busy_endpoint], capsys)
    assert line == f"error: cannot listen on {busy_endpoint}: the address is already in use"


@pytest.mark.parametrize("module,argv", [
    ("ccd_server.cli", ["run", "--config", CONFIG]),
    ("sensor_nodes.cli", ["run", "--config", CONFIG, "--nodes", "2", "--node-index", "0"]),
    ("robot_client.cli", ["run", "--config", CONFIG, "--robot-id", "r1", "--goal", "2"]),
])
def test_a_busy_port_prints_no_traceback_from_the_real_entry_point(module, argv, busy_endpoint):
    proc = subprocess.run([sys.executable, "-m", module, *argv, "--listen", busy_endpoint], cwd=ROOT,
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"error: cannot listen on {busy_endpoint}: the address is already in use"], proc.stderr
    assert "Traceback" not in proc.stderr and ".rs" not in proc.stderr


# ---- --help, --version, offered options --------------------------------------------------------------------


def help_text(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    return capsys.readouterr().out


MAINS = {"ccd-server": ccd_cli.main, "sensor-nodes": nodes_cli.main, "robot-client": robot_cli.main}
SUBCOMMANDS = {"ccd-server": ["build-map", "run", "tile-worker", "calibrate", "experiment2"], "sensor-nodes": ["run", "world"],
               "robot-client": ["run"]}


@pytest.mark.parametrize("prog", list(MAINS))
def test_version_is_the_package_version(prog, capsys):
    from importlib.metadata import version

    assert help_text(MAINS[prog], ["--version"], capsys).strip() == f"{prog} {version('fuzzy-wsn-nav')}"


@pytest.mark.parametrize("prog", list(MAINS))
def test_top_level_help_lists_each_subcommand_on_one_line_without_rest_markup(prog, capsys):
    import re

    text = help_text(MAINS[prog], ["--help"], capsys)
    assert "``" not in text and text.startswith(f"usage: {prog} ")
    for name in SUBCOMMANDS[prog]:
        assert re.search(rf"^\s+{re.escape(name)}\s+\S", text, re.M), f"{name} not on one line:\n{text}"


def test_subcommand_help_shows_defaults_and_required_config(capsys):
    text = help_text(ccd_cli.main, ["run", "--help"], capsys)
    usage = text.split("\n\n")[0]
    assert " --config FILE " in usage and "[--config" not in usage
    assert "(default: 10.0)" in text and "(default: INFO)" in text and "(required)" in text
    assert "``" not in text
    text = help_text(nodes_cli.main, ["world", "list", "--help"], capsys)
    assert "[--config FILE]" in text and "(required)" not in text


def test_build_map_offers_no_network_options(capsys):
    text = help_text(ccd_cli.main, ["build-map", "--help"], capsys)
    assert "--connect" not in text and "--listen" not in text and "out/maps" in text
    with pytest.raises(SystemExit) as e:
        ccd_cli.main(build_map("--config", CONFIG, "--connect", "tcp/127.0.0.1:7447"))
    assert e.value.code == 2
    assert "unrecognized arguments: --connect" in capsys.readouterr().err


def test_set_errors_name_the_override_not_the_file(capsys):
    line = run_main(ccd_cli.main, build_map("--config", CONFIG, "--set", "robot.radius_m=-0.1"), capsys)
    assert line.startswith("error: --set robot.radius_m=-0.1: ") and CONFIG not in line
    line = run_main(ccd_cli.main, build_map("--config", CONFIG, "--set", "robot.goal_cell=401"), capsys)
    assert line.startswith("error: --set robot.goal_cell=401: ") and "400 cells" in line
    line = run_main(ccd_cli.main, build_map("--config", CONFIG, "--set", "robot.radius_m"), capsys)
    assert line.startswith("error: --set robot.radius_m: ")


# ---- run outputs go to out/ ---------------------------------------------------------------------------------


def test_default_outputs_are_under_the_ignored_out_folder():
    import shutil

    from ccd_server.tools import demo

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import run_all
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    defaults = [ccd_cli.DEFAULT_MAP_DIR / "x.npz", demo.DEFAULT_OUT / "paper_dynamic.png",
                run_all.DEFAULT_OUT.relative_to(ROOT)]
    assert all(p.parts[0] == "out" for p in defaults), defaults
    if shutil.which("git") and (ROOT / ".git").exists():
        for p in defaults:
            assert subprocess.run(["git", "check-ignore", "-q", str(p)], cwd=ROOT).returncode == 0, p


def test_make_targets_write_under_out():
    """``make -n`` (nothing runs): every --out/--png of demo, figures and bench is under out/."""
    import shutil

    if shutil.which("make") is None:
        pytest.skip("no make")
    plan = subprocess.run(["make", "-n", "-B", "demo", "figures", "bench"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60).stdout
    targets = [w for line in plan.splitlines() for flag, w in zip(line.split(), line.split()[1:])
               if flag in ("--out", "--png")]
    assert len(targets) >= 4, plan  # demo, the maps and figures of build-map, bench
    assert all(t.startswith("out/") for t in targets), targets


def test_a_malformed_endpoint_from_the_scenario_names_the_config_field(capsys):
    line = run_main(nodes_cli.main, ["world", "list", "--set", 'network.connect=["tcp/x"]'], capsys)
    assert line.startswith("error: network.connect 'tcp/x': ") and "HOST:PORT" in line
