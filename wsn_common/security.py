"""Who is who in a secured deployment, and what each may do: identities and Zenoh ACL rules.

Theory of operation
-------------------
``ccd-server secure init`` gives every process its own identity (a certificate whose common
name is the identity, and a user name and password of the same name). Zenoh authenticates the
links (mutual TLS and user/password) and then matches each link to a *subject* of the access
control list by the certificate's common name **and** the user name (both must match, so a
stolen password without the key, or the key without the password, is not enough).

Access control is enforced only by the Zenoh instance that has it configured, on its own links
(``docs/ZENOH.md``). So the rules live in the CCD's config, the CCD runs as the **router** and
every other process is a Zenoh **client** of it: clients cannot link to each other, every
message goes through the CCD, and the CCD checks each message that enters it from a client
(``ingress``) against the rules of that client's identity. Peers with gossip would bypass it.

The rules are derived from the protocol's keys (``wsn_common.protocol.Keys``), per identity:

- everyone authenticated may subscribe, query and watch liveliness anywhere under the prefix,
  and the CCD delivers (``egress``) to anyone what it let in;
- ``node{i}`` publishes only its own readings (untiled and per tile), announcement and world
  events, declares only its own token, and serves only its own announcement and world state;
- ``ccd`` (the CCD's tile workers, and anything else of the CCD's class) publishes plans,
  tiling, map updates and tile traffic: everything under ``{p}/ccd/**`` and ``{p}/robots/*/path``;
- ``robot-{id}`` publishes only under ``{p}/robots/{id}/**`` (pose, goal, lifecycle keys),
  never its own ``path``;
- ``operator*`` sends world commands and goals for any robot.

Everything else is denied (``default_permission: deny``). This module is pure: plain data in,
plain JSON-able dicts out; ``ccd_server.tools.secure_init`` writes them with the certificates.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

from wsn_common.errors import ConfigError
from wsn_common.protocol import NODE_ID_PATTERN, ROBOT_ID_PATTERN

CCD_IDENTITY = "ccd"
OPERATOR_IDENTITY = "operator"
ROBOT_IDENTITY_PREFIX = "robot-"
NODE_IDENTITY_PREFIX = "node"
IDENTITY_PATTERN = r"^[A-Za-z0-9_\-]{1,72}$"

# what a client may *send into* the CCD (ingress); reads are open to every identity
_PUBLISH = ["put", "delete"]
_SERVE = ["declare_queryable", "reply"]
_TOKEN = ["liveliness_token"]
_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_ALL_MESSAGES = _PUBLISH + _SERVE + _TOKEN + _READ


class Role(StrEnum):
    """The class of an identity: decides its rules."""

    CCD = "ccd"
    NODE = "node"
    ROBOT = "robot"
    OPERATOR = "operator"


@dataclass(frozen=True)
class Identity:
    """One process's identity: ``name`` is the certificate's common name, the user name and
    the folder name under the secure DIR; ``subject`` is what its rules are about (the node id,
    the robot id; empty for the CCD and operators)."""

    name: str
    role: Role
    subject: str = ""


def node_identity(index: int) -> str:
    """The identity of node process ``index`` (``sensor-nodes run --nodes K`` child ``index``)."""
    return f"{NODE_IDENTITY_PREFIX}{int(index)}"


def robot_identity(robot_id: str) -> str:
    """The identity of robot ``robot_id``: ``robot-{id}``."""
    if not re.match(ROBOT_ID_PATTERN, robot_id):
        raise ConfigError(f"robot id {robot_id!r} must match {ROBOT_ID_PATTERN}")
    return f"{ROBOT_IDENTITY_PREFIX}{robot_id}"


def operator_identities(n: int) -> list[str]:
    """``operator`` for one operator, ``operator0..operator{n-1}`` for more."""
    if n < 1:
        raise ConfigError("--operators must be >= 1")
    return [OPERATOR_IDENTITY] if n == 1 else [f"{OPERATOR_IDENTITY}{i}" for i in range(n)]


def deployment_identities(nodes: int, robots: list[str], operators: int = 1) -> list[Identity]:
    """Every identity of a deployment: the CCD, ``nodes`` nodes, the robots, the operators."""
    if nodes < 1:
        raise ConfigError("--nodes must be >= 1")
    if len(set(robots)) != len(robots):
        raise ConfigError(f"--robots lists a robot twice: {','.join(robots)}")
    out = [Identity(CCD_IDENTITY, Role.CCD)]
    for i in range(nodes):
        node_id = node_identity(i)
        if not re.match(NODE_ID_PATTERN, node_id):  # pragma: no cover - the pattern allows node<int>
            raise ConfigError(f"node id {node_id!r} must match {NODE_ID_PATTERN}")
        out.append(Identity(node_id, Role.NODE, node_id))
    out += [Identity(robot_identity(r), Role.ROBOT, r) for r in robots]
    out += [Identity(name, Role.OPERATOR) for name in operator_identities(operators)]
    return out


def _rule(rule_id: str, messages: list[str], keys: list[str], *, flows=("ingress",),
          permission: str = "allow") -> dict:
    return {"id": rule_id, "permission": permission, "flows": list(flows), "messages": list(messages),
            "key_exprs": list(keys)}


def identity_rules(prefix: str, ident: Identity) -> list[dict]:
    """The allow (and deny) rules of one identity's ingress at the CCD, from the protocol keys."""
    p = prefix.strip("/")
    n = ident.name
    if ident.role is Role.CCD:
        return [_rule(f"{n}:publish", _PUBLISH + _SERVE, [f"{p}/ccd/**", f"{p}/robots/*/path"]),
                _rule(f"{n}:token", _TOKEN, [f"{p}/ccd/**"])]
    if ident.role is Role.NODE:
        s = ident.subject
        return [_rule(f"{n}:publish", _PUBLISH,
                      [f"{p}/readings/{s}", f"{p}/tiles/*/readings/{s}", f"{p}/sensors/{s}",
                       f"{p}/world/events/{s}"]),
                _rule(f"{n}:serve", _SERVE, [f"{p}/sensors/{s}", f"{p}/world/state/{s}"]),
                _rule(f"{n}:token", _TOKEN, [f"{p}/nodes/{s}"])]
    if ident.role is Role.ROBOT:
        s = ident.subject
        own = [f"{p}/robots/{s}/**"]
        return [_rule(f"{n}:lifecycle", _PUBLISH + _SERVE + _TOKEN, own),
                # deny beats allow: a robot never writes the plans it follows
                _rule(f"{n}:no-path", _PUBLISH + _SERVE, [f"{p}/robots/{s}/path"], permission="deny")]
    return [_rule(f"{n}:command", _PUBLISH, [f"{p}/world/obstacles", f"{p}/robots/*/goal"])]


def access_control(prefix: str, identities: list[Identity]) -> dict:
    """The CCD's ``access_control`` section: deny by default, everyone may read, and each
    identity may write what ``identity_rules`` allows. Subjects match the certificate's common
    name and the user name together."""
    p = prefix.strip("/")
    everyone = [i.name for i in identities]
    rules = [_rule("everyone:read", _READ, [f"{p}/**"]),
             _rule("everyone:deliver", _ALL_MESSAGES, [f"{p}/**"], flows=("egress",))]
    subjects = [{"id": "everyone", "cert_common_names": everyone, "usernames": everyone}]
    policies = [{"id": "everyone", "rules": ["everyone:read", "everyone:deliver"], "subjects": ["everyone"]}]
    for ident in identities:
        own = identity_rules(p, ident)
        rules += own
        subjects.append({"id": ident.name, "cert_common_names": [ident.name], "usernames": [ident.name]})
        policies.append({"id": ident.name, "rules": [r["id"] for r in own], "subjects": [ident.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def key_matches(pattern: str, key: str) -> bool:
    """A concrete ``key`` matches a key expression ``pattern`` (``*``: one chunk, ``**``: any
    number of chunks, as in Zenoh). Enough to read the rules; Zenoh does the real check."""
    pat, chunks = pattern.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(chunks)
        if pat[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(chunks) + 1))
        return j < len(chunks) and (pat[i] == "*" or pat[i] == chunks[j]) and match(i + 1, j + 1)

    return match(0, 0)


def permitted(acl: dict, identity: str, message: str, key: str, flow: str = "ingress") -> bool:
    """What the CCD's ``acl`` decides for ``identity`` sending ``message`` (``put``,
    ``liveliness_token`` ...) on ``key``: a matching deny beats a matching allow, and without a
    matching rule the default applies. The tests check it against Zenoh itself."""
    subjects = {s["id"] for s in acl["subjects"]
                if identity in s.get("cert_common_names", []) and identity in s.get("usernames", [])}
    rules = {r["id"]: r for r in acl["rules"]}
    verdicts = set()
    for pol in acl["policies"]:
        if not subjects.intersection(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if (flow in r["flows"] and message in r["messages"]
                    and any(key_matches(k, key) for k in r["key_exprs"])):
                verdicts.add(r["permission"])
    if "deny" in verdicts:
        return False
    return "allow" in verdicts or acl["default_permission"] == "allow"


@dataclass(frozen=True)
class IdentityFiles:
    """Where one identity's material lies (absolute paths, written into its Zenoh config)."""

    ca_certificate: str
    certificate: str
    private_key: str
    user: str
    password: str
    dictionary_file: str | None = None  # the CCD's: every identity's ``user:password``


def zenoh_security_config(ident: Identity, files: IdentityFiles, *, lease_ms: int,
                          connect_timeout_ms: int, acl: dict | None = None) -> dict:
    """An identity's complete Zenoh config (JSON-able): mutual TLS with its certificate,
    user/password with its credentials, the CCD as router holding ``acl``, everyone else a
    client of it. Add ``connect/endpoints`` (``tls/HOST:PORT``) and it opens a session."""
    tls = {"root_ca_certificate": files.ca_certificate, "enable_mtls": True,
           "verify_name_on_connect": True,
           "listen_certificate": files.certificate, "listen_private_key": files.private_key,
           "connect_certificate": files.certificate, "connect_private_key": files.private_key}
    usrpwd: dict = {"user": files.user, "password": files.password}
    if files.dictionary_file is not None:
        usrpwd["dictionary_file"] = files.dictionary_file
    router = ident.role is Role.CCD and acl is not None
    conf: dict = {
        "mode": "router" if router else "client",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls, "tx": {"lease": lease_ms}}, "auth": {"usrpwd": usrpwd}},
        # a client waits this long for the CCD at open, then fails (one error line)
        "connect": {"timeout_ms": {"router": -1, "peer": -1, "client": connect_timeout_ms},
                    "exit_on_failure": {"router": False, "peer": False, "client": True}},
    }
    if router:
        conf["access_control"] = acl
    return conf


__all__ = ["CCD_IDENTITY", "IDENTITY_PATTERN", "Identity", "IdentityFiles", "OPERATOR_IDENTITY",
           "Role", "access_control", "deployment_identities", "identity_rules", "key_matches",
           "node_identity", "operator_identities", "permitted", "robot_identity",
           "zenoh_security_config"]
