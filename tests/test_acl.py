"""Least privilege over real zenoh sessions: a segment user acts for its own segments alone.

One router (``tls/127.0.0.1:PORT``, users file, the access-control list made from it) with users
``coordinator``, ``segment-0`` and ``segment-1``. A rogue session logs in with segment 0's
credentials and tries what a compromised segment would: read segment 1's setpoints, publish its
telemetry and diagnostics, declare its tokens or the coordinator's, serve or write its config.
Each attack is paired with a positive control in the same setup (the legitimate path works),
so that the silence after it proves something. Every session is closed. The credentials (users
for segments 0 and 1) and the router are test_security's fixtures, made again for this module.
"""
# ruff: noqa: F811 (the fixtures imported above are the tests' arguments)

import os
import stat
import time

import numpy as np
import pytest
import zenoh

import transport
from tests.helpers import wait_until
from tests.test_security import NEGATIVE_WINDOW_S, Recorder, credentials, retry_until, router  # noqa: F401

TENTACLE = "arm"
ROGUE = transport.segment_user([0])
VICTIM = transport.segment_user([1])


@pytest.fixture(scope="module")
def coordinator(router):
    """A real coordinator of a two-segment tentacle on the router session (not driving: its
    receive path takes telemetry, diagnostics and liveliness as it would while waiting)."""
    from tentacle import plan_path, read_tentacle, resize
    from tentacle.deploy import Coordinator

    tentacle = resize(read_tentacle(None), 2, 0)
    plan, _, _ = plan_path(tentacle, "knob", 8.0, 0)
    coord = Coordinator(tentacle, plan, name=TENTACLE)
    coord.start(router[0])
    try:
        yield coord
    finally:
        coord.close()


def login(credentials, endpoint, user):
    options = transport.ZenohOptions("client", connect=(endpoint,), user=user, password_file=credentials[user],
                                     tls_root_ca=credentials["ca"])
    return options.open()


def key(sid, channel, tentacle=TENTACLE):
    return transport.segment_key(tentacle, sid, channel)


def telemetry(sid, seq):
    return transport.encode_telemetry(sid, seq, time.monotonic_ns(), 100 * seq, 0, 0, 0,
                                      np.zeros(10, transport.TELEMETRY_DTYPE))


def diagnostics(sid):
    return transport.encode_diagnostics(sid, 0, time.monotonic_ns(), transport.Diagnostics(
        5, 0, 0, 0, 1.0, 2.0, 3.0, 4.0, 5.0, transport.STATE_RUNNING, (0,) * len(transport.REJECT_REASONS)))


# --- the list itself ------------------------------------------------------------------------------------------------


def test_each_segment_user_may_name_only_its_own_ids():
    acl = transport.access_control([transport.COORDINATOR_USER, "segment-0-3", "segment-7"])
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {p["id"]: p for p in acl["policies"]}
    assert set(policies) == {"p_coordinator", "p_segment-0-3", "p_segment-7"}
    for user, ids in (("segment-0-3", {0, 1, 2, 3}), ("segment-7", {7})):
        own = [rules[r] for r in policies[f"p_{user}"]["rules"] if rules[r]["permission"] == "allow"]
        named = {k.split("/")[3] for r in own for k in r["key_exprs"] if k.split("/")[2] == "segment"}
        # only the declarations of subscribers to telemetry and diagnostics are for every segment
        assert named == {str(i) for i in ids} | {"*"}, user
        wild = [r["id"] for r in own for k in r["key_exprs"] if k.split("/")[2:4] == ["segment", "*"]]
        assert set(wild) == {"seg_rx_subdecl"}, user
        assert not any("liveliness_token" in r["messages"] and "ingress" in r["flows"] and "coordinator" in k
                       for r in own for k in r["key_exprs"]), f"{user} may declare the coordinator's token"
    with pytest.raises(ValueError, match="user 'segment' is neither 'coordinator' nor a segment user"):
        transport.access_control(["segment"])


@pytest.mark.parametrize("ids, user", [([3], "segment-3"), ([0, 1, 2, 3], "segment-0-3"), ([7, 3, 0, 1, 2], "segment-0-3_7"),
                                       ([65535], "segment-65535")])
def test_a_segment_users_name_says_its_ids(ids, user):
    assert transport.segment_user(ids) == user
    assert transport.user_segments(user) == tuple(sorted(ids))


@pytest.mark.parametrize("name", ["segment", "coordinator", "segment-3-1", "segment-0_0", "segment-0-2_3", "segment-03",
                                  "segment-65536", "segment-"])
def test_names_segment_user_never_writes_are_no_segment_users(name):
    assert transport.user_segments(name) is None


def test_a_node_refuses_credentials_that_do_not_cover_its_ids(credentials, tmp_path):
    from segment import ParameterError
    from tentacle.deploy import run_segment_node

    stats = tmp_path / "stats.json"
    for user, ids, said in ((ROGUE, [1], r"ids: user 'segment-0' may act only for segment 0, not for 1"),
                            (ROGUE, [0, 1], r"not for 1: the router would drop .* log in as 'segment-0-1'"),
                            (transport.COORDINATOR_USER, [0], "user 'coordinator' is not a segment user")):
        options = transport.ZenohOptions("client", connect=("tls/127.0.0.1:7447",), user=user,
                                         password_file=credentials[user], tls_root_ca=credentials["ca"])
        with pytest.raises(ParameterError, match=said) as caught:
            run_segment_node(None, ids, options, resize_to=2, duration_s=0.01, stats_path=stats)
        assert caught.value.parameter == "ids"
    assert not stats.exists()  # refused before anything was opened or written


def test_the_command_names_the_flag(cli, credentials):
    result = cli("segment", "--ids", "1", "--resize", "2", "--connect", "tls/127.0.0.1:7447", "--user", ROGUE,
                 "--password-file", credentials[ROGUE], "--tls-ca", credentials["ca"], "--duration", "0.01")
    assert result.returncode == 2
    assert result.stderr.startswith("tentacle: error: --ids: user 'segment-0' may act only for segment 0"), result.stderr
    # a bridge of serial lines is refused the same way, before it opens a line or a session
    result = cli("bridge", "--line", "/dev/null=1", "--connect", "tls/127.0.0.1:7447", "--user", ROGUE,
                 "--password-file", credentials[ROGUE], "--tls-ca", credentials["ca"])
    assert result.returncode == 2
    assert result.stderr.startswith("tentacle: error: --line: user 'segment-0' may act only for segment 0"), \
        result.stderr


# --- a rogue session with segment 0's credentials --------------------------------------------------------------------


def test_a_rogue_segment_cannot_read_another_segments_setpoints(router, credentials):
    session, endpoint = router
    own, victims, rogue_got = Recorder(), Recorder(), Recorder()
    with login(credentials, endpoint, VICTIM) as victim, login(credentials, endpoint, ROGUE) as rogue:
        victim.declare_subscriber(key(1, "setpoint"), lambda s: victims.add(s.payload.to_bytes()))
        rogue.declare_subscriber(key(0, "setpoint"), lambda s: own.add(s.payload.to_bytes()))
        rogue.declare_subscriber(key(1, "setpoint"), lambda s: rogue_got.add(s.payload.to_bytes()))
        rogue.declare_subscriber(transport.all_segments(TENTACLE, "setpoint"),
                                 lambda s: rogue_got.add(s.payload.to_bytes()))
        # the coordinator's setpoints reach each segment on its own key: the rogue gets its own ...
        assert retry_until(lambda: session.put(key(0, "setpoint"), b"for-0"), lambda: b"for-0" in own)
        assert retry_until(lambda: session.put(key(1, "setpoint"), b"for-1"), lambda: b"for-1" in victims)
        for _ in range(5):
            session.put(key(1, "setpoint"), b"for-1")
        session.put(key(0, "setpoint"), b"for-0-last")  # (after them: they had the time to arrive)
        assert wait_until(lambda: b"for-0-last" in own, 3.0)
        time.sleep(NEGATIVE_WINDOW_S)
        # ... and never segment 1's, on its key or under a wildcard
        assert b"for-1" not in rogue_got.items and victims.items.count(b"for-1") >= 6


def test_a_rogue_segment_cannot_publish_another_segments_telemetry_or_diagnostics(router, credentials, coordinator):
    _, endpoint = router
    link0, link1 = coordinator.links
    before = dict(coordinator.decoder.counts)
    with login(credentials, endpoint, ROGUE) as rogue:
        tel0 = rogue.declare_publisher(key(0, "telemetry"), congestion_control=zenoh.CongestionControl.BLOCK)
        tel1 = rogue.declare_publisher(key(1, "telemetry"), congestion_control=zenoh.CongestionControl.BLOCK)
        seq = iter(range(1, 10_000))
        # its own telemetry and diagnostics reach the coordinator ...
        assert retry_until(lambda: tel0.put(telemetry(0, next(seq))), lambda: link0.telemetry_frames > 0)
        assert retry_until(lambda: rogue.put(key(0, "diagnostics"), diagnostics(0)),
                           lambda: 0 in coordinator.diagnostics)
        # ... segment 1's, with segment 1's id on its key, and with its own id there, never do
        for n in range(1, 6):
            tel1.put(telemetry(1, 1000 + n))
            tel1.put(telemetry(0, 2000 + n))
            rogue.put(key(1, "diagnostics"), diagnostics(1))
        tel0.put(telemetry(0, 5000))  # (after them: they had the time to arrive)
        assert wait_until(lambda: link0.last_telemetry_seq == 5000, 3.0)
        time.sleep(NEGATIVE_WINDOW_S)
    assert link1.telemetry_frames == 0 and link1.last_telemetry_seq is None and 1 not in coordinator.diagnostics
    assert coordinator.decoder.counts == before, "a forged frame reached the coordinator's decoder"


def test_a_rogue_segment_cannot_declare_the_coordinators_token_or_another_segments(router, credentials, coordinator):
    session, endpoint = router
    name = "leg"  # a tentacle with no coordinator yet (the fixture's is 'arm')
    forged = [transport.coordinator_key(name), key(1, "alive", name), transport.role_key(name, 1, "u_c", 2)]
    seen, watched = Recorder(), Recorder()
    session.liveliness().declare_subscriber(f"tentacle/{name}/**", lambda s: seen.add((s.kind, str(s.key_expr))))
    with login(credentials, endpoint, VICTIM) as victim, login(credentials, endpoint, ROGUE) as rogue:
        # segment 1 watches the coordinator's token, as a node does
        victim.liveliness().declare_subscriber(transport.coordinator_key(name),
                                               lambda s: watched.add((s.kind, str(s.key_expr))), history=True)
        tokens = [rogue.liveliness().declare_token(k) for k in forged]
        own = rogue.liveliness().declare_token(key(0, "alive", name))
        role = rogue.liveliness().declare_token(transport.role_key(name, 0, "u_c", 2))
        assert wait_until(lambda: (zenoh.SampleKind.PUT, key(0, "alive", name)) in seen, 3.0), seen.items
        assert wait_until(lambda: (zenoh.SampleKind.PUT, transport.role_key(name, 0, "u_c", 2)) in seen, 3.0)
        time.sleep(NEGATIVE_WINDOW_S)
        assert not [k for _, k in seen.items if k in forged] and watched.items == []
        # the real coordinator's token reaches segment 1 (the watch works) ...
        real = session.liveliness().declare_token(transport.coordinator_key(name))
        try:
            assert wait_until(lambda: (zenoh.SampleKind.PUT, transport.coordinator_key(name)) in watched, 3.0)
        finally:
            real.undeclare()
        for token in (*tokens, own, role):
            token.undeclare()
    assert not coordinator.links[1].present  # the 'arm' coordinator saw no forged segment either


def test_a_rogue_segment_cannot_write_or_serve_another_segments_config(router, credentials):
    session, endpoint = router
    write = transport.encode_config(1, 0, time.monotonic_ns(), transport.Config(
        transport.CONFIG_WRITE, 200, 1.0, 4000.0, 400.0, 100.0, 0.05, 30.0, 10.0, 90.0, 0.1, 10.0))
    queries = Recorder()

    def serve(query):
        data = b"" if query.payload is None else query.payload.to_bytes()
        queries.add(data)
        query.reply(query.key_expr, b"victim:" + data[:4])

    def replies(session, payload):
        return [r.ok.payload.to_bytes() if r.ok is not None else b"ERR"
                for r in session.get(key(1, "config"), payload=payload, target=zenoh.QueryTarget.ALL,
                                     consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)]

    with login(credentials, endpoint, VICTIM) as victim, login(credentials, endpoint, ROGUE) as rogue, \
            login(credentials, endpoint, ROGUE) as impostor:
        victim.declare_queryable(key(1, "config"), serve)
        # an impostor queryable on segment 1's config (segment 0's credentials) never answers the coordinator
        impostor.declare_queryable(key(1, "config"), lambda q: q.reply(q.key_expr, b"impostor"))
        # the coordinator's write reaches segment 1, answered by segment 1 alone (every queryable asked) ...
        assert retry_until(lambda: None, lambda: b"victim:" + write[:4] in replies(session, write))
        time.sleep(NEGATIVE_WINDOW_S)
        assert replies(session, write) == [b"victim:" + write[:4]]
        count = len(queries.items)
        # ... the rogue's gets no reply, and segment 1 never sees it
        assert replies(rogue, write) == [] and replies(rogue, b"") == []
        time.sleep(NEGATIVE_WINDOW_S)
        assert len(queries.items) == count


def test_a_forged_id_on_another_key_does_not_advance_that_segments_seq(router, credentials, coordinator):
    """The coordinator checks a telemetry frame's id against its key before its seq: a frame
    with segment 0's id and a high seq on segment 1's key (here sent as the coordinator user,
    whom the ACL lets) is refused as ``segment`` and leaves segment 0's next frames valid."""
    _, endpoint = router
    link0 = coordinator.links[0]
    with login(credentials, endpoint, transport.COORDINATOR_USER) as coord_client:
        start = (link0.last_telemetry_seq or 0) + 10_000
        assert retry_until(lambda: coord_client.put(key(0, "telemetry"), telemetry(0, start)),
                           lambda: link0.last_telemetry_seq == start)
        refused = coordinator.decoder.counts["segment"]
        coord_client.put(key(1, "telemetry"), telemetry(0, start + 1_000))
        assert wait_until(lambda: coordinator.decoder.counts["segment"] > refused, 3.0)
        coord_client.put(key(0, "telemetry"), telemetry(0, start + 1))
        assert wait_until(lambda: link0.last_telemetry_seq == start + 1, 3.0), "segment 0's next frame was refused"


# --- tentacle keys: a user per segment or per node -------------------------------------------------------------------


def test_keys_make_a_user_per_segment_or_per_node_with_private_password_files(cli, tmp_path):
    import json

    per_segment = tmp_path / "a"
    result = cli("keys", "--out", str(per_segment), "--segments", "3")
    assert result.returncode == 0, result.stderr
    paths = json.loads(result.stdout)
    users = dict(line.split(":", 1) for line in (per_segment / "users.txt").read_text().splitlines())
    assert list(users) == ["coordinator", "segment-0", "segment-1", "segment-2"]
    for user, password in users.items():
        assert transport.read_password(paths[user]) == password
        assert stat.S_IMODE(os.stat(paths[user]).st_mode) == 0o600
    per_node = tmp_path / "b"
    assert cli("keys", "--out", str(per_node), "--node", "0-3", "--node", "4-7").returncode == 0
    assert transport.users_in(per_node / "users.txt") == ["coordinator", "segment-0-3", "segment-4-7"]
    default = tmp_path / "c"  # the description's count (the shipped tentacle8)
    assert cli("keys", "--out", str(default)).returncode == 0
    assert transport.users_in(default / "users.txt")[1:] == [f"segment-{i}" for i in range(8)]
    overlap = cli("keys", "--out", str(tmp_path / "d"), "--node", "0-3", "--node", "3-4")
    assert overlap.returncode == 2 and "segment 3 is in two nodes' ids" in overlap.stderr
    assert not (tmp_path / "d").exists()


def test_keys_rotate_passwords_for_the_same_or_new_users(cli, tmp_path):
    directory = tmp_path / "creds"
    assert cli("keys", "--out", str(directory), "--segments", "2").returncode == 0
    old = {p.name: p.read_bytes() for p in directory.iterdir()}
    assert cli("keys", "--out", str(directory), "--rotate", "passwords").returncode == 0
    new = {p.name: p.read_bytes() for p in directory.iterdir()}
    assert set(new) == set(old)
    assert {n for n in old if new[n] != old[n]} == {"users.txt", "coordinator.password", "segment-0.password",
                                                    "segment-1.password"}
    # new users under the same CA: those no longer in the set lose their password files
    assert cli("keys", "--out", str(directory), "--rotate", "passwords", "--node", "0-1").returncode == 0
    assert transport.users_in(directory / "users.txt") == ["coordinator", "segment-0-1"]
    assert sorted(p.name for p in directory.glob("*.password")) == ["coordinator.password", "segment-0-1.password"]
    assert (directory / "ca.pem").read_bytes() == old["ca.pem"]
    refused = cli("keys", "--out", str(directory), "--rotate", "router", "--segments", "4")
    assert refused.returncode == 2 and "rotate 'passwords' too" in refused.stderr


def test_a_users_file_with_the_old_shared_segment_user_is_refused_by_the_router(tmp_path, credentials):
    users = tmp_path / "users.txt"
    users.write_text("coordinator:abc\nsegment:def\n")
    os.chmod(users, 0o600)
    options = transport.ZenohOptions("router", listen=("tls/127.0.0.1:0",), users_file=str(users),
                                     tls_certificate=credentials["cert"], tls_private_key=credentials["key"], acl=True)
    with pytest.raises(ValueError, match="users.txt: user 'segment' is neither 'coordinator' nor a segment user"):
        options.check()
