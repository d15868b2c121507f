"""Zenoh session configuration (eclipse-zenoh 1.x), in one place.

The values go through ``Config.insert_json5``, which takes JSON5 *text*: a mode of
``peer`` is written ``'"peer"'``. Always close a session (``with zenoh.open(conf)``):
a session left open with Python callbacks hangs the interpreter at exit.
"""

from __future__ import annotations

import json
from typing import NamedTuple

import zenoh

from ._security import access_control, read_password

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
    ``acl``, the access-control list of :func:`transport.access_control`; a client gets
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
        conf.insert_json5("access_control", json.dumps(access_control()))
    return conf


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

    def config(self, **extra) -> zenoh.Config:
        """The session's config; ``extra`` goes to :func:`session_config` (``lease_ms``, ...)."""
        password = None if self.password_file is None else read_password(self.password_file)
        return session_config(self.mode, listen=self.listen, connect=self.connect, user=self.user,
                              password=password, tls_root_ca=self.tls_root_ca, users_file=self.users_file,
                              tls_certificate=self.tls_certificate, tls_private_key=self.tls_private_key,
                              acl=self.acl, **extra)
