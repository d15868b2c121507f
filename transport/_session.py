"""Zenoh session configuration (eclipse-zenoh 1.x), in one place.

The values go through ``Config.insert_json5``, which takes JSON5 *text*: a mode of
``peer`` is written ``'"peer"'``. Always close a session (``with zenoh.open(conf)``):
a session left open with Python callbacks hangs the interpreter at exit.
"""

from __future__ import annotations

import ipaddress
import json
import re
import socket
import ssl
from pathlib import Path
from typing import NamedTuple

import zenoh

from ._security import access_control, check_private, read_password, users_in

MODES = ("peer", "client", "router")
#: Reconnection: retry a lost or refused connect endpoint every 100 ms, backing off to 500 ms.
#: (zenoh's default backs off to 4 s, longer than a control watchdog should wait to recover.)
RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}


def session_config(mode: str = "peer", listen=(), connect=(), multicast_scouting: bool = False,
                   lease_ms: int | None = None, *, user: str | None = None, password: str | None = None,
                   users_file=None, tls_root_ca=None, tls_certificate=None, tls_private_key=None,
                   acl: bool = False, wait_for_router: bool = False) -> zenoh.Config:
    """A :class:`zenoh.Config` for ``mode`` with explicit endpoints.

    Multicast scouting is off by default (deterministic tests, no stray peers);
    ``scouting/delay`` is 0 so that a connecting peer opens without a 0.5 s wait; connect
    endpoints are retried (:data:`RETRY`), so a node reconnects by itself when its
    coordinator comes back. ``lease_ms`` shortens the transport lease so a hung peer is
    declared gone sooner.

    Security (production): a router gets ``users_file`` (``user:password`` lines),
    ``tls_certificate``/``tls_private_key`` for its ``tls/...`` listen endpoints and, with
    ``acl``, the access-control list of :func:`transport.access_control` for the users of
    ``users_file`` (each segment user for its own ids alone); a client gets
    ``user``/``password`` and ``tls_root_ca``. ``wait_for_router`` makes a client's open
    wait for its router instead of failing at once.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    if (user is None) != (password is None):
        raise ValueError("give both a user and a password, or neither")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("connect/retry", json.dumps(RETRY))
    if wait_for_router:
        conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    conf.insert_json5("scouting/delay", "0")
    if lease_ms is not None:
        if int(lease_ms) <= 0:
            raise ValueError(f"lease_ms must be > 0, got {lease_ms!r}")
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if users_file is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": str(users_file)}))
    if tls_root_ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_root_ca)))
    if (tls_certificate is None) != (tls_private_key is None):
        raise ValueError("give both a TLS certificate and its private key, or neither")
    if tls_certificate is not None:
        conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(tls_certificate)))
        conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(tls_private_key)))
    if acl:
        users = users_in(users_file) if users_file is not None else ()
        conf.insert_json5("access_control", json.dumps(access_control(users)))
    return conf


#: The link protocols of a zenoh endpoint this build opens (``serial/...`` is not compiled
#: into the Python wheel: a firmware segment on a UART goes through ``tentacle bridge``).
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
#: The protocols whose address is ``host:port``.
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[^\[\]:/#?]+):(\d+)$")


def check_endpoint(endpoint, *, listen: bool = False) -> str:
    """``endpoint`` (``tcp/127.0.0.1:7447``, ``tls/[::1]:7447``, ``unixsock-stream//tmp/z.sock``)
    if zenoh can use it, else a ``ValueError`` naming it and why: zenoh itself retries a
    connect endpoint it cannot parse or reach, silently, for ever.

    A port is 1..65535 (0, "any free port", only on a ``listen`` endpoint); metadata
    (``?...``) and configuration (``#...``) suffixes are left to zenoh.
    """
    text = str(endpoint)
    role = "listen" if listen else "connect"
    proto, sep, rest = text.partition("/")
    if not sep or not rest:
        raise ValueError(f"{role} endpoint {text!r} is not PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447)")
    if proto == "serial":
        raise ValueError(f"{role} endpoint {text!r}: serial links are not compiled into the zenoh wheel; "
                         "put the line behind `tentacle bridge --line PORT=ID`")
    if proto not in PROTOCOLS:
        raise ValueError(f"{role} endpoint {text!r}: unknown protocol {proto!r}; use one of {', '.join(PROTOCOLS)}")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto in _IP_PROTOCOLS:
        match = _HOST_PORT.match(address)
        if match is None:
            raise ValueError(f"{role} endpoint {text!r}: the address must be HOST:PORT")
        port = int(match.group(2))
        if not (0 if listen else 1) <= port <= 65535:
            raise ValueError(f"{role} endpoint {text!r}: port {port} is outside {0 if listen else 1}..65535")
    elif not address.strip("/"):
        raise ValueError(f"{role} endpoint {text!r} names no socket path")
    return text


def check_certificate(path, what: str) -> Path:
    """``path`` as a readable PEM file holding at least one X.509 certificate (``what`` says
    which, for the message): zenoh takes a missing or garbage CA file without a word and
    then fails every TLS connection with "Unable to connect"."""
    from cryptography import x509

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the {what} ({(exc.strerror or str(exc)).lower()})") from None
    try:
        x509.load_pem_x509_certificates(data)
    except ValueError:
        raise ValueError(f"{path}: the {what} is not a PEM certificate (no -----BEGIN CERTIFICATE----- block that "
                         "parses)") from None
    return path


class ZenohOptions(NamedTuple):
    """How a process reaches zenoh: its mode, endpoints and (production) credentials.

    A segment node is a ``peer`` (or, in production, a ``client`` with ``user`` and
    ``password_file`` over ``tls/...`` verified with ``tls_root_ca``); the production
    coordinator is the ``router``, holding ``users_file``, its ``tls_certificate`` and
    ``tls_private_key``, and with ``acl`` the access-control list of :func:`access_control`.
    :meth:`config` builds the session's :class:`zenoh.Config` (:func:`session_config`).
    """

    mode: str = "peer"
    connect: tuple = ()
    listen: tuple = ()
    user: str | None = None
    password_file: str | None = None
    tls_root_ca: str | None = None
    users_file: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None
    acl: bool = False

    def check(self) -> ZenohOptions:
        """Every endpoint and credential file checked (:func:`check_endpoint`,
        :func:`check_certificate`, :func:`transport.read_password`), before a session or
        anything else is opened; returns ``self``. ``ValueError``/``OSError`` name the culprit."""
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        for endpoint in self.connect:
            check_endpoint(endpoint)
        for endpoint in self.listen:
            check_endpoint(endpoint, listen=True)
        if (self.user is None) != (self.password_file is None):
            raise ValueError("give a user and a password file together, or neither")
        if self.password_file is not None:
            read_password(self.password_file)
        if self.tls_root_ca is not None:
            check_certificate(self.tls_root_ca, "TLS CA")
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("give a TLS certificate and its private key together, or neither")
        if self.tls_certificate is not None:
            check_certificate(self.tls_certificate, "TLS certificate")
            check_private(self.tls_private_key, "TLS private key")
        if self.users_file is not None:
            _check_users_file(self.users_file)
            if self.acl:  # a user the ACL does not know is said now, not found silent later
                try:
                    access_control(users_in(self.users_file))
                except ValueError as exc:
                    raise ValueError(f"{self.users_file}: {exc}") from None
        # (QUIC runs over TLS: zenoh gives it the same certificates)
        secure = [e for e in (*self.connect, *self.listen) if str(e).startswith(("tls/", "quic/"))]
        if self.tls_certificate is not None and not any(str(e).startswith(("tls/", "quic/")) for e in self.listen):
            raise ValueError("a TLS certificate and key serve tls/... listen endpoints, and none is given")
        if self.tls_root_ca is not None and not secure:
            raise ValueError("a TLS CA verifies a tls/... endpoint, and none is given")
        return self

    def open(self, **extra) -> zenoh.Session:
        """:func:`open_session` with these options."""
        return open_session(self, **extra)

    def config(self, **extra) -> zenoh.Config:
        """The session's config; ``extra`` goes to :func:`session_config` (``lease_ms``, ...)."""
        password = None if self.password_file is None else read_password(self.password_file)
        return session_config(self.mode, listen=self.listen, connect=self.connect, user=self.user,
                              password=password, tls_root_ca=self.tls_root_ca, users_file=self.users_file,
                              tls_certificate=self.tls_certificate, tls_private_key=self.tls_private_key,
                              acl=self.acl, **extra)


def _check_users_file(path) -> None:
    """A router's ``user:password`` file: private (a password file), one ``user:password`` a line."""
    text = check_private(path, "users file").read_text()
    lines = [line for line in text.splitlines() if line.strip()]
    bad = [n for n, line in enumerate(text.splitlines(), 1) if line.strip() and ":" not in line]
    if not lines or bad:
        raise ValueError(f"{path}: a users file holds user:password lines" + (f" (line {bad[0]} has no ':')" if bad
                                                                                 else " (it is empty)"))


#: zenoh appends where in its Rust source an error was raised; that path means nothing to a user.
_RUST_SOURCE = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text without the Rust source location it ends with."""
    return _RUST_SOURCE.sub("", str(exc)).strip()


def open_session(options: ZenohOptions, **extra) -> zenoh.Session:
    """``zenoh.open`` for ``options`` (checked first, :meth:`ZenohOptions.check`); a session
    that cannot open raises ``zenoh.ZError`` saying what was refused and what to check.

    zenoh says only "Unable to connect to any of [...]" whether nothing listens there, the
    router's certificate is not signed by the CA given, or the router refused the login
    (its reasons go to its log alone). So each connect endpoint is probed here: a TCP
    connection, then for ``tls/...`` a TLS handshake against ``tls_root_ca``; an endpoint
    that passes both refused the login.
    """
    options.check()
    try:
        return zenoh.open(options.config(**extra))
    except zenoh.ZError as exc:
        message = zenoh_message(exc)
        if not message.startswith("Unable to connect") or not options.connect:
            raise zenoh.ZError(message) from None
        why = "; ".join(_probe(endpoint, options) for endpoint in options.connect)
        raise zenoh.ZError(f"cannot connect: {why}") from None


def _probe(endpoint: str, options: ZenohOptions, timeout_s: float = 2.0) -> str:
    """Why a connect to ``endpoint`` failed, in words (see :func:`open_session`)."""
    proto, _, rest = str(endpoint).partition("/")
    match = _HOST_PORT.match(re.split(r"[?#]", rest, maxsplit=1)[0])
    if proto not in ("tcp", "tls") or match is None:
        return f"{endpoint}: zenoh could not connect (check that a router or peer listens there)"
    host, port = match.group(1).strip("[]"), int(match.group(2))
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except OSError as exc:
        return f"{endpoint}: nothing accepts connections there ({exc.strerror or exc}); is the router running?"
    login = (f"the router refused the login of user {options.user!r}: check the user name, and that the password "
             f"file {options.password_file} holds that user's password in the router's users file"
             if options.user is not None else
             "the router closed the connection while opening the session: it may require a login (a user and "
             "a password file)")
    with sock:
        if proto != "tls":
            return f"{endpoint}: {login}"
        context = ssl.create_default_context(cafile=options.tls_root_ca)
        try:
            ipaddress.ip_address(host)
            context.check_hostname = False  # an IP: the certificate names it as a SAN, checked below
        except ValueError:
            pass
        try:
            with context.wrap_socket(sock, server_hostname=host) as tls:
                names = tls.getpeercert().get("subjectAltName", ())
        except ssl.SSLCertVerificationError as exc:
            ca = f"the CA {options.tls_root_ca}" if options.tls_root_ca else "any of the system's CAs (no CA given)"
            return (f"{endpoint}: the router's TLS certificate was refused ({exc.verify_message}): it is not "
                    f"signed by {ca}")
        except (ssl.SSLError, OSError) as exc:
            return f"{endpoint}: the TLS handshake failed ({exc})"
    if not context.check_hostname and ("IP Address", host) not in names:
        return f"{endpoint}: the router's TLS certificate does not name {host} (`tentacle keys --host {host}` makes one)"
    return f"{endpoint}: {login}"

