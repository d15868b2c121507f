"""Keys, the wire format, and a real zenoh session on loopback."""

import socket
import threading
import zlib

import numpy as np
import pytest
import zenoh

import transport
from transport import WireError


def test_keys_roundtrip_and_validation():
    key = transport.segment_key("arm", 3, "telemetry")
    assert key == "tentacle/arm/segment/3/telemetry"
    assert transport.parse_segment_key(key) == ("arm", 3, "telemetry")
    assert transport.all_segments("arm", "alive") == "tentacle/arm/segment/*/alive"
    for bad in ("tentacle/arm/segment/x/telemetry", "foo/arm/segment/1/telemetry", "tentacle/arm/segment/1/nope"):
        with pytest.raises(ValueError, match="not a tentacle segment key"):
            transport.parse_segment_key(bad)
    with pytest.raises(ValueError, match="tentacle name"):
        transport.segment_key("a/b", 1, "setpoint")
    with pytest.raises(ValueError, match="segment id"):
        transport.segment_key("arm", 70000, "setpoint")


def telemetry(n=25):
    arr = np.zeros(n, transport.TELEMETRY_DTYPE)
    arr["tick"] = np.arange(n)
    arr["x"] = np.linspace(0, 0.5, n)
    arr["x_m"] = arr["x"] * 1.01
    arr["theta"] = 0.9
    arr["duty"] = 55.0
    return arr


def test_wire_roundtrip():
    frame = transport.decode(transport.encode(transport.KIND_TELEMETRY, 7, 41, telemetry()))
    assert (frame.kind, frame.segment_id, frame.seq) == (transport.KIND_TELEMETRY, 7, 41)
    np.testing.assert_array_equal(frame.samples, telemetry())
    sp = transport.decode(transport.encode(transport.KIND_SETPOINT, 1, 0, [(0.01, 0.25)]))
    assert sp.samples["x_desired"][0] == pytest.approx(0.25)


def test_wire_rejects_malformed_frames():
    good = transport.encode(transport.KIND_TELEMETRY, 7, 1, telemetry())
    cases = {
        "too short": good[:10],
        "bad magic": b"XX" + good[2:],
        "unsupported wire version": good[:2] + bytes([9]) + good[3:],
        "does not match": good[:-8] + good[-4:],
        "CRC mismatch": good[:20] + bytes([good[20] ^ 1]) + good[21:],
    }
    for message, data in cases.items():
        with pytest.raises(WireError, match=message):
            transport.decode(data)
    body = bytearray(good[:-4])
    body[3] = 9
    with pytest.raises(WireError, match="unknown frame kind"):
        transport.decode(bytes(body) + zlib.crc32(bytes(body)).to_bytes(4, "little"))


def test_wire_never_carries_nan():
    bad = telemetry()
    bad["x"][3] = np.nan
    with pytest.raises(WireError, match="non-finite x"):
        transport.encode(transport.KIND_TELEMETRY, 1, 0, bad)
    # a NaN smuggled in with a valid CRC is still refused on decode
    good = bytearray(transport.encode(transport.KIND_TELEMETRY, 1, 0, telemetry(1)))
    good[12 + 4:12 + 8] = np.float32(np.nan).tobytes()
    body = bytes(good[:-4])
    with pytest.raises(WireError, match="non-finite x"):
        transport.decode(body + zlib.crc32(body).to_bytes(4, "little"))


def test_wire_rejects_bad_arguments():
    for args, message in [
        ((9, 1, 0, telemetry()), "unknown frame kind"),
        ((transport.KIND_TELEMETRY, 3.7, 0, telemetry()), "segment id must be an integer"),
        ((transport.KIND_TELEMETRY, None, 0, telemetry()), "segment id must be an integer"),
        ((transport.KIND_TELEMETRY, 1, None, telemetry()), "sequence number"),
        ((transport.KIND_TELEMETRY, 1, 0, np.zeros((3, 2))), "fields"),
        ((transport.KIND_TELEMETRY, 1, 0, [(2**40, 0.0, 0.0, 1.0, 50.0)]), "do not fit"),
        ((transport.KIND_SETPOINT, 1, 0, [(0.0,)]), "do not fit"),
    ]:
        with pytest.raises(WireError, match=message):
            transport.encode(*args)
    for data in (None, "abc", 5):
        with pytest.raises(WireError, match="a frame is bytes"):
            transport.decode(data)


def test_wire_edges_of_every_range():
    """The boundaries themselves: the smallest frame, ids 0 and 0xFFFF, and what lies just beyond."""
    empty = transport.encode(transport.KIND_SETPOINT, 0, 0, [])
    assert len(empty) == 12 + 4  # header + CRC: the shortest valid frame
    frame = transport.decode(empty)
    assert (frame.segment_id, frame.seq, frame.samples.size) == (0, 0, 0)
    with pytest.raises(WireError, match=r"frame too short: 15 bytes, need at least 16"):
        transport.decode(empty[:-1])
    assert transport.decode(transport.encode(transport.KIND_SETPOINT, 0xFFFF, 2**32 + 5, [])).seq == 5  # seq wraps
    with pytest.raises(WireError, match=r"segment id must be an integer in 0\.\.65535, got 65536"):
        transport.encode(transport.KIND_SETPOINT, 0x10000, 0, [])
    with pytest.raises(WireError, match=r"unknown frame kind 1\.0"):
        transport.encode(1.0, 1, 0, [])  # a float that equals a kind is still not a kind
    with pytest.raises(WireError, match=r"samples must be one-dimensional, got shape \(1, 1\)"):
        transport.encode(transport.KIND_SETPOINT, 1, 0, np.zeros((1, 1), transport.SETPOINT_DTYPE))
    with pytest.raises(WireError, match=r"a frame is bytes, got NoneType"):
        transport.decode(None)
    with pytest.raises(WireError, match=r"a frame is bytes, got str"):
        transport.decode("TN")
    full = np.zeros(transport.MAX_SAMPLES, transport.SETPOINT_DTYPE)
    assert transport.decode(transport.encode(transport.KIND_SETPOINT, 1, 0, full)).samples.size == 65535
    with pytest.raises(WireError, match=r"^65536 samples exceed the frame limit of 65535$"):
        transport.encode(transport.KIND_SETPOINT, 1, 0, np.zeros(65536, transport.SETPOINT_DTYPE))
    corrupted = bytearray(empty)
    corrupted[-1] ^= 1
    with pytest.raises(WireError, match=r"^CRC mismatch: frame corrupted in transit$"):
        transport.decode(bytes(corrupted))


def test_session_config_rejects_bad_mode():
    with pytest.raises(ValueError, match="zenoh mode"):
        transport.session_config(mode="mesh")
    with pytest.raises(ValueError, match="lease_ms"):
        transport.session_config(lease_ms=0)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
            pub.put(transport.encode(transport.KIND_TELEMETRY, 2, attempt, telemetry()))
            if done.wait(0.02):
                break
        sub.undeclare()
    assert done.is_set()
    assert all(f.segment_id == 2 for f in got)
    np.testing.assert_array_equal(got[0].samples, telemetry())
