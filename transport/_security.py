"""Production security: who may command a segment, and the credentials that prove it.

The embedded default is a peer session on loopback with no credentials. In production the
coordinator is the zenoh router (on a configurable endpoint, TLS), every session
authenticates with zenoh's user/password scheme, and :func:`access_control` is the router's
access-control list:

* user ``coordinator`` may do anything under ``tentacle/**``;
* user ``segment`` may publish telemetry and diagnostics, declare its liveliness token,
  subscribe to setpoints and serve (reply to) its config queryable, and nothing else: a
  segment's put on any setpoint key, or its query of any config, never reaches a segment.

The router's own session is not a subject (it sends with no username), but what it sends to
a segment is checked against the segment's egress rules, so those allow exactly setpoint
puts and config queries. Without ``seg_rx_subdecl`` a segment never learns that anyone
subscribes to its telemetry and drops its own puts, silently.

All segments share one user here, so a segment can still publish on another segment's
telemetry key (the coordinator checks the segment id inside each frame against its key).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from pathlib import Path

COORDINATOR_USER = "coordinator"
SEGMENT_USER = "segment"
_SETPOINT = "tentacle/*/segment/*/setpoint"
_CONFIG = "tentacle/*/segment/*/config"
_SEGMENT_OUT = ["tentacle/*/segment/*/telemetry", "tentacle/*/segment/*/diagnostics"]


def _rule(rule_id, flows, messages, key_exprs, permission="allow"):
    return {"id": rule_id, "permission": permission, "flows": flows, "messages": messages, "key_exprs": key_exprs}


def access_control() -> dict:
    """The router's ``access_control`` section (zenoh 1.x ACL), default deny."""
    rules = [
        _rule("coord_all", ["ingress", "egress"],
              ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
               "liveliness_query", "declare_liveliness_subscriber"], ["tentacle/**"]),
        _rule("seg_pub", ["ingress"], ["put", "delete"], _SEGMENT_OUT),
        _rule("seg_sub", ["ingress"], ["declare_subscriber"], [_SETPOINT]),
        _rule("seg_qbl", ["ingress"], ["declare_queryable", "reply"], [_CONFIG]),
        _rule("seg_tok", ["ingress"], ["liveliness_token"], ["tentacle/*/segment/*/alive"]),
        _rule("seg_rx_setpoint", ["egress"], ["put"], [_SETPOINT]),
        _rule("seg_rx_query", ["egress"], ["query"], [_CONFIG]),
        _rule("seg_rx_subdecl", ["egress"], ["declare_subscriber"], _SEGMENT_OUT),
        _rule("seg_coordinator_alive", ["ingress", "egress"], ["declare_liveliness_subscriber", "liveliness_token",
                                                                "liveliness_query"], ["tentacle/*/coordinator/alive"]),
        _rule("seg_no_cmd", ["ingress"], ["put", "delete", "query"], [_SETPOINT, _CONFIG], permission="deny"),
    ]
    segment_rules = [r["id"] for r in rules if r["id"].startswith("seg_")]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "coordinator", "usernames": [COORDINATOR_USER]},
                     {"id": "segment", "usernames": [SEGMENT_USER]}],
        "policies": [{"id": "p_coordinator", "subjects": ["coordinator"], "rules": ["coord_all"]},
                     {"id": "p_segment", "subjects": ["segment"], "rules": segment_rules}],
    }


def write_credentials(directory, hosts=("localhost", "127.0.0.1")) -> dict:
    """Create a CA, a router certificate for ``hosts``, and a users file with random passwords.

    Writes ``ca.pem``, ``router.pem``, ``router.key`` (PKCS#8, mode 600), ``users.txt``
    (``user:password`` lines, mode 600) and one ``<user>.password`` file per user into
    ``directory``; returns their paths. Needs the ``cryptography`` package.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "tentacle deployment CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=365))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=365))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    paths = {"ca": out / "ca.pem", "cert": out / "router.pem", "key": out / "router.key", "users": out / "users.txt"}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _private(paths["key"], key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                              serialization.NoEncryption()))
    lines = []
    for user in (COORDINATOR_USER, SEGMENT_USER):
        password = secrets.token_urlsafe(18)
        paths[user] = out / f"{user}.password"
        _private(paths[user], password.encode())
        lines.append(f"{user}:{password}")
    _private(paths["users"], ("\n".join(lines) + "\n").encode())
    return {k: str(v) for k, v in paths.items()}


def _private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # an existing file keeps its mode through O_CREAT
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def read_password(path) -> str:
    """The password in ``path`` (one line); ``OSError``/``ValueError`` with the path for a bad file."""
    text = Path(path).read_text().strip()
    if not text or "\n" in text or ":" in text:
        raise ValueError(f"{path}: a password file holds one line without ':'")
    return text
