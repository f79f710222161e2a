"""``secure init`` and the CLIs' ``--secure DIR`` / ``--zenoh-config FILE``.

Bad input is one ``error:`` line and exit 2 (checked in-process: it fails before any session).
The end-to-end test runs the real processes secured (a tiled CCD, its workers, two node
processes, a robot) and checks that a robot gets a plan, and that a robot identity's world
command is refused while the operator's is applied.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from ccd_server.cli import main as ccd_main
from conftest import free_port, wait_for_sync
from robot_client.cli import main as robot_main
from sensor_nodes.cli import main as nodes_main
from wsn_common.config import load_config
from wsn_common.io.cli import identity_overlays, read_json5
from wsn_common.io.zenoh_bus import Bus
from wsn_common.protocol import CcdStatus, Keys

pytest.importorskip("cryptography")

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs" / "paper_dynamic.toml")
K = Keys("wsn")


@pytest.fixture(scope="module")
def ids(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "ids"
    assert ccd_main(["secure", "init", "--config", CFG, "--out", str(out), "--nodes", "2",
                     "--robots", "r1,r2"]) == 0
    return out


def one_error(capsys, fn, argv) -> str:
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_secure_init_writes_one_private_folder_per_identity(ids, capsys):
    assert sorted(p.name for p in ids.iterdir()) == ["ca", "ccd", "node0", "node1", "operator",
                                                     "robot-r1", "robot-r2"]
    for ident in ("ccd", "node0", "robot-r2", "operator"):
        folder = ids / ident
        for name in ("cert.pem", "key.pem", "ca.pem", "credentials", "zenoh.json5"):
            assert (folder / name).is_file(), (ident, name)
        assert stat.S_IMODE((folder / "key.pem").stat().st_mode) == 0o600
        assert (folder / "credentials").read_text().startswith(f"{ident}:")
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((ids / "robot-r1" / "cert.pem").read_bytes())
    assert cert.subject.rfc4514_string() == "CN=robot-r1"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    ccd = read_json5(ids / "ccd" / "zenoh.json5", "ccd")
    assert ccd["mode"] == "router" and ccd["access_control"]["default_permission"] == "deny"
    users = (ids / "ccd" / "users").read_text().splitlines()
    assert sorted(u.split(":")[0] for u in users) == ["ccd", "node0", "node1", "operator", "robot-r1", "robot-r2"]
    # a second init into the same folder would mix two CAs: refused
    assert "already holds" in one_error(capsys, ccd_main, ["secure", "init", "--config", CFG, "--out", str(ids),
                                                           "--nodes", "1", "--robots", "r1"])


def test_an_identity_file_alone_plus_an_endpoint_opens_a_session(ids):
    ep = f"tls/127.0.0.1:{free_port()}"
    ccd_conf = zenoh.Config.from_file(str(ids / "ccd" / "zenoh.json5"))  # Zenoh's own parser
    ccd_conf.insert_json5("listen/endpoints", json.dumps([ep]))
    got: list[str] = []
    with zenoh.open(ccd_conf) as ccd:
        ccd.declare_subscriber("wsn/**", lambda s: got.append(str(s.key_expr)))
        conf = zenoh.Config.from_file(str(ids / "node1" / "zenoh.json5"))
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        with zenoh.open(conf) as node1:
            node1.put(K.readings("node0"), b"refused")
            node1.put(K.readings("node1"), b"ok")
            wait_for_sync(lambda: got, timeout_s=5.0)
            time.sleep(0.2)
    assert got == [K.readings("node1")]


@pytest.mark.parametrize("argv_tail,needle", [
    (["--secure", "/nonexistent/ids"], "not a folder"),
    (["--secure", "{ids}", "--identity", "robot-r9"], "no identity 'robot-r9'"),
    (["--zenoh-config", "/nonexistent/z.json5"], "cannot read it"),
    (["--zenoh-config", "{bad}"], "not valid JSON5"),
    (["--zenoh-config", "{unknown}"], "unknown Zenoh config key 'transprot'"),
    (["--secure", "{ids}", "--connect", "udp/127.0.0.1:7447"], "links only over TLS"),
    (["--secure", "{ids}", "--listen", "tcp/127.0.0.1:0"], "only the CCD listens"),
])
def test_bad_secure_options_are_one_error_line(ids, tmp_path, capsys, argv_tail, needle):
    (tmp_path / "bad.json5").write_text("{mode: 'peer',,}")
    (tmp_path / "unknown.json5").write_text("{transprot: {}}  // a typo\n")
    tail = [a.format(ids=ids, bad=tmp_path / "bad.json5", unknown=tmp_path / "unknown.json5") for a in argv_tail]
    if "--connect" not in tail:
        tail += ["--connect", "tcp/127.0.0.1:7447"]
    line = one_error(capsys, robot_main, ["run", "--config", CFG, "--robot-id", "r1", *tail])
    assert needle in line


def test_a_node_run_needs_every_childs_identity(ids, capsys):
    line = one_error(capsys, nodes_main, ["run", "--config", CFG, "--nodes", "3", "--secure", str(ids),
                                          "--connect", "tcp/127.0.0.1:7447"])
    assert "no identity 'node2'" in line
    line = one_error(capsys, nodes_main, ["run", "--config", CFG, "--nodes", "2", "--node-index", "1", "--node-id",
                                          "evil", "--secure", str(ids), "--connect", "tcp/127.0.0.1:7447"])
    assert "may publish only as that node" in line


def test_a_process_whose_identity_is_not_accepted_cannot_connect(ids, tmp_path, capsys):
    ep = f"tls/127.0.0.1:{free_port()}"
    net = load_config(CFG).network
    other = tmp_path / "other"
    assert ccd_main(["secure", "init", "--config", CFG, "--out", str(other), "--nodes", "1", "--robots", "r1"]) == 0
    capsys.readouterr()
    with Bus.open(net, listen=[ep], connect=[], overlays=identity_overlays(net, ids, "ccd"), secure=True):
        line = one_error(capsys, nodes_main, ["world", "list", "--secure", str(other), "--connect", ep,
                                              "--set", "network.secure_connect_timeout_s=1"])
    assert "cannot open a Zenoh session" in line and "secured" in line


def test_zenoh_config_merges_over_the_defaults(tmp_path):
    from wsn_common.io.zenoh_bus import zenoh_config

    f = tmp_path / "z.json5"
    f.write_text("// JSON5: comments, unquoted keys, trailing commas\n"
                 "{transport: {link: {tx: {keep_alive: 8,},},}, scouting: {gossip: {enabled: false}}}\n")
    net = load_config(CFG).network
    conf = zenoh_config(net, overlays=[("f", read_json5(f, "--zenoh-config"))])
    assert json.loads(conf.get_json("transport/link/tx/keep_alive")) == 8
    assert json.loads(conf.get_json("transport/link/tx/lease")) == int(net.lease_s * 1000)  # kept
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False  # ours, kept


# ---- end to end ------------------------------------------------------------------------------


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=open(log, "wb"),
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=os.environ.copy())


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.e2e
def test_secured_processes_tiled_ccd_nodes_and_robot_get_a_plan(ids, tmp_path):
    cfg = load_config(CFG)
    net = cfg.network
    ep = f"tls/127.0.0.1:{free_port()}"
    secure = ["--secure", str(ids)]
    procs = [_start(["ccd_server.cli", "run", "--config", CFG, "--listen", ep, "--tiles", "2x1",
                     "--no-baselines", "--report-s", "5", *secure], tmp_path / "ccd.log")]
    try:
        procs.append(_start(["sensor_nodes.cli", "run", "--config", CFG, "--nodes", "2", "--connect", ep, *secure],
                            tmp_path / "nodes.log"))
        with Bus.open(net, listen=[], connect=[ep], overlays=identity_overlays(net, ids, "operator"),
                      secure=True) as bus:
            def warm():
                replies = bus.get(K.ccd_status, timeout_s=2.0)
                st = CcdStatus.from_bytes(replies[0][1]) if replies else None
                return st if st and st.sensors_alive == 1600 and st.readings_applied > 20000 else None

            st = wait_for_sync(warm, timeout_s=120.0, what="a warm secured tiled map")
            assert len(st.tiles) == 2 and st.nodes_alive == 2
            trace = tmp_path / "trace.json"
            robot = subprocess.run([sys.executable, "-m", "robot_client.cli", "run", "--config", CFG,
                                    "--robot-id", "r1", "--connect", ep, "--duration", "6", "--trace", str(trace),
                                    *secure], cwd=ROOT, capture_output=True, text=True, timeout=60)
            run = json.loads(trace.read_text())
            assert run["plans"], robot.stderr[-2000:]
            # a robot identity may not change the world: not applied (not confirmed); the operator may
            refused = subprocess.run([sys.executable, "-m", "sensor_nodes.cli", "world", "add", "boxr", "--rect",
                                      "2.0,2.0,2.2,2.3", "--connect", ep, "--timeout", "3", *secure,
                                      "--identity", "robot-r2"], cwd=ROOT, capture_output=True, text=True,
                                     timeout=60)
            assert refused.returncode == 1 and "not confirmed" in refused.stderr
            ok = subprocess.run([sys.executable, "-m", "sensor_nodes.cli", "world", "add", "boxo", "--rect",
                                 "2.0,2.0,2.2,2.3", "--connect", ep, "--timeout", "10", *secure],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert ok.returncode == 0, ok.stderr[-2000:]
            assert "applied on 2/2 nodes" in ok.stdout
    finally:
        _stop(procs)


def test_the_minimal_robot_example_runs_secured_from_its_identity_file_alone(ids):
    """examples/minimal_robot.py with ``--zenoh-config DIR/robot-r1/zenoh.json5``: its goal reaches
    the CCD and it follows the CCD's plan; the same example as robot-r2 cannot speak for r1."""
    from wsn_common.protocol import PathMsg

    net = load_config(CFG).network
    ep = f"tls/127.0.0.1:{free_port()}"
    goals: list[str] = []

    def run_example(identity: str) -> subprocess.CompletedProcess | None:
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "examples" / "minimal_robot.py"), "--connect", ep, "--robot-id", "r1",
             "--zenoh-config", str(ids / identity / "zenoh.json5"), "--start", "1.0,1.0", "--goal", "1.3,1.0",
             "--speed", "1.0", "--duration", "6"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        plan = PathMsg(plan_id=5, map_version=1, waypoints=[[1.0, 1.0], [1.3, 1.0]], cost=0.3,
                       reason="new_goal", stamp=0.0)
        try:
            while proc.poll() is None:
                if goals:
                    ccd.put(K.robot_path("r1"), plan.model_copy(update={"stamp": time.time()}).to_bytes(),
                            command=True)
                time.sleep(0.2)
            out, err = proc.communicate(timeout=5)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)

    with Bus.open(net, listen=[ep], connect=[], overlays=identity_overlays(net, ids, "ccd"), secure=True) as ccd:
        ccd.subscribe(K.robot_goal("r1"), lambda key, payload: goals.append(key))
        wrong = run_example("robot-r2")  # its goal for r1 is refused: no plan, no arrival
        assert wrong.returncode == 1 and not goals
        right = run_example("robot-r1")
    assert right.returncode == 0, right.stderr[-2000:]
    assert json.loads(right.stdout.strip().splitlines()[-1])["arrived"] is True


def test_session_spec_layers_defaults_identity_file_and_command_line(ids, tmp_path):
    from robot_client.cli import build_parser
    from wsn_common.io.cli import load_scenario, session_spec

    f = tmp_path / "z.json5"
    f.write_text("{connect: {endpoints: ['tcp/127.0.0.1:7001']}, transport: {link: {tx: {keep_alive: 8}}}}")
    parse = build_parser().parse_args
    args = parse(["run", "--config", CFG, "--robot-id", "r1", "--zenoh-config", str(f)])
    spec = session_spec(load_scenario(args), args)
    assert spec.connect == ["tcp/127.0.0.1:7001"] and not spec.secure  # the file's endpoint
    args = parse(["run", "--config", CFG, "--robot-id", "r1", "--zenoh-config", str(f), "--secure", str(ids)])
    spec = session_spec(load_scenario(args), args, "robot-r1")
    assert spec.connect == ["tls/127.0.0.1:7001"] and spec.listen == [] and spec.identity == "robot-r1"
    assert [what.split(" ")[0] for what, _t in spec.overlays] == ["--secure", "network.secure_connect_timeout_s",
                                                                  "--zenoh-config"]
    assert spec.child_options == ("--secure", str(ids.resolve()), "--zenoh-config", str(f.resolve()))
    args = parse(["run", "--config", CFG, "--robot-id", "r1", "--zenoh-config", str(f), "--connect",
                  "tcp/127.0.0.1:7002"])
    assert session_spec(load_scenario(args), args).connect == ["tcp/127.0.0.1:7002"]  # the option wins
