"""The identities and access-control rules of a secured deployment, as plain data.

``wsn_common.security.permitted`` reads the rules the way Zenoh does (deny beats allow, deny
by default); ``tests/test_secure_transport.py`` checks the same decisions against Zenoh itself.
"""

from __future__ import annotations

import pytest

from wsn_common.errors import ConfigError
from wsn_common.protocol import Keys
from wsn_common.security import (
    Identity,
    IdentityFiles,
    Role,
    access_control,
    deployment_identities,
    key_matches,
    operator_identities,
    permitted,
    robot_identity,
    zenoh_security_config,
)

K = Keys("wsn")


@pytest.fixture(scope="module")
def acl() -> dict:
    return access_control("wsn", deployment_identities(2, ["r1", "r2"], 1))


def test_identities_of_a_deployment():
    names = [i.name for i in deployment_identities(3, ["r1", "bot_7"], 2)]
    assert names == ["ccd", "node0", "node1", "node2", "robot-r1", "robot-bot_7", "operator0", "operator1"]
    assert operator_identities(1) == ["operator"]
    with pytest.raises(ConfigError, match="robot id"):
        robot_identity("r.odd")
    with pytest.raises(ConfigError, match="twice"):
        deployment_identities(1, ["r1", "r1"])
    with pytest.raises(ConfigError, match="--nodes"):
        deployment_identities(0, [])


@pytest.mark.parametrize("pattern,key,expected", [
    ("wsn/**", "wsn/readings/node0", True), ("wsn/**", "wsn", True), ("wsn/*/path", "wsn/r1/path", True),
    ("wsn/robots/*/path", "wsn/robots/r1/pose", False), ("wsn/robots/r1/**", "wsn/robots/r1/path", True),
    ("wsn/robots/r1/**", "wsn/robots/r10/pose", False), ("wsn/readings/node0", "wsn/readings/node01", False),
    ("wsn/tiles/*/readings/node0", "wsn/tiles/r0c1/readings/node0", True),
])
def test_key_matching(pattern, key, expected):
    assert key_matches(pattern, key) is expected


# who may do what: (identity, message, key, allowed); the table in docs/PROTOCOL.md says the same
WHO_MAY = [
    # a node: only its own readings, announcement, token, world events, per-tile readings, replies
    ("node0", "put", K.readings("node0"), True),
    ("node0", "put", K.tile_readings("r0c1", "node0"), True),
    ("node0", "put", K.sensors("node0"), True),
    ("node0", "put", K.world_events("node0"), True),
    ("node0", "liveliness_token", K.node_token("node0"), True),
    ("node0", "reply", K.world_state("node0"), True),
    ("node0", "put", K.readings("node1"), False),
    ("node0", "put", K.tile_readings("r0c1", "node1"), False),
    ("node0", "put", K.sensors("node1"), False),
    ("node0", "liveliness_token", K.node_token("evil"), False),
    ("node0", "declare_queryable", K.sensors("node1"), False),
    ("node0", "put", K.ccd_tiling, False),
    ("node0", "put", K.robot_path("r1"), False),
    ("node0", "put", K.world_commands, False),
    ("node0", "put", K.robot_pose("r1"), False),
    # the CCD's class: plans, tiling, map updates, tile traffic
    ("ccd", "put", K.robot_path("r1"), True),
    ("ccd", "put", K.ccd_tiling, True),
    ("ccd", "put", K.ccd_map_updates, True),
    ("ccd", "put", K.tile_sums("r0c0"), True),
    ("ccd", "liveliness_token", K.tile_worker("r0c0"), True),
    ("ccd", "put", K.readings("node0"), False),
    # a robot: its own pose, goal and lifecycle keys, never its path, never others'
    ("robot-r1", "put", K.robot_pose("r1"), True),
    ("robot-r1", "put", K.robot_goal("r1"), True),
    ("robot-r1", "liveliness_token", "wsn/robots/r1/alive", True),
    ("robot-r1", "put", K.robot_path("r1"), False),
    ("robot-r2", "put", K.robot_pose("r1"), False),
    ("robot-r2", "put", K.robot_goal("r1"), False),
    ("robot-r2", "put", K.robot_path("r1"), False),
    ("robot-r1", "put", K.world_commands, False),
    ("robot-r1", "put", K.ccd_tiling, False),
    # an operator: world commands and goals for any robot, nothing else
    ("operator", "put", K.world_commands, True),
    ("operator", "put", K.robot_goal("r2"), True),
    ("operator", "put", K.robot_pose("r2"), False),
    ("operator", "put", K.robot_path("r2"), False),
    # reads are open to every identity, closed to strangers
    ("robot-r2", "declare_subscriber", K.readings_all, True),
    ("operator", "query", K.world_state_all, True),
    ("stranger", "declare_subscriber", K.readings_all, False),
    ("stranger", "put", K.world_commands, False),
]


@pytest.mark.parametrize("identity,message,key,allowed", WHO_MAY)
def test_who_may_do_what(acl, identity, message, key, allowed):
    assert permitted(acl, identity, message, key) is allowed


def test_the_ccd_delivers_to_every_identity_what_it_let_in(acl):
    for ident in ("node0", "robot-r1", "operator", "ccd"):
        assert permitted(acl, ident, "put", K.robot_path("r1"), flow="egress")
    assert not permitted(acl, "stranger", "put", K.robot_path("r1"), flow="egress")


def test_subjects_need_both_the_certificate_name_and_the_user_name(acl):
    node0 = next(s for s in acl["subjects"] if s["id"] == "node0")
    assert node0 == {"id": "node0", "cert_common_names": ["node0"], "usernames": ["node0"]}
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))


def test_rules_follow_the_prefix():
    acl = access_control("lab/a", deployment_identities(1, ["r1"]))
    assert permitted(acl, "node0", "put", Keys("lab/a").readings("node0"))
    assert not permitted(acl, "node0", "put", K.readings("node0"))


def test_the_ccd_is_the_router_with_the_rules_and_everyone_else_its_client(acl):
    files = IdentityFiles("/d/ca.pem", "/d/cert.pem", "/d/key.pem", "node0", "pw")
    node = zenoh_security_config(Identity("node0", Role.NODE, "node0"), files, lease_ms=1000,
                                 connect_timeout_ms=5000)
    assert node["mode"] == "client" and "access_control" not in node
    assert node["scouting"]["gossip"]["enabled"] is False
    tls = node["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["connect_certificate"] == "/d/cert.pem"
    assert node["transport"]["auth"]["usrpwd"] == {"user": "node0", "password": "pw"}
    ccd = zenoh_security_config(Identity("ccd", Role.CCD), IdentityFiles(
        "/c/ca.pem", "/c/cert.pem", "/c/key.pem", "ccd", "pw2", "/c/users"), lease_ms=1000,
        connect_timeout_ms=5000, acl=acl)
    assert ccd["mode"] == "router" and ccd["access_control"] is acl
    assert ccd["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/c/users"
