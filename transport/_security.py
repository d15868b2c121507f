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
import stat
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


#: The files of a credential set (:func:`write_credentials`), by the key its result names them with.
CREDENTIAL_FILES = {"ca": "ca.pem", "ca_key": "ca.key", "cert": "router.pem", "key": "router.key",
                    "users": "users.txt", COORDINATOR_USER: f"{COORDINATOR_USER}.password",
                    SEGMENT_USER: f"{SEGMENT_USER}.password"}
#: What :func:`write_credentials` can renew under the CA already there.
ROTATIONS = ("router", "passwords")
#: The files that hold a secret: created mode 600, refused when every user may read them.
_PRIVATE = ("ca_key", "key", "users", COORDINATOR_USER, SEGMENT_USER)
#: How long the certificates are valid [days].
VALID_DAYS = 365


def write_credentials(directory, hosts=("localhost", "127.0.0.1"), *, force: bool = False, rotate=()) -> dict:
    """Create a CA, a router certificate for ``hosts``, and a users file with random passwords.

    Writes :data:`CREDENTIAL_FILES` into ``directory``: ``ca.pem`` and its key ``ca.key``,
    ``router.pem``, ``router.key`` (PKCS#8), ``users.txt`` (``user:password`` lines) and one
    ``<user>.password`` file per user; the keys, the users file and the passwords mode 600.
    Returns their paths by name (``ca``, ``ca_key``, ``cert``, ``key``, ``users`` and the users).

    A directory that holds a set already is refused: a new CA and new passwords lock out every
    segment deployed with the old ones. ``force=True`` replaces the whole set (a new CA);
    ``rotate`` renews parts of it under the CA that is there (its ``ca.key`` is needed):
    ``"router"`` a new router key and certificate (the segments keep trusting it),
    ``"passwords"`` new passwords (to be given to the segments again). The set is written all
    or nothing: every file is made beside its target first, then they replace the targets; a
    failure on the way puts back what was there.
    """
    out = Path(directory)
    rotate = tuple(dict.fromkeys(rotate))
    unknown = [r for r in rotate if r not in ROTATIONS]
    if unknown:
        raise ValueError(f"cannot rotate {unknown[0]!r}: choose from {', '.join(ROTATIONS)}")
    if rotate and force:
        raise ValueError("rotate keeps the CA and force replaces it: ask for one of them")
    if not hosts:
        raise ValueError("the router certificate needs at least one host name or IP")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a directory")
    paths = {name: out / file for name, file in CREDENTIAL_FILES.items()}
    present = [paths[name].name for name in CREDENTIAL_FILES if paths[name].exists()]
    if rotate:
        files = _rotated(paths, rotate, hosts)
    elif present and not force:
        raise ValueError(f"{out}: holds a credential set already ({', '.join(present)}); a new CA and new passwords "
                         "would lock out every segment deployed with it. Replace the whole set on purpose "
                         "(`tentacle keys --force`), or renew part of it under the same CA (`tentacle keys --rotate "
                         "router` or `--rotate passwords`)")
    else:
        ca_key, ca = _new_ca()
        files = {"ca": _pem(ca), "ca_key": _pem_key(ca_key), **_router(ca_key, ca, hosts), **_passwords()}
    out.mkdir(parents=True, exist_ok=True)
    _replace_all({paths[name]: (data, 0o600 if name in _PRIVATE else 0o644) for name, data in files.items()})
    return {k: str(v) for k, v in paths.items()}


def _new_ca():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "tentacle deployment CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    return ca_key, ca


def _router(ca_key, ca, hosts) -> dict:
    """A router key and its certificate for ``hosts``, signed by the CA: ``{"cert", "key"}`` bytes."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return {"cert": _pem(cert), "key": _pem_key(key)}


def _passwords() -> dict:
    """New random passwords: ``{"users": the router's file, <user>: that user's password file}``."""
    files, lines = {}, []
    for user in (COORDINATOR_USER, SEGMENT_USER):
        password = secrets.token_urlsafe(18)
        files[user] = password.encode()
        lines.append(f"{user}:{password}")
    files["users"] = ("\n".join(lines) + "\n").encode()
    return files


def _rotated(paths: dict, rotate, hosts) -> dict:
    """The files that renewing ``rotate`` under the CA in ``paths`` replaces."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    missing = [paths[name].name for name in ("ca", "ca_key") if not paths[name].exists()]
    if missing:
        raise ValueError(f"{paths['ca'].parent}: no {' or '.join(missing)} to rotate under (a set made before "
                         "tentacle kept the CA's key has none: make a new set with --force)")
    ca = x509.load_pem_x509_certificate(paths["ca"].read_bytes())
    ca_key = serialization.load_pem_private_key(check_private(paths["ca_key"], "CA key").read_bytes(), None)
    if ca_key.public_key() != ca.public_key():
        raise ValueError(f"{paths['ca_key']} is not the key of {paths['ca']}")
    files = {}
    if "router" in rotate:
        files.update(_router(ca_key, ca, hosts))
    if "passwords" in rotate:
        files.update(_passwords())
    return files


def _pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _replace_all(files: dict) -> None:
    """Write ``{path: (bytes, mode)}`` all or nothing: each to a new file beside its target
    (synced), then over the targets; if any step fails, the targets replaced so far get their
    old contents back (kept as hard links) and the new ones are removed."""
    token = secrets.token_hex(4)
    staged, backups, done = {}, {}, []
    try:
        for path, (data, mode) in files.items():
            tmp = path.with_name(f".{path.name}.{token}.new")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
            staged[path] = tmp
            with os.fdopen(fd, "wb") as f:
                os.fchmod(f.fileno(), mode)  # whatever the umask
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for path in staged:
            if path.is_file():  # (something else in the way fails its replace, below, and is left)
                backup = path.with_name(f".{path.name}.{token}.old")
                os.link(path, backup)
                backups[path] = backup
        for path, tmp in staged.items():
            os.replace(tmp, path)
            done.append(path)
    except BaseException:
        for path in done:
            if path in backups:
                os.replace(backups.pop(path), path)
            else:
                path.unlink(missing_ok=True)
        raise
    finally:
        for leftover in (*staged.values(), *backups.values()):
            leftover.unlink(missing_ok=True)
    _sync_dir(next(iter(files)).parent)


def _sync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_private(path, what: str = "secret file") -> Path:
    """``path``, a file holding a secret (``what`` says which), if every user may not read it;
    ``ValueError`` naming it otherwise (``OSError`` with the path if it cannot be read)."""
    path = Path(path)
    mode = path.stat().st_mode
    if mode & 0o004:
        raise ValueError(f"{path}: the {what} is readable by every user (mode {stat.S_IMODE(mode):o}); "
                         f"`chmod 600 {path}` and give its secret to those who need it")
    return path


def read_password(path) -> str:
    """The password in ``path`` (one line, the file not readable by every user);
    ``OSError``/``ValueError`` with the path for a bad file."""
    text = check_private(path, "password file").read_text().strip()
    if not text or "\n" in text or ":" in text:
        raise ValueError(f"{path}: a password file holds one line without ':'")
    return text
