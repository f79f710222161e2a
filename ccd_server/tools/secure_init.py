"""``ccd-server secure init``: a CA and one identity per process, each with its Zenoh config.

::

    ccd-server secure init --config FILE --out DIR --nodes K --robots ID,ID... [--operators N]

For every identity (``ccd``, ``node0``..``node{K-1}``, ``robot-{id}``, ``operator`` or
``operator0..``) it writes ``DIR/{identity}/``: ``cert.pem`` (signed by the deployment's CA,
common name = the identity, subject alternative names ``--san``, default ``IP:127.0.0.1``),
``key.pem`` (mode 0600), ``credentials`` (``user:password``, 0600), ``ca.pem`` and
``zenoh.json5``: a complete Zenoh config of that identity (mutual TLS, user/password, the CCD as
router with the access-control rules of ``wsn_common.security``). That file alone, with
``connect/endpoints`` added, opens a session as that identity. ``DIR/ca/`` keeps the CA's key
(needed only to add identities later: keep it off the machines that run processes). Paths in
the configs are absolute: move DIR and run ``secure init`` again.

``cryptography`` comes with the optional ``secure`` extra (``pip install 'fuzzy-wsn-nav[secure]'``).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError
from wsn_common.security import (
    CCD_IDENTITY,
    Identity,
    IdentityFiles,
    access_control,
    deployment_identities,
    zenoh_security_config,
)

CONFIG_NAME = "zenoh.json5"
CA_DIR = "ca"
DEFAULT_SANS = ("127.0.0.1",)


def _crypto():
    """The ``cryptography`` modules, or one clear error when the extra is not installed."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise ConfigError("secure init needs the 'cryptography' package: "
                          "pip install 'fuzzy-wsn-nav[secure]'") from None
    return x509, hashes, serialization, ec, NameOID, ExtendedKeyUsageOID


def _san_entries(x509, sans: list[str]) -> list:
    out = []
    for s in sans:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(s)))
        except ValueError:
            out.append(x509.DNSName(s))
    return out


@dataclass(frozen=True)
class _Ca:
    cert: object
    key: object


def _pem_key(serialization, key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, *, private: bool = False) -> None:
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def make_ca(days: int):
    """A self-signed CA (EC P-256): the deployment's trust root."""
    x509, hashes, _ser, ec, NameOID, _eku = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fuzzy-wsn-nav deployment CA")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return _Ca(cert, key)


def make_leaf(ca: _Ca, common_name: str, sans: list[str], days: int):
    """(certificate, key) of one identity: CN = the identity, usable as TLS server and client
    (every process both accepts and makes links), signed by ``ca``."""
    x509, hashes, _ser, ec, NameOID, EKU = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca.cert.subject).public_key(key.public_key())  # type: ignore[attr-defined]
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(_san_entries(x509, sans)), critical=False)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
            .sign(ca.key, hashes.SHA256()))  # type: ignore[arg-type]
    return cert, key


def secure_init(cfg: ScenarioConfig, out: Path, *, nodes: int, robots: list[str], operators: int = 1,
                sans: list[str] | None = None, days: int = 365) -> list[Identity]:
    """Write the CA and every identity's folder under ``out`` (which must not hold a CA yet);
    return the identities."""
    _x509, _hashes, serialization, _ec, _n, _e = _crypto()
    identities = deployment_identities(nodes, robots, operators)
    out = out.resolve()
    if (out / CA_DIR).exists():
        raise ConfigError(f"--out {out}: already holds a deployment ({CA_DIR}/ exists); use a new folder")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / CA_DIR).mkdir()
    except OSError as err:
        raise ConfigError(f"--out {out}: {err.strerror}") from None
    sans = list(sans or DEFAULT_SANS)
    ca = make_ca(days)
    ca_pem = ca.cert.public_bytes(serialization.Encoding.PEM)  # type: ignore[attr-defined]
    _write(out / CA_DIR / "ca.pem", ca_pem)
    _write(out / CA_DIR / "ca.key.pem", _pem_key(serialization, ca.key), private=True)
    passwords = {i.name: secrets.token_urlsafe(24) for i in identities}
    dictionary = out / CCD_IDENTITY / "users"
    acl = access_control(cfg.network.prefix, identities)
    for ident in identities:
        folder = out / ident.name
        folder.mkdir(exist_ok=True)
        cert, key = make_leaf(ca, ident.name, sans, days)
        _write(folder / "ca.pem", ca_pem)
        _write(folder / "cert.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write(folder / "key.pem", _pem_key(serialization, key), private=True)
        _write(folder / "credentials", f"{ident.name}:{passwords[ident.name]}\n".encode(), private=True)
        is_ccd = ident.name == CCD_IDENTITY
        files = IdentityFiles(ca_certificate=str(folder / "ca.pem"), certificate=str(folder / "cert.pem"),
                              private_key=str(folder / "key.pem"), user=ident.name,
                              password=passwords[ident.name],
                              dictionary_file=str(dictionary) if is_ccd else None)
        conf = zenoh_security_config(
            ident, files, lease_ms=int(cfg.network.lease_s * 1000),
            connect_timeout_ms=int(cfg.network.secure_connect_timeout_s * 1000),
            acl=acl if is_ccd else None)
        text = ("// Zenoh config of identity " + json.dumps(ident.name) + " (ccd-server secure init);"
                " add connect/endpoints: [\"tls/HOST:PORT\"]\n" + json.dumps(conf, indent=1) + "\n")
        _write(folder / CONFIG_NAME, text.encode(), private=True)
    _write(dictionary, "".join(f"{n}:{pw}\n" for n, pw in passwords.items()).encode(), private=True)
    return identities


def parse_robots(text: str) -> list[str]:
    """``--robots r1,r2`` -> ["r1", "r2"] (an empty text: no robots)."""
    return [r.strip() for r in text.split(",") if r.strip()]


def cmd_secure_init(args) -> int:
    from wsn_common.io.cli import load_scenario

    cfg = load_scenario(args)
    if args.action != "init":  # pragma: no cover - argparse allows only init
        raise ConfigError(f"secure {args.action}: unknown action")
    if args.days < 1:
        raise ConfigError("--days must be >= 1")
    idents = secure_init(cfg, Path(args.out), nodes=args.nodes, robots=parse_robots(args.robots),
                         operators=args.operators, sans=args.san or None, days=args.days)
    print(json.dumps({"out": str(Path(args.out).resolve()), "identities": [i.name for i in idents],
                      "ccd_config": str((Path(args.out) / CCD_IDENTITY / CONFIG_NAME).resolve())}))
    return 0


def register(sub) -> None:
    """``ccd-server secure init``: registered by ``ccd_server.cli``."""
    from wsn_common.io.cli import add_command, add_common_options

    sec = add_command(sub, "secure", "create the identities of a secured deployment")
    ssub = sec.add_subparsers(dest="action", required=True, metavar="ACTION", title="actions")
    p = add_command(ssub, "init", "a CA and one identity (certificate, key, credentials, "
                                  "zenoh.json5) per process, and the CCD's access-control rules")
    add_common_options(p, network=False)
    p.add_argument("--out", required=True, metavar="DIR", help="new folder for the identities")
    p.add_argument("--nodes", type=int, required=True, metavar="K", help="node identities node0..node{K-1}")
    p.add_argument("--robots", required=True, metavar="ID,ID...", help="robot ids (identities robot-ID)")
    p.add_argument("--operators", type=int, default=1, metavar="N",
                   help="operator identities: operator, or operator0.. for N > 1")
    p.add_argument("--san", action="append", default=[], metavar="IP|DNS",
                   help="subject alternative name of every certificate, repeatable "
                        "(default: 127.0.0.1; add the CCD's address across machines)")
    p.add_argument("--days", type=int, default=365, help="certificate validity")
    p.set_defaults(func=cmd_secure_init)


__all__ = ["CONFIG_NAME", "cmd_secure_init", "make_ca", "make_leaf", "parse_robots", "register",
           "secure_init"]
