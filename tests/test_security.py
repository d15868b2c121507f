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
#: The users of segments 0 and 1 (a user per segment: `tentacle keys --segments 2`).
SEGMENT, OTHER = transport.segment_user([0]), transport.segment_user([1])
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
    return transport.write_credentials(tmp_path_factory.mktemp("credentials"), segments=2)


@pytest.fixture(scope="module")
def router(credentials):
    """The coordinator's router session and its TLS endpoint."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = transport.session_config("router", listen=[endpoint], users_file=credentials["users"],
                                    tls_certificate=credentials["cert"], tls_private_key=credentials["key"], acl=True)
    with zenoh.open(conf) as session:
        yield session, endpoint


def client_config(credentials, endpoint, user=SEGMENT, password=None, ca=True):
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


@pytest.mark.parametrize("user", [SEGMENT, OTHER, transport.COORDINATOR_USER])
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
                zenoh.open(client_config(credentials, endpoint, user=OTHER)) as seg_b, \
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
    assert set(credentials) == {"ca", "ca_key", "cert", "key", "users", "coordinator", SEGMENT, OTHER}
    for name in ("ca_key", "key", "users", "coordinator", SEGMENT, OTHER):
        assert stat.S_IMODE(os.stat(credentials[name]).st_mode) == 0o600, name
    for name in ("ca", "cert"):  # certificates are public
        assert stat.S_IMODE(os.stat(credentials[name]).st_mode) == 0o644, name
    users = dict(line.split(":", 1) for line in open(credentials["users"]).read().splitlines())
    assert users == {user: transport.read_password(credentials[user])
                     for user in (transport.COORDINATOR_USER, SEGMENT, OTHER)}


@pytest.mark.parametrize("text", ["one\ntwo\n", "user:password\n", "", "\n"])
def test_read_password_rejects_bad_files(tmp_path, text):
    path = tmp_path / "bad.password"
    path.write_text(text)
    with pytest.raises(ValueError, match="bad.password"):
        transport.read_password(path)


def test_read_password_strips_the_trailing_newline(tmp_path):
    path = tmp_path / "good.password"
    path.write_text("s3cret-Token_x\n")
    os.chmod(path, 0o600)
    assert transport.read_password(path) == "s3cret-Token_x"


def test_a_password_or_users_file_every_user_may_read_is_refused(tmp_path, credentials):
    path = tmp_path / "open.password"
    path.write_text("s3cret\n")
    os.chmod(path, 0o644)
    with pytest.raises(ValueError, match=r"open.password: the password file is readable by every user \(mode 644\); "
                                         r"`chmod 600"):
        transport.read_password(path)
    users = tmp_path / "users.txt"
    users.write_text(open(credentials["users"]).read())
    os.chmod(users, 0o604)
    options = transport.ZenohOptions("router", listen=("tcp/127.0.0.1:0",), users_file=str(users))
    with pytest.raises(ValueError, match="users.txt: the users file is readable by every user"):
        options.check()


# --- 5. tentacle keys: never over a deployed set by accident, all or nothing ---------------------------------------


def contents(directory):
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def test_keys_refuse_an_existing_set_and_replace_it_only_when_asked(cli, tmp_path):
    first = tmp_path / "creds"
    assert cli("keys", "--out", str(first)).returncode == 0
    old = contents(first)
    # a user per segment of the description (the shipped tentacle8) besides the coordinator's
    assert set(old) == {*transport.CREDENTIAL_FILES.values(), *(f"segment-{i}.password" for i in range(8))}
    again = cli("keys", "--out", str(first))
    assert again.returncode == 2 and "holds a credential set already" in again.stderr and "--force" in again.stderr
    assert contents(first) == old
    forced = cli("keys", "--out", str(first), "--force")
    assert forced.returncode == 0
    new = contents(first)
    assert all(new[name] != old[name] for name in old), "--force makes a whole new set"


def test_keys_rotate_the_router_certificate_or_the_passwords_under_the_same_ca(cli, tmp_path):
    from cryptography import x509

    directory = tmp_path / "creds"
    assert cli("keys", "--out", str(directory)).returncode == 0
    old = contents(directory)
    assert cli("keys", "--out", str(directory), "--rotate", "router", "--host", "10.0.0.7").returncode == 0
    new = contents(directory)
    changed = {name for name in old if new[name] != old[name]}
    assert changed == {"router.pem", "router.key"}
    ca = x509.load_pem_x509_certificate(new["ca.pem"])
    cert = x509.load_pem_x509_certificate(new["router.pem"])
    cert.verify_directly_issued_by(ca)  # the segments' CA still signs the router
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["10.0.0.7"]
    assert cli("keys", "--out", str(directory), "--rotate", "passwords").returncode == 0
    rotated = contents(directory)
    assert {name for name in new if rotated[name] != new[name]} == \
        {"users.txt", "coordinator.password", *(f"segment-{i}.password" for i in range(8))}
    users = dict(line.split(":", 1) for line in rotated["users.txt"].decode().splitlines())
    assert users["segment-3"] == rotated["segment-3.password"].decode()
    # a set without the CA's key (made before it was kept) cannot be rotated: said, nothing changed
    (directory / "ca.key").unlink()
    refused = cli("keys", "--out", str(directory), "--rotate", "router")
    assert refused.returncode == 2 and "no ca.key to rotate under" in refused.stderr
    assert contents(directory) == {k: v for k, v in rotated.items() if k != "ca.key"}


def test_keys_write_the_set_all_or_nothing(tmp_path):
    directory = tmp_path / "creds"
    transport.write_credentials(directory)
    old = contents(directory)
    # users.txt replaced by a directory: the CA and the router's files take their places, then
    # users.txt cannot, and those already replaced get their old contents back
    (directory / "users.txt").unlink()
    (directory / "users.txt").mkdir()
    with pytest.raises(IsADirectoryError):
        transport.write_credentials(directory, force=True)
    assert {name: data for name, data in contents(directory).items() if name != "users.txt"} == \
        {name: data for name, data in old.items() if name != "users.txt"}
    assert sorted(p.name for p in directory.iterdir()) == sorted(old)  # no staged or backup file left


# --- 6. why a session cannot open, in words --------------------------------------------------------------------------


@pytest.mark.parametrize("case, said", [
    ("wrong password", f"the router refused the login of user '{SEGMENT}'"),
    ("another CA", "the router's TLS certificate was refused"),
    ("nothing there", "nothing accepts connections there"),
])
def test_a_refused_connection_says_which_credential_or_what_to_check(router, credentials, tmp_path, case, said):
    _, endpoint = router
    password = tmp_path / "segment.password"
    password.write_text("not-the-password" if case == "wrong password" else
                        transport.read_password(credentials[SEGMENT]))
    os.chmod(password, 0o600)
    ca = credentials["ca"]
    if case == "another CA":
        ca = transport.write_credentials(tmp_path / "other")["ca"]
    if case == "nothing there":
        endpoint = f"tls/127.0.0.1:{free_port()}"
    options = transport.ZenohOptions("client", connect=(endpoint,), user=SEGMENT, password_file=str(password),
                                     tls_root_ca=ca)
    with pytest.raises(zenoh.ZError) as caught:
        options.open().close()
    message = str(caught.value)
    assert said in message and endpoint in message and ".rs" not in message, message


def test_a_garbage_or_missing_ca_is_named_before_any_session(tmp_path):
    garbage = tmp_path / "ca.pem"
    garbage.write_text("hello\n")
    for ca, said in ((garbage, "the TLS CA is not a PEM certificate"), (tmp_path / "missing.pem", "cannot read the TLS CA")):
        with pytest.raises(ValueError, match=said):
            transport.ZenohOptions("client", connect=("tls/127.0.0.1:7447",), tls_root_ca=str(ca)).check()


# --- 7. behind the ACL a segment's role reaches the coordinator; without it, its diagnostics name the mode -------


def test_behind_the_acl_a_coordinator_of_the_other_mode_names_the_segments_role_or_its_diagnostics(router, credentials):
    """The production ACL lets a segment declare its role token beside its alive token, so the
    coordinator names a mode mismatch at discovery. A segment whose role it has not seen (a
    firmware segment behind a bridge declares none: here the role is forgotten) is named from
    its diagnostics instead, which count our setpoints refused for their mode."""
    from tentacle import plan_path, read_tentacle, resize
    from tentacle.deploy import Coordinator, DeployError, SegmentNode, hosted_params

    coordinator_session, endpoint = router
    tentacle = resize(read_tentacle(None), 1, 0)
    plants, ctrl = hosted_params(tentacle, [0])
    node = SegmentNode(TENTACLE, [0], plants, ctrl, mode="u_c")
    plan, _, _ = plan_path(tentacle, "knob", 8.0, 0)
    coordinator = Coordinator(tentacle, plan, name=TENTACLE, mode="x_d")
    stop = threading.Event()
    with zenoh.open(client_config(credentials, endpoint)) as session:
        thread = threading.Thread(target=node.run, args=(session, stop))
        thread.start()
        coordinator.start(coordinator_session)
        try:
            with pytest.raises(DeployError, match="segment 0 runs u_c setpoints and this coordinator sends x_d"):
                coordinator.wait_for_segments(1, 30.0)
            assert coordinator.links[0].role == ("u_c", transport.VERSION)
            coordinator.links[0].role = None
            assert coordinator.wait_for_segments(1, 30.0)
            with pytest.raises(DeployError, match="segment 0 rejects every setpoint for its mode .it runs u_c"):
                coordinator.run(threading.Event(), 6.0)
        finally:
            coordinator.close()
            stop.set()
            thread.join(10)
