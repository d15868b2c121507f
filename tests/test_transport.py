"""Keys, wire format v3 (hex vectors, every rejection reason, a 100 000-frame fuzz), sessions on loopback."""

import struct
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import segment
import transport
from tests.helpers import free_port
from transport import WireError
from transport import _vectors as vectors_module

VECTORS = Path(transport.__file__).with_name("vectors.txt")


def test_keys_roundtrip_and_validation():
    key = transport.segment_key("arm", 3, "telemetry")
    assert key == "tentacle/arm/segment/3/telemetry"
    assert transport.parse_segment_key(key) == ("arm", 3, "telemetry")
    assert transport.all_segments("arm", "alive") == "tentacle/arm/segment/*/alive"
    assert transport.segment_key("arm", 0, "config") == "tentacle/arm/segment/0/config"
    assert transport.coordinator_key("arm") == "tentacle/arm/coordinator/alive"
    for bad in ("tentacle/arm/segment/x/telemetry", "foo/arm/segment/1/telemetry", "tentacle/arm/segment/1/nope"):
        with pytest.raises(ValueError, match="not a tentacle segment key"):
            transport.parse_segment_key(bad)
    with pytest.raises(ValueError, match="tentacle name"):
        transport.segment_key("a/b", 1, "setpoint")
    with pytest.raises(ValueError, match="segment id"):
        transport.segment_key("arm", 70000, "setpoint")


def rows(n=10):
    arr = np.zeros(n, transport.TELEMETRY_DTYPE)
    arr["x"] = np.linspace(0, 0.5, n)
    arr["x_m"] = arr["x"] * 1.01
    arr["v_m"] = 0.3
    arr["theta"] = 0.9
    arr["u_c"] = 4.0
    arr["duty"] = 55.0
    return arr


def test_every_message_round_trips():
    sp = transport.decode(transport.encode_setpoint(7, 41, 123456789, transport.MODE_UC, 10, 3.25, -7.5))
    assert (sp.type, sp.segment_id, sp.seq, sp.stamp_ns) == (transport.SETPOINT, 7, 41, 123456789)
    assert sp.body == transport.Setpoint(transport.MODE_UC, 10, 3.25, -7.5)
    assert transport.decode(transport.encode_setpoint(7, 1, 0, transport.MODE_XD, 10, 0.5, 100.0)).body.u_ff == 100.0
    assert transport.decode(transport.encode_setpoint(7, 1, 0, transport.MODE_UC, 10, 1.0)).body.u_ff == 0.0
    tel = transport.decode(transport.encode_telemetry(7, 2, 99, 1000, transport.FLAG_SAFE, 41, 990, rows()))
    assert (tel.body.first_tick, tel.body.flags, tel.body.last_setpoint_seq, tel.body.applied_tick) == (1000, 1, 41, 990)
    np.testing.assert_array_equal(tel.body.samples, rows())
    cfg = transport.Config(transport.CONFIG_WRITE, 250, 16.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0,
                           500.0, 1.0, 4.0, 0.1, 1.0, 6.0)
    assert transport.decode(transport.encode_config(1, 0, 0, cfg)).body == pytest.approx(cfg)  # float32 on the wire
    # the law's gains, in AdaptiveGains order; left out, they are the MIT rule's
    assert transport.CONFIG_GAINS == segment.AdaptiveGains._fields
    assert transport.CONFIG_FLOATS == transport.Config._fields[2:]
    mit = transport.Config(transport.CONFIG_WRITE, 250, 16.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    assert {k: getattr(mit, k) for k in transport.CONFIG_GAINS} == segment.law_gains("mit")
    assert transport.decode(transport.config_read_request(5)).body.op == transport.CONFIG_READ
    diag = transport.Diagnostics(10, 1, 2, 3, 40.0, 300.0, 900.0, -1.0, -1.0, transport.STATE_SAFE,
                                 tuple(range(len(transport.REJECT_REASONS))))
    assert transport.decode(transport.encode_diagnostics(1, 0, 0, diag)).body == diag
    # sizes a microcontroller budgets for: header 20 + payload + CRC 4
    assert len(transport.encode_setpoint(1, 0, 0, transport.MODE_UC, 10, 0.0)) == 36
    assert len(transport.encode_config(1, 0, 0, cfg)) == 20 + 68 + 4
    assert len(transport.encode_telemetry(1, 0, 0, 0, 0, 0, 0, rows(10))) == 20 + 16 + 240 + 4


def test_hex_vectors_file_matches_the_encoder_and_decodes_as_listed():
    assert VECTORS.read_text() == vectors_module.render(), "regenerate: python -m transport._vectors > transport/vectors.txt"
    seen = set()
    for line in VECTORS.read_text().splitlines():
        if line.startswith("#"):
            continue
        name, expect, hexdata, *fields = line.split()
        frame = bytes.fromhex(hexdata)
        decoder = transport.Decoder()
        got = decoder.feed(frame)
        if expect == "ok":
            assert got is not None, f"{name}: {decoder.last_error}"
            want = dict(f.split("=", 1) for f in fields)
            assert int(want["type"]) == got.type and int(want["segment"]) == got.segment_id
            if got.type == transport.SETPOINT:
                assert float(want["value"]) == pytest.approx(got.body.value, rel=0, abs=0)
                assert int(want["horizon"]) == got.body.horizon_ticks
        else:
            assert got is None and decoder.counts[expect] == 1, f"{name}: {decoder.counts}"
            seen.add(expect)
    assert seen == set(transport.REJECT_REASONS) - {"stale", "segment", "mode"}  # those three need context


def test_decoder_counts_each_reason_and_never_raises():
    good = transport.encode_setpoint(3, 5, 0, transport.MODE_UC, 10, 1.0)
    d = transport.Decoder(transport.SETPOINT, segment_id=3)
    assert d.feed(good) is not None
    assert d.feed(good) is None and d.counts["stale"] == 1  # a replay
    assert d.feed(transport.encode_setpoint(3, 4, 0, transport.MODE_UC, 10, 1.0)) is None  # older
    assert d.feed(transport.encode_setpoint(4, 9, 0, transport.MODE_UC, 10, 1.0)) is None  # another segment's
    assert d.feed(transport.encode_telemetry(3, 9, 0, 0, 0, 0, 0, rows(1))) is None  # wrong message type
    for junk in (None, "text", 5, b"", b"TN", bytes(100)):
        assert d.feed(junk) is None
    assert d.counts["stale"] == 2 and d.counts["segment"] == 1 and d.counts["type"] == 1
    assert d.accepted == 1
    # after resync (the watchdog tripped), a new sender may start anywhere
    d.resync()
    assert d.feed(transport.encode_setpoint(3, 0, 0, transport.MODE_UC, 10, 1.0)) is not None
    # sequence numbers wrap (RFC 1982 serial arithmetic)
    assert transport.seq_newer(0, 0xFFFFFFFF) and not transport.seq_newer(0xFFFFFFFF, 0)
    assert not transport.seq_newer(0x80000000, 0)


V2_SETPOINT = bytes.fromhex("544e020103000800290000007bca9a3b0000000001000a0000004841fd7ee17a")  # v2's setpoint_uc


def test_a_v2_frame_is_an_unsupported_version_and_v3_rejections_are_counted_by_reason():
    with pytest.raises(WireError, match="unsupported wire version 2, this build speaks 3") as info:
        transport.decode(V2_SETPOINT)
    assert info.value.reason == "version" and transport.VERSION == 3
    d = transport.Decoder(transport.SETPOINT, segment_id=3)
    good = bytearray(transport.encode_setpoint(3, 1, 0, transport.MODE_UC, 10, 1.0, 2.0))
    frames = [V2_SETPOINT]
    for u_ff in (float("nan"), float("-inf"), 100.5, -1e30):
        good[32 - 4:32] = struct.pack("<f", u_ff)
        frames.append(transport.reseal(bytes(good[:-4])))
    cfg = bytearray(transport.encode_config(3, 0, 0, transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0,
                                                                      100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)))
    for name, value in (("sigma", float("inf")), ("split", 0.5), ("bias_limit", 60.0)):
        bad = bytearray(cfg)
        at = 24 + 4 * transport.CONFIG_FLOATS.index(name)
        bad[at:at + 4] = struct.pack("<f", value)
        frames.append(transport.reseal(bytes(bad[:-4])))
    for frame in frames[:5]:
        assert d.feed(frame) is None
    assert d.accepted == 0
    assert {k: v for k, v in d.counts.items() if v} == {"version": 1, "non_finite": 2, "out_of_range": 2}
    c = transport.Decoder(transport.CONFIG, sequenced=False)
    for frame in frames[-3:]:
        assert c.feed(frame) is None
    assert {k: v for k, v in c.counts.items() if v} == {"non_finite": 1, "out_of_range": 2}


def test_encoders_refuse_what_decoders_would_reject():
    for call, message in [
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_UC, 10, float("nan")), "non-finite"),
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_UC, 10, 101.0), "outside"),
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_XD, 10, 3.5), "outside"),
        (lambda: transport.encode_setpoint(1, 0, 0, 9, 10, 0.0), "mode"),
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_UC, 0, 0.0), "horizon"),
        (lambda: transport.encode_setpoint(70000, 0, 0, transport.MODE_UC, 10, 0.0), "segment id"),
        (lambda: transport.encode_setpoint(1, None, 0, transport.MODE_UC, 10, 0.0), "sequence number"),
        (lambda: transport.encode_setpoint(1, 0, -1, transport.MODE_UC, 10, 0.0), "timestamp"),
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_UC, 10, 0.0, float("nan")), "non-finite setpoint u_ff"),
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_XD, 10, 0.0, -100.5), "u_ff = -100.5 is outside"),
        (lambda: transport.encode_setpoint(1, 0, 0, transport.MODE_UC, 10, 0.0, 1e39), "overflows float32"),
        (lambda: transport.encode_telemetry(1, 0, 0, 0, 0, 0, 0, rows(0)), "1..1000 samples"),
        (lambda: transport.encode_telemetry(1, 0, 0, 0, 0x100, 0, 0, rows(1)), "unknown telemetry flags"),
        (lambda: transport.encode_telemetry(1, 0, 0, 0, 0, 0, 0, np.zeros(2)), "do not fit"),
    ]:
        with pytest.raises(WireError, match=message):
            call()
    bad = rows(3)
    bad["theta"][1] = np.inf
    with pytest.raises(WireError, match="non-finite theta"):
        transport.encode_telemetry(1, 0, 0, 0, 0, 0, 0, bad)
    cfg = transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    for field, value, message in [("uc_limit", 0.0, "uc_limit"), ("duty_max", 101.0, "duty_max"),
                                  ("watchdog_ms", 0, "watchdog"), ("a1m", float("inf"), "non-finite"),
                                  ("split", 0.5, "split = 0.5 must be 0"), ("split", 2.0, "split = 2 is outside"),
                                  ("sigma", 1000.5, "sigma"), ("bias_limit", 51.0, "bias_limit"),
                                  ("gamma_bias", -1.0, "gamma_bias"), ("normalization", float("nan"), "non-finite")]:
        with pytest.raises(WireError, match=message):
            transport.encode_config(1, 0, 0, cfg._replace(**{field: value}))


def _valid_frames():
    cfg = transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    return [transport.encode_setpoint(3, 100, 5, transport.MODE_UC, 10, 2.5),
            transport.encode_setpoint(3, 101, 5, transport.MODE_XD, 10, 0.3),
            transport.encode_telemetry(3, 7, 5, 10, 0, 100, 5, rows(10)),
            transport.encode_config(3, 0, 0, cfg),
            transport.encode_diagnostics(3, 0, 0, transport.Diagnostics(1, 0, 0, 0, 1.0, 1.0, 1.0, -1.0, -1.0, 1,
                                                                        (0,) * len(transport.REJECT_REASONS)))]


def _mutate(rng: np.random.Generator, frame: bytes) -> bytes:
    data = bytearray(frame)
    kind = rng.integers(6)
    if kind == 0:  # flip 1..8 bits
        for _ in range(rng.integers(1, 9)):
            i = rng.integers(len(data))
            data[i] ^= 1 << rng.integers(8)
    elif kind == 1:  # truncate
        data = data[: rng.integers(len(data))]
    elif kind == 2:  # extend with garbage
        data += rng.integers(0, 256, rng.integers(1, 40), dtype=np.uint8).tobytes()
    elif kind == 3:  # overwrite a field and re-seal the CRC: structurally valid, semantically hostile
        i = rng.integers(len(data) - 4)
        width = min(int(rng.choice([1, 2, 4, 8])), len(data) - 4 - i)
        data[i:i + width] = rng.integers(0, 256, width, dtype=np.uint8).tobytes()
        data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))
    elif kind == 4:  # a float field set to NaN/inf/huge, CRC re-sealed
        i = 20 + 4 * rng.integers(max(1, (len(data) - 24) // 4))
        data[i:i + 4] = struct.pack("<f", float(rng.choice([np.nan, np.inf, -np.inf, 1e30, -1e30])))
        data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))
    else:  # random bytes of a random length
        data = bytearray(rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8).tobytes())
    return bytes(data)


@settings(max_examples=100, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_fuzz_100k_mutated_frames_never_raise_nor_smuggle_anything(seed):
    """100 examples x 1000 frames: mutated valid frames of every type and random bytes."""
    rng = np.random.default_rng(seed)
    originals = _valid_frames()
    decoder = transport.Decoder(sequenced=False)
    for _ in range(1000):
        frame = _mutate(rng, originals[rng.integers(len(originals))])
        got = decoder.feed(frame)
        if got is None:
            continue
        # Anything accepted is a well-formed frame whose fields are all within their ranges.
        if got.type == transport.SETPOINT:
            bound = transport._wire.UC_BOUND if got.body.mode == transport.MODE_UC else transport._wire.ANGLE_BOUND
            assert np.isfinite(got.body.value) and abs(got.body.value) <= bound
            assert 1 <= got.body.horizon_ticks <= 1000
        elif got.type == transport.TELEMETRY:
            flat = got.body.samples.view(np.float32)
            assert np.all(np.isfinite(flat)) and np.all((got.body.samples["duty"] >= 0) & (got.body.samples["duty"] <= 100))
        elif got.type == transport.CONFIG:
            assert all(np.isfinite(getattr(got.body, f)) for f in transport.CONFIG_FIELDS)
    assert sum(decoder.counts.values()) + decoder.accepted == 1000


@settings(max_examples=2000, deadline=None, derandomize=True)
@given(st.binary(max_size=400))
def test_fuzz_arbitrary_bytes(data):
    decoder = transport.Decoder()
    assert decoder.feed(data) is None or data[:2] == b"TN"


def test_session_config_rejects_bad_arguments():
    with pytest.raises(ValueError, match="zenoh mode"):
        transport.session_config(mode="mesh")
    with pytest.raises(ValueError, match="lease_ms"):
        transport.session_config(lease_ms=0)
    with pytest.raises(ValueError, match="user and a password"):
        transport.session_config(mode="client", user="segment")
    with pytest.raises(ValueError, match="TLS certificate"):
        transport.session_config(mode="router", tls_certificate="a.pem")



def test_telemetry_over_real_zenoh_loopback():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = transport.segment_key("test", 2, "telemetry")
    got, done = [], threading.Event()

    def on_sample(sample):
        got.append(transport.decode(sample.payload.to_bytes()))
        if len(got) == 3:
            done.set()

    with zenoh.open(transport.session_config(listen=[endpoint])) as hub, \
            zenoh.open(transport.session_config(connect=[endpoint])) as node:
        sub = hub.declare_subscriber(transport.all_segments("test", "telemetry"), on_sample)
        pub = node.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for attempt in range(200):  # the route takes a moment to establish
            pub.put(transport.encode_telemetry(2, attempt, 0, 10 * attempt, 0, 0, 0, rows()))
            if done.wait(0.02):
                break
        sub.undeclare()
    assert done.is_set()
    assert all(f.segment_id == 2 for f in got)
    np.testing.assert_array_equal(got[0].body.samples, rows())


@pytest.mark.parametrize("endpoint, listen, said", [
    ("tcp/127.0.0.1:7447", False, None), ("tls/[::1]:7447", False, None), ("tcp/127.0.0.1:0", True, None),
    ("tcp/localhost:7447#iface=lo", False, None), ("unixsock-stream//tmp/z.sock", False, None),
    ("tcp/127.0.0.1:99999", False, "port 99999 is outside 1..65535"),
    ("tcp/127.0.0.1:0", False, "port 0 is outside 1..65535"),  # "any port" listens; it cannot be connected to
    ("tcp/127.0.0.1", False, "HOST:PORT"), ("127.0.0.1:7447", False, "PROTOCOL/ADDRESS"),
    ("smtp/127.0.0.1:25", False, "unknown protocol 'smtp'"), ("serial//dev/ttyUSB0", False, "tentacle bridge"),
])
def test_endpoints_zenoh_would_retry_silently_for_ever_are_named(endpoint, listen, said):
    if said is None:
        assert transport.check_endpoint(endpoint, listen=listen) == endpoint
    else:
        with pytest.raises(ValueError, match=said):
            transport.check_endpoint(endpoint, listen=listen)


def test_zenoh_options_check_their_pairs_and_files(tmp_path):
    with pytest.raises(ValueError, match="a user and a password file together"):
        transport.ZenohOptions("client", connect=("tcp/127.0.0.1:7447",), user="segment").check()
    with pytest.raises(ValueError, match="a TLS CA verifies a tls"):  # a CA on tcp/ verifies nothing
        creds = transport.write_credentials(tmp_path / "creds")
        transport.ZenohOptions("client", connect=("tcp/127.0.0.1:7447",), tls_root_ca=creds["ca"]).check()
    with pytest.raises(ValueError, match="serve tls/... listen endpoints"):
        transport.ZenohOptions("router", listen=("tcp/127.0.0.1:0",), tls_certificate=creds["cert"],
                               tls_private_key=creds["key"]).check()
    ok = transport.ZenohOptions("router", listen=("tls/127.0.0.1:0",), users_file=creds["users"],
                                tls_certificate=creds["cert"], tls_private_key=creds["key"], acl=True)
    assert ok.check() is ok


def test_role_keys_round_trip_and_a_newer_role_is_read_not_refused():
    key = transport.role_key("arm", 3, "x_d", transport.VERSION)
    assert key == f"tentacle/arm/segment/3/role/x_d/v{transport.VERSION}"
    assert transport.parse_role_key(key) == ("arm", 3, "x_d", transport.VERSION)
    assert transport.parse_role_key("tentacle/arm/segment/3/role/torque/v9") == ("arm", 3, "torque", 9)
    assert transport.all_roles("arm") == "tentacle/arm/segment/*/role/**"
    for bad in ("tentacle/arm/segment/3/alive", "tentacle/arm/segment/3/role/u_c/2", "tentacle/arm/x/3/role/u_c/v2"):
        with pytest.raises(ValueError, match="not a tentacle role key"):
            transport.parse_role_key(bad)
    with pytest.raises(ValueError, match="setpoint mode"):
        transport.role_key("arm", 0, "torque", 2)


def test_the_decoder_keeps_the_reason_of_the_last_frame_it_dropped():
    d = transport.Decoder(transport.TELEMETRY)
    frame = bytearray(transport.encode_telemetry(1, 1, 0, 0, 0, 0, 0, rows(1)))
    frame[2] = 1  # a version-1 sender
    assert d.feed(transport.reseal(bytes(frame[:-4]))) is None
    assert d.last_reason == "version" and "unsupported wire version 1" in d.last_error


def test_a_serial_port_is_checked_to_be_a_line(tmp_path):
    import os

    master, slave = os.openpty()
    try:
        assert transport.check_serial_port(os.ttyname(slave)) == os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(ValueError, match="/dev/null: not a serial line"):
        transport.check_serial_port("/dev/null")
    with pytest.raises(FileNotFoundError):
        transport.check_serial_port(tmp_path / "ttyUSB9")
