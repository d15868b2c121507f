"""Production security: who may command a segment, and the credentials that prove it.

The embedded default is a peer session on loopback with no credentials. In production the
coordinator is the zenoh router (on a configurable endpoint, TLS), every session
authenticates with zenoh's user/password scheme, and :func:`access_control` is the router's
access-control list, made from the user names of its users file:

* user ``coordinator`` may do anything under ``tentacle/**``;
* a segment user, ``segment-<ids>`` (:func:`segment_user`: one per segment, or one per node
  process naming the ids it hosts), may for its own ids alone publish telemetry and
  diagnostics, declare the alive and role tokens, subscribe to setpoints and serve (reply to)
  the config queryable; and watch (never declare) the coordinator's liveliness token. A
  segment's put on any setpoint key, or its query of any config, never reaches a segment.

The router's own session is not a subject (it sends with no username), but what it sends to
a segment is checked against the segment's egress rules, so those allow exactly its own
setpoint puts and config queries and the coordinator's token. Declarations of subscribers to
telemetry and diagnostics go to every segment (``seg_rx_subdecl``, key ``*``: zenoh's ACL
allows a key only when the rule's key includes it, and the coordinator subscribes to
``segment/*/telemetry``): without them a segment never learns that anyone subscribes to its
telemetry and drops its own puts, silently.

A node checks that its user covers its ids before it opens a session
(:func:`check_segment_user`): with another user it would run while the router drops its frames.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import secrets
import stat
from pathlib import Path

from ._keys import _check_segment

COORDINATOR_USER = "coordinator"
#: A segment user's name is this prefix and the ids it may act for (:func:`segment_user`).
SEGMENT_USER_PREFIX = "segment-"
#: Segments :func:`write_credentials` makes a user each for when told neither ``segments`` nor
#: ``nodes`` (the shipped description's count; ``tentacle keys`` passes the description's own).
DEFAULT_SEGMENTS = 8
_ALL_SETPOINT = "tentacle/*/segment/*/setpoint"
_ALL_CONFIG = "tentacle/*/segment/*/config"
_ALL_OUT = ["tentacle/*/segment/*/telemetry", "tentacle/*/segment/*/diagnostics"]
_COORDINATOR_ALIVE = "tentacle/*/coordinator/alive"
_USER_IDS = re.compile(r"^\d{1,5}(-\d{1,5})?(_\d{1,5}(-\d{1,5})?)*$")


def segment_user(ids) -> str:
    """The user of a node hosting segments ``ids`` (0..65535): ``segment-3`` for one,
    ``segment-0-3`` for 0 to 3, ``segment-0-3_7`` for 0 to 3 and 7 (sorted, runs merged).

    >>> segment_user([7, 0, 1, 2, 3])
    'segment-0-3_7'
    """
    ids = sorted({_check_segment(i) for i in ids})
    if not ids:
        raise ValueError("a segment user acts for at least one segment id")
    parts, first = [], ids[0]
    for prev, cur in zip(ids, [*ids[1:], None]):
        if cur != prev + 1:
            parts.append(str(first) if first == prev else f"{first}-{prev}")
            first = cur
    return SEGMENT_USER_PREFIX + "_".join(parts)


def user_segments(user) -> tuple | None:
    """The segment ids ``user`` may act for, ascending (:func:`segment_user` read back), or
    ``None`` for a name that is not a segment user's (``coordinator``; ``segment-3-1``, which
    :func:`segment_user` never writes)."""
    text = str(user)
    rest = text[len(SEGMENT_USER_PREFIX):]
    if not text.startswith(SEGMENT_USER_PREFIX) or not _USER_IDS.match(rest):
        return None
    ids = []
    for part in rest.split("_"):
        low, _, high = part.partition("-")
        if int(high or low) < int(low) or int(high or low) > 0xFFFF:
            return None
        ids.extend(range(int(low), int(high or low) + 1))
    return tuple(ids) if segment_user(ids) == text else None


def check_segment_user(user, ids) -> tuple:
    """The ids ``user`` may act for, if they cover ``ids`` (the segments a node hosts); else a
    ``ValueError`` saying which are left out and whom to log in as. (A node whose user does not
    cover its ids would run while the router's access-control list drops its frames, silently.)"""
    ids = sorted(int(i) for i in ids)
    covered = user_segments(user)
    want = segment_user(ids)
    if covered is None:
        raise ValueError(f"user {user!r} is not a segment user: a node hosting segments {_runs(ids)} logs in as "
                         f"{want!r} (`tentacle keys` makes segment-<ids> users: one per segment, or per --node)")
    missing = sorted(set(ids) - set(covered))
    if missing:
        raise ValueError(f"user {user!r} may act only for segment{'s' if len(covered) > 1 else ''} {_runs(covered)}, "
                         f"not for {_runs(missing)}: the router would drop every frame of "
                         f"{'those' if len(missing) > 1 else 'that'} segment{'s' if len(missing) > 1 else ''}; "
                         f"host only {_runs(covered)} or log in as {want!r}")
    return covered


def _runs(ids) -> str:
    return segment_user(ids)[len(SEGMENT_USER_PREFIX):].replace("_", ",")


def _rule(rule_id, flows, messages, key_exprs, permission="allow"):
    return {"id": rule_id, "permission": permission, "flows": flows, "messages": messages, "key_exprs": key_exprs}


def _segment_rules(user: str, ids) -> list:
    """What segment user ``user`` may do, for its own ``ids`` alone."""
    keys = lambda channel: [f"tentacle/*/segment/{i}/{channel}" for i in ids]  # noqa: E731
    return [
        _rule(f"seg_pub@{user}", ["ingress"], ["put", "delete"], keys("telemetry") + keys("diagnostics")),
        _rule(f"seg_sub@{user}", ["ingress"], ["declare_subscriber"], keys("setpoint")),
        _rule(f"seg_qbl@{user}", ["ingress"], ["declare_queryable", "reply"], keys("config")),
        _rule(f"seg_tok@{user}", ["ingress"], ["liveliness_token"], keys("alive") + keys("role/**")),
        _rule(f"seg_rx_setpoint@{user}", ["egress"], ["put"], keys("setpoint")),
        _rule(f"seg_rx_query@{user}", ["egress"], ["query"], keys("config")),
    ]


def access_control(users=(COORDINATOR_USER,)) -> dict:
    """The router's ``access_control`` section (zenoh 1.x ACL) for ``users`` (the names of its
    users file), default deny: ``coordinator`` may do anything under ``tentacle/**``, each
    segment user (:func:`segment_user`) what a segment does, for its own ids alone.
    ``ValueError`` for a user that is neither (the ACL would let it do nothing)."""
    users = list(dict.fromkeys(str(u) for u in users))
    segment_users = {}
    for user in users:
        if user == COORDINATOR_USER:
            continue
        ids = user_segments(user)
        if ids is None:
            raise ValueError(f"user {user!r} is neither {COORDINATOR_USER!r} nor a segment user (segment-<ids>, e.g. "
                             "segment-3 or segment-0-3): the access-control list would let it do nothing; make the "
                             "users again (`tentacle keys --rotate passwords --segments N`)")
        segment_users[user] = ids
    shared = [
        _rule("seg_watch_coordinator", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"],
              [_COORDINATOR_ALIVE]),
        _rule("seg_rx_coordinator", ["egress"], ["liveliness_token"], [_COORDINATOR_ALIVE]),
        _rule("seg_rx_subdecl", ["egress"], ["declare_subscriber"], _ALL_OUT),
        _rule("seg_no_cmd", ["ingress"], ["put", "delete", "query"], [_ALL_SETPOINT, _ALL_CONFIG], permission="deny"),
        _rule("seg_no_coordinator", ["ingress"], ["liveliness_token"], [_COORDINATOR_ALIVE], permission="deny"),
    ]
    own = {user: _segment_rules(user, ids) for user, ids in segment_users.items()}
    rules = [_rule("coord_all", ["ingress", "egress"],
                   ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                    "liveliness_query", "declare_liveliness_subscriber"], ["tentacle/**"]),
             *(rule for user_rules in own.values() for rule in user_rules), *shared]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": COORDINATOR_USER, "usernames": [COORDINATOR_USER]},
                     *({"id": user, "usernames": [user]} for user in own)],
        "policies": [{"id": "p_coordinator", "subjects": [COORDINATOR_USER], "rules": ["coord_all"]},
                     *({"id": f"p_{user}", "subjects": [user], "rules": [r["id"] for r in own[user] + shared]}
                       for user in own)],
    }


def users_in(path) -> list:
    """The user names of a router's users file (``user:password`` lines), in order."""
    return [line.split(":", 1)[0].strip() for line in Path(path).read_text().splitlines() if line.strip()]


#: The files of a credential set (:func:`write_credentials`) by the key its result names them with,
#: besides one ``<user>.password`` per segment user.
CREDENTIAL_FILES = {"ca": "ca.pem", "ca_key": "ca.key", "cert": "router.pem", "key": "router.key",
                    "users": "users.txt", COORDINATOR_USER: f"{COORDINATOR_USER}.password"}
#: What :func:`write_credentials` can renew under the CA already there.
ROTATIONS = ("router", "passwords")
#: The files that hold a secret: created mode 600, refused when every user may read them
#: (and every segment user's password file).
_PRIVATE = ("ca_key", "key", "users", COORDINATOR_USER)
#: How long the certificates are valid [days].
VALID_DAYS = 365


def write_credentials(directory, hosts=("localhost", "127.0.0.1"), *, segments: int | None = None, nodes=None,
                      force: bool = False, rotate=()) -> dict:
    """Create a CA, a router certificate for ``hosts``, and users with random passwords.

    Writes :data:`CREDENTIAL_FILES` into ``directory``: ``ca.pem`` and its key ``ca.key``,
    ``router.pem``, ``router.key`` (PKCS#8), ``users.txt`` (``user:password`` lines) and one
    ``<user>.password`` file per user; the keys, the users file and the passwords mode 600.
    The users are ``coordinator`` and one segment user (:func:`segment_user`) per segment
    ``0..segments-1`` (default :data:`DEFAULT_SEGMENTS`), or per node: ``nodes``, a list of
    the id lists that node processes host (``[[0, 1, 2, 3], [4, 5, 6, 7]]``: users
    ``segment-0-3`` and ``segment-4-7``), no id in two. Returns the paths by name (``ca``,
    ``ca_key``, ``cert``, ``key``, ``users`` and each user).

    A directory that holds a set already is refused: a new CA and new passwords lock out every
    segment deployed with the old ones. ``force=True`` replaces the whole set (a new CA);
    ``rotate`` renews parts of it under the CA that is there (its ``ca.key`` is needed):
    ``"router"`` a new router key and certificate (the segments keep trusting it),
    ``"passwords"`` new passwords (to be given to the segments again) for the users of the
    users file there, or for those ``segments`` or ``nodes`` name. The set is written all or
    nothing: every file is made beside its target first, then they replace the targets; a
    failure on the way puts back what was there. Password files of segment users the new set
    no longer has are removed after.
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
    users = _segment_users(segments, nodes)
    if rotate and users is not None and "passwords" not in rotate:
        raise ValueError("segments or nodes name the users of new passwords: rotate 'passwords' too")
    paths = {name: out / file for name, file in CREDENTIAL_FILES.items()}
    present = sorted({*(p.name for p in paths.values() if p.exists()), *_segment_password_files(out)})
    if rotate:
        if "passwords" in rotate and users is None:
            users = _users_there(paths["users"])
        files = _rotated(paths, rotate, hosts, users)
    elif present and not force:
        raise ValueError(f"{out}: holds a credential set already ({', '.join(present)}); a new CA and new passwords "
                         "would lock out every segment deployed with it. Replace the whole set on purpose "
                         "(`tentacle keys --force`), or renew part of it under the same CA (`tentacle keys --rotate "
                         "router` or `--rotate passwords`)")
    else:
        users = users if users is not None else [segment_user([i]) for i in range(DEFAULT_SEGMENTS)]
        ca_key, ca = _new_ca()
        files = {"ca": _pem(ca), "ca_key": _pem_key(ca_key), **_router(ca_key, ca, hosts), **_passwords(users)}
    if users is None:  # (the router alone renewed: the users are those there, as they are)
        users = [u for u in (users_in(paths["users"]) if paths["users"].is_file() else ()) if u != COORDINATOR_USER]
    paths.update({user: out / f"{user}.password" for user in users})
    out.mkdir(parents=True, exist_ok=True)
    private = {*_PRIVATE, *users}
    _replace_all({paths[name]: (data, 0o600 if name in private else 0o644) for name, data in files.items()})
    if "users" in files:
        for stale in set(_segment_password_files(out)) - {f"{user}.password" for user in users}:
            (out / stale).unlink(missing_ok=True)
    return {k: str(v) for k, v in paths.items()}


def _segment_users(segments, nodes) -> list | None:
    """The segment users that ``segments`` or ``nodes`` name (:func:`write_credentials`); ``None``: neither."""
    if segments is not None and nodes is not None:
        raise ValueError("give a segment count or the nodes' ids, not both")
    if segments is not None:
        if isinstance(segments, bool) or int(segments) != segments or not 1 <= int(segments) <= 0x10000:
            raise ValueError(f"segments must be an integer in 1..65536, got {segments!r}")
        return [segment_user([i]) for i in range(int(segments))]
    if nodes is None:
        return None
    owner, users = {}, []
    for ids in nodes:
        user = segment_user(ids)
        for i in user_segments(user):
            if i in owner:
                raise ValueError(f"segment {i} is in two nodes' ids ({owner[i]} and {user}): one user acts for a "
                                 "segment")
            owner[i] = user
        users.append(user)
    if not users:
        raise ValueError("nodes name no node")
    return users


def _segment_password_files(directory: Path) -> list:
    """The segment users' password files in ``directory`` (and ``segment.password``, the one
    user all segments shared before there was a user per segment)."""
    if not directory.is_dir():
        return []
    return sorted(p.name for p in directory.glob("segment*.password")
                  if p.stem == "segment" or user_segments(p.stem) is not None)


def _users_there(path: Path) -> list:
    """The segment users of the users file at ``path``, to renew their passwords."""
    try:
        names = users_in(path)
    except FileNotFoundError:
        raise ValueError(f"{path}: no users file to renew the passwords of; name the users (`--segments N` or "
                         "`--node IDS`)") from None
    access_control(names)  # (a user the ACL does not know, as the shared `segment` of old sets, is said here)
    return [name for name in names if name != COORDINATOR_USER]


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


def _passwords(users) -> dict:
    """New random passwords for the coordinator and ``users``: ``{"users": the router's file,
    <user>: that user's password file}``."""
    files, lines = {}, []
    for user in (COORDINATOR_USER, *users):
        password = secrets.token_urlsafe(18)
        files[user] = password.encode()
        lines.append(f"{user}:{password}")
    files["users"] = ("\n".join(lines) + "\n").encode()
    return files


def _rotated(paths: dict, rotate, hosts, users) -> dict:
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
        files.update(_passwords(users))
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
