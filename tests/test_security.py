"""Production security over real zenoh sessions: TLS, user/password authentication and the ACL.

One router session (the coordinator: mode ``router``, ``tls/127.0.0.1:PORT``, users file, ACL)
serves the whole module; clients connect to it in-process. Every session is closed (a session
left open with Python callbacks hangs the interpreter at exit).
"""

import os
import stat
import threading
import time

import pytest
import zenoh

import transport
from tests.helpers import free_port, wait_until

TENTACLE = "arm"
#: How long a message that the ACL drops is given to arrive anyway, once the legitimate path works.
NEGATIVE_WINDOW_S = 0.3




def retry_until(action, predicate, timeout=3.0, interval=0.02):
    """Repeat ``action`` until ``predicate`` holds (routes take a moment to establish after open)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        action()
        if wait_until(predicate, interval):
            return True
    return bool(predicate())


class Recorder:
    """Thread-safe list of what a zenoh callback saw."""

    def __init__(self):
        self._lock = threading.Lock()
        self._items = []

    def add(self, item):
        with self._lock:
            self._items.append(item)

    @property
    def items(self):
        with self._lock:
            return list(self._items)

    def __contains__(self, item):
        return item in self.items


@pytest.fixture(scope="module")
def credentials(tmp_path_factory):
    return transport.write_credentials(tmp_path_factory.mktemp("credentials"))


@pytest.fixture(scope="module")
def router(credentials):
    """The coordinator's router session and its TLS endpoint."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = transport.session_config("router", listen=[endpoint], users_file=credentials["users"],
                                    tls_certificate=credentials["cert"], tls_private_key=credentials["key"], acl=True)
    with zenoh.open(conf) as session:
        yield session, endpoint


def client_config(credentials, endpoint, user=transport.SEGMENT_USER, password=None, ca=True):
    """A client of the router as ``user`` (its password from the credentials unless given); ``user=None``: no login."""
    if user is not None and password is None:
        password = transport.read_password(credentials[user])
    return transport.session_config("client", connect=[endpoint], user=user, password=password,
                                    tls_root_ca=credentials["ca"] if ca else None)


# --- 1. authentication and TLS -------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["no credentials", "wrong password", "unknown user", "no CA"])
def test_router_refuses_clients_without_valid_credentials_or_ca(router, credentials, case):
    _, endpoint = router
    conf = {
        "no credentials": lambda: client_config(credentials, endpoint, user=None),
        "wrong password": lambda: client_config(credentials, endpoint, password="not-the-password"),
        "unknown user": lambda: client_config(credentials, endpoint, user="mallory", password="x"),
        "no CA": lambda: client_config(credentials, endpoint, ca=False),
    }[case]()
    with pytest.raises(zenoh.ZError):
        session = zenoh.open(conf)
        session.close()  # only reached if the open wrongly succeeded


@pytest.mark.parametrize("user", [transport.SEGMENT_USER, transport.COORDINATOR_USER])
def test_router_accepts_clients_with_credentials_and_ca(router, credentials, user):
    _, endpoint = router
    with zenoh.open(client_config(credentials, endpoint, user=user)) as session:
        assert str(session.zid())


# --- 2. access control: only the coordinator commands a segment ----------------------------------------------------


def test_only_the_coordinator_puts_setpoints_and_queries_configs(router, credentials):
    coordinator, endpoint = router
    setpoint = transport.segment_key(TENTACLE, 0, "setpoint")
    config = transport.segment_key(TENTACLE, 0, "config")
    telemetry = transport.segment_key(TENTACLE, 1, "telemetry")
    setpoints, queries, telemetry_seen = Recorder(), Recorder(), Recorder()

    def on_config(query):
        payload = query.payload.to_bytes() if query.payload is not None else b""
        queries.add(payload)
        query.reply(config, b"cfg:" + payload)

    def get(session, payload):
        return [r.ok.payload.to_bytes() if r.ok is not None else b"ERR"
                for r in session.get(config, payload=payload, timeout=2.0)]

    tel_sub = coordinator.declare_subscriber(telemetry, lambda s: telemetry_seen.add(s.payload.to_bytes()))
    try:
        with zenoh.open(client_config(credentials, endpoint)) as seg_a, \
                zenoh.open(client_config(credentials, endpoint)) as seg_b, \
                zenoh.open(client_config(credentials, endpoint, user=transport.COORDINATOR_USER)) as coord_client:
            seg_a.declare_queryable(config, on_config)
            seg_a.declare_subscriber(setpoint, lambda s: setpoints.add(s.payload.to_bytes()))

            # The legitimate paths work: the router session's setpoint and config query reach segment A ...
            assert retry_until(lambda: coordinator.put(setpoint, b"from-router"), lambda: b"from-router" in setpoints)
            assert get(coordinator, b"gain=2") == [b"cfg:gain=2"]
            # ... and so do those of a client logged in as the coordinator.
            assert retry_until(lambda: coord_client.put(setpoint, b"from-coordinator"),
                               lambda: b"from-coordinator" in setpoints)
            assert get(coord_client, b"gain=3") == [b"cfg:gain=3"]
            # Segment B is connected and routed (its own telemetry reaches the coordinator) ...
            pub_b = seg_b.declare_publisher(telemetry, congestion_control=zenoh.CongestionControl.BLOCK)
            assert retry_until(lambda: pub_b.put(b"B-telemetry"), lambda: b"B-telemetry" in telemetry_seen)

            # ... but its setpoint never reaches segment A, and its config query gets no reply.
            seg_b.put(setpoint, b"from-segment-B")
            assert get(seg_b, b"gain=666") == []
            time.sleep(NEGATIVE_WINDOW_S)
            assert b"from-segment-B" not in setpoints.items
            assert b"gain=666" not in queries.items
            assert setpoints.items.count(b"from-router") >= 1 and b"from-coordinator" in setpoints.items
            assert set(queries.items) == {b"gain=2", b"gain=3"}
    finally:
        tel_sub.undeclare()


# --- 3. what a segment may still do: telemetry and liveliness -------------------------------------------------------


def test_segment_telemetry_reaches_the_coordinator(router, credentials):
    coordinator, endpoint = router
    got = Recorder()
    sub = coordinator.declare_subscriber(transport.all_segments(TENTACLE, "telemetry"),
                                         lambda s: got.add((str(s.key_expr), s.payload.to_bytes())))
    try:
        with zenoh.open(client_config(credentials, endpoint)) as seg:
            key = transport.segment_key(TENTACLE, 0, "telemetry")
            pub = seg.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            assert retry_until(lambda: pub.put(b"telemetry-0"), lambda: (key, b"telemetry-0") in got)
    finally:
        sub.undeclare()


def test_segment_liveliness_token_is_seen_by_the_coordinator(router, credentials):
    coordinator, endpoint = router
    key = transport.segment_key(TENTACLE, 0, "alive")
    seen = Recorder()
    sub = coordinator.liveliness().declare_subscriber(transport.all_segments(TENTACLE, "alive"),
                                                      lambda s: seen.add((s.kind, str(s.key_expr))), history=True)
    try:
        with zenoh.open(client_config(credentials, endpoint)) as seg:
            seg.liveliness().declare_token(key)
            assert wait_until(lambda: (zenoh.SampleKind.PUT, key) in seen, 3.0), seen.items
        assert wait_until(lambda: (zenoh.SampleKind.DELETE, key) in seen, 3.0), seen.items
    finally:
        sub.undeclare()


def test_segment_sees_the_coordinator_liveliness_token(router, credentials):
    coordinator, endpoint = router
    key = transport.coordinator_key(TENTACLE)
    token = coordinator.liveliness().declare_token(key)
    try:
        seen = Recorder()
        with zenoh.open(client_config(credentials, endpoint)) as seg:
            seg.liveliness().declare_subscriber(key, lambda s: seen.add((s.kind, str(s.key_expr))), history=True)
            assert wait_until(lambda: (zenoh.SampleKind.PUT, key) in seen, 3.0), seen.items
    finally:
        token.undeclare()


# --- 4. credential files --------------------------------------------------------------------------------------------


def test_write_credentials_makes_secret_files_private(credentials):
    assert set(credentials) >= {"ca", "cert", "key", "users", "coordinator", "segment"}
    for name in ("key", "users", "coordinator", "segment"):
        assert stat.S_IMODE(os.stat(credentials[name]).st_mode) == 0o600, name
    users = dict(line.split(":", 1) for line in open(credentials["users"]).read().splitlines())
    assert users == {user: transport.read_password(credentials[user])
                     for user in (transport.COORDINATOR_USER, transport.SEGMENT_USER)}


@pytest.mark.parametrize("text", ["one\ntwo\n", "user:password\n", "", "\n"])
def test_read_password_rejects_bad_files(tmp_path, text):
    path = tmp_path / "bad.password"
    path.write_text(text)
    with pytest.raises(ValueError, match="bad.password"):
        transport.read_password(path)


def test_read_password_strips_the_trailing_newline(tmp_path):
    path = tmp_path / "good.password"
    path.write_text("s3cret-Token_x\n")
    assert transport.read_password(path) == "s3cret-Token_x"
