"""The firmware's C99 wire codec (``segment/firmware/seg_wire.c``, ``seg_cobs.c``) against the Python reference.

Every hex vector, a 100 000-frame C-vs-Python differential fuzz (verdicts and fields), the
segment receiver's sequence rules against ``transport.Decoder``, COBS and the UART splitter
against ``segment.embedded._serial``, and the whole codec under ASan + UBSan in a driver executable.
"""

import math
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import segment.firmware as _firmware
import transport
from segment.embedded import _serial  # the valve board's frames (encode_frame, MAX_ENCODED), beyond the face

fw = _firmware.wire

try:
    _firmware.compiler()
except _firmware.FirmwareBuildError as exc:  # pragma: no cover - every CI image has gcc
    pytest.skip(f"no C compiler: {exc}", allow_module_level=True)

VECTORS = Path(transport.__file__).with_name("vectors.txt")
PI_F32 = float(np.float32(math.pi))  # just above pi: rejected as an angle
BELOW_PI_F32 = float(np.nextafter(np.float32(math.pi), np.float32(0)))  # the largest float <= pi


def _f32_bits(value) -> int:
    return struct.unpack("<I", struct.pack("<f", value))[0]


def _reseal(data: bytearray) -> bytes:
    data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))
    return bytes(data)


def _py_verdict(decoder: transport.Decoder, data: bytes):
    """``(verdict, frame)`` of a transport.Decoder: the reason whose counter moved, or ok."""
    before = dict(decoder.counts)
    frame = decoder.feed(data)
    if frame is not None:
        return "ok", frame
    (reason,) = [r for r in transport.REJECT_REASONS if decoder.counts[r] != before[r]]
    return reason, None


def _py_fields(frame: transport.Frame) -> dict:
    """A transport frame as the dict :func:`segment.firmware._wire.decode` gives."""
    out = dict(type=frame.type, segment=frame.segment_id, seq=frame.seq, stamp_ns=frame.stamp_ns)
    b = frame.body
    if frame.type == transport.SETPOINT:
        out.update(mode=b.mode, horizon=b.horizon_ticks, value=b.value)
    elif frame.type == transport.TELEMETRY:
        out.update(first_tick=b.first_tick, count=len(b.samples), flags=b.flags, last_setpoint_seq=b.last_setpoint_seq,
                   applied_tick=b.applied_tick, samples=b.samples.view(np.float32).reshape(-1, 6))
    elif frame.type == transport.CONFIG:
        out.update(op=b.op, watchdog_ms=b.watchdog_ms, **{name: getattr(b, name) for name in transport.CONFIG_FIELDS})
    else:
        out.update(ticks=b.ticks, missed_ticks=b.missed_ticks, watchdog_trips=b.watchdog_trips,
                   applied_setpoints=b.applied_setpoints, **{name: getattr(b, name) for name in fw.DIAGNOSTICS_FLOATS},
                   state=b.state, reasons=len(b.rejected), rejected=tuple(b.rejected))
    return out


def _comparable(fields: dict) -> dict:
    """Floats by their float32 bits (so -0.0 != 0.0 and the comparison is exact), samples by their bytes."""
    out = {}
    for key, value in fields.items():
        if key == "samples":
            out[key] = np.ascontiguousarray(value, np.float32).tobytes()
        elif isinstance(value, float):
            out[key] = _f32_bits(value)
        else:
            out[key] = value
    return out


def _vector_lines():
    for line in VECTORS.read_text().splitlines():
        if line and not line.startswith("#"):
            name, expect, hexdata, *pairs = line.split()
            yield name, expect, bytes.fromhex(hexdata), dict(p.split("=", 1) for p in pairs)


VECTOR_LINES = list(_vector_lines())


# -- reason codes, CRC --

def test_reason_codes_are_one_plus_the_index_in_reject_reasons():
    assert fw.REASONS == ("ok", *transport.REJECT_REASONS)
    assert [fw.reason_name(code) for code in range(len(fw.REASONS))] == list(fw.REASONS)
    assert fw.reason_name(-1) == fw.reason_name(len(fw.REASONS)) == "?"


def test_crc32_is_zlibs():
    assert fw.crc32(b"123456789") == 0xCBF43926
    rng = np.random.default_rng(1)
    for n in (0, 1, 2, 3, 4, 7, 8, 255, 256, 1000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert fw.crc32(data) == zlib.crc32(data)


# -- the hex vectors --

@pytest.mark.parametrize("name,expect,frame,fields", VECTOR_LINES, ids=[v[0] for v in VECTOR_LINES])
def test_vector_decodes_to_its_verdict_and_fields(name, expect, frame, fields):
    verdict, got = fw.decode(frame)
    assert verdict == expect
    if expect != "ok":
        assert got is None
        return
    flat = dict(got)
    for j, row in enumerate(got.pop("samples", ())):
        flat.update({f"{f}{j}": float(v) for f, v in zip(fw.SAMPLE_FIELDS, row)})
    for key, text in fields.items():
        assert key in flat, key
        if isinstance(flat[key], float):
            assert flat[key] == float(text), key  # repr of the float32, so exact
        else:
            assert flat[key] == int(text), key
    assert _comparable(got) == _comparable({k: v for k, v in _py_fields(transport.decode(frame)).items()
                                            if k != "samples"})


def _c_encode(frame: transport.Frame) -> bytes:
    b, head = frame.body, (frame.segment_id, frame.seq, frame.stamp_ns)
    if frame.type == transport.SETPOINT:
        return fw.encode_setpoint(*head, b.mode, b.horizon_ticks, b.value)
    if frame.type == transport.TELEMETRY:
        return fw.encode_telemetry(*head, b.first_tick, b.flags, b.last_setpoint_seq, b.applied_tick, b.samples)
    if frame.type == transport.CONFIG:
        return fw.encode_config(*head, *b)
    return fw.encode_diagnostics(*head, *b)


@pytest.mark.parametrize("name,frame", [(v[0], v[2]) for v in VECTOR_LINES if v[1] == "ok"])
def test_c_encoders_reproduce_the_ok_vectors_byte_for_byte(name, frame):
    assert _c_encode(transport.decode(frame)) == frame


def test_c_encoders_refuse_what_a_receiver_rejects():
    sp = (3, 1, 0)
    fw.encode_setpoint(*sp, transport.MODE_XD, 1000, BELOW_PI_F32)
    fw.encode_setpoint(*sp, transport.MODE_UC, 1, -100.0)
    for mode, horizon, value in ((transport.MODE_XD, 10, PI_F32), (transport.MODE_UC, 10, 100.0001), (3, 10, 0.0),
                                 (0, 10, 0.0), (1, 0, 0.0), (1, 1001, 0.0), (1, 10, math.nan), (2, 10, math.inf)):
        with pytest.raises(ValueError, match="refused"):
            fw.encode_setpoint(*sp, mode, horizon, value)
    good = np.array([[0.1, 0.1, 0.0, 1.0, 5.0, 50.0]] * 3, np.float32)
    fw.encode_telemetry(*sp, 0, 15, 0, 0, good)
    for flags, samples in ((16, good), (0, np.where(np.arange(18).reshape(3, 6) == 17, -0.5, good)),
                           (0, np.where(np.arange(18).reshape(3, 6) == 3, np.nan, good))):
        with pytest.raises(ValueError, match="refused"):
            fw.encode_telemetry(*sp, 0, flags, 0, 0, samples)
    with pytest.raises(ValueError, match="1..1000 samples"):
        fw.encode_telemetry(*sp, 0, 0, 0, 0, np.zeros((1001, 6)))
    cfg = transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    fw.encode_config(*sp, *cfg)
    fw.encode_config(*sp, *cfg._replace(op=transport.CONFIG_READ, watchdog_ms=0, a1m=-5.0))  # a read checks nothing
    for bad in (cfg._replace(op=4), cfg._replace(watchdog_ms=0), cfg._replace(watchdog_ms=60001), cfg._replace(a1m=0.0),
                cfg._replace(uc_limit=50.5), cfg._replace(theta_min=-100.5), cfg._replace(gamma=math.nan),
                cfg._replace(op=transport.CONFIG_READ, hold_s=math.inf)):
        with pytest.raises(ValueError, match="refused"):
            fw.encode_config(*sp, *bad)
    diag = transport.Diagnostics(1, 0, 0, 0, 1.0, 1.0, 1.0, -1.0, -1.0, 1, (0,) * 11)
    assert len(fw.encode_diagnostics(*sp, *diag._replace(rejected=()))) == 64
    for bad in (diag._replace(state=3), diag._replace(lateness_max_us=math.nan)):
        with pytest.raises(ValueError, match="refused"):
            fw.encode_diagnostics(*sp, *bad)


def _around(value: float):
    """value, the floats either side of it, and both zeros and smallest subnormals."""
    v = np.float32(value)
    return [float(v), float(np.nextafter(v, np.float32(-np.inf))), float(np.nextafter(v, np.float32(np.inf))),
            0.0, -0.0, 1e-45, -1e-45]


def test_every_range_bound_and_its_neighbours_get_the_python_verdict():
    """Each bound of section 4, exactly and one ulp either side (the C checks compare bit patterns)."""
    frames = []
    for mode, bound in ((transport.MODE_UC, 100.0), (transport.MODE_XD, math.pi)):
        base = bytearray(transport.encode_setpoint(3, 1, 0, mode, 10, 0.0))
        for value in _around(bound) + _around(-bound):
            base[24:28] = struct.pack("<f", value)
            frames.append(_reseal(base))
    tel = bytearray(transport.encode_telemetry(3, 1, 0, 0, 0, 0, 0, np.zeros(2, transport.TELEMETRY_DTYPE)))
    for value in _around(0.0) + _around(100.0):
        tel[36 + 24 + 20: 36 + 24 + 24] = struct.pack("<f", value)
        frames.append(_reseal(tel))
    cfg = transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    for op in (transport.CONFIG_WRITE, transport.CONFIG_APPLIED):
        base = bytearray(transport.encode_config(3, 0, 0, cfg._replace(op=op)))
        for k, name in enumerate(transport.CONFIG_FIELDS):
            low, high, _ = transport.CONFIG_BOUNDS[name]
            for value in _around(low) + _around(high):
                frame = bytearray(base)
                frame[24 + 4 * k: 28 + 4 * k] = struct.pack("<f", value)
                frames.append(_reseal(frame))
        for watchdog in (0, 1, 60000, 60001):
            frame = bytearray(base)
            frame[22:24] = struct.pack("<H", watchdog)
            frames.append(_reseal(frame))
    verdicts = {"ok": 0, "out_of_range": 0}
    for frame in frames:
        expect = _py_verdict(transport.Decoder(sequenced=False), frame)[0]
        assert fw.verdict(frame) == expect, frame.hex()
        verdicts[expect] += 1
    assert min(verdicts.values()) > 50, verdicts


def test_decoder_copies_no_more_samples_than_the_caller_has_room_for():
    frame = transport.encode_telemetry(3, 1, 2, 10, 0, 0, 0, np.zeros(5, transport.TELEMETRY_DTYPE))
    storage = fw._Storage(samples_cap=2, rejected_cap=0)
    assert fw.lib().seg_decode(frame, len(frame), storage.msg, None) == 0
    got = fw.fields(storage.msg)
    assert got["count"] == 5 and got["samples"].shape == (2, 6)
    assert fw.lib().seg_decode(frame, len(frame), None, None) == 0  # check only


# -- random valid frames of every type, and their mutations --

_EDGE_FLOATS = np.array([0.0, -0.0, 1.0, -1.0, 10.0, 50.0, 100.0, -100.0, 1e5, 1e7, 1e-45, -1e-45, 1e30, -1e30,
                         PI_F32, BELOW_PI_F32, -PI_F32, -BELOW_PI_F32, float(np.nextafter(np.float32(100), 200)),
                         float(np.nextafter(np.float32(0), 1)), float(np.nextafter(np.float32(1e5), 2e5)),
                         float(np.nextafter(np.float32(1e7), 2e7)), float(np.nextafter(np.float32(50), 60)),
                         float(np.nextafter(np.float32(10), 20)), float(np.nextafter(np.float32(-100), -200)),
                         math.nan, math.inf, -math.inf], np.float64)
_EDGE_U16 = np.array([0, 1, 2, 3, 4, 5, 8, 10, 11, 44, 999, 1000, 1001, 60000, 60001, 65535])
_EDGE_U8 = np.array([0, 1, 2, 3, 4, 5, 7, 0x4E, 0x54, 0x80, 0xFF])


def _random_valid(rng: np.random.Generator) -> bytes:
    """A frame the Python encoders accept: random fields, often at the edges of their ranges."""
    head = (int(rng.integers(0, 65536)), int(rng.integers(0, 2**32)), int(rng.integers(0, 2**63)))
    kind = int(rng.integers(4))
    edge = rng.random() < 0.3
    if kind == 0:
        mode = int(rng.integers(1, 3))
        bound = transport.UC_BOUND if mode == transport.MODE_UC else BELOW_PI_F32
        value = float(rng.choice([bound, -bound, 0.0, -0.0])) if edge else float(rng.uniform(-bound, bound))
        horizon = int(rng.choice([1, 1000])) if edge else int(rng.integers(1, 1001))
        return transport.encode_setpoint(*head, mode, horizon, value)
    if kind == 1:
        n = int(rng.choice([1, 2, 10, int(rng.integers(1, 60))]))
        arr = np.zeros(n, transport.TELEMETRY_DTYPE)
        for name in transport.TELEMETRY_DTYPE.names[:-1]:
            arr[name] = rng.normal(0.0, 10.0 ** rng.integers(-3, 6), n)
        arr["duty"] = rng.choice([0.0, -0.0, 100.0], n) if edge else rng.uniform(0.0, 100.0, n)
        return transport.encode_telemetry(*head, int(rng.integers(0, 2**32)), int(rng.integers(16)),
                                          int(rng.integers(0, 2**32)), int(rng.integers(0, 2**32)), arr)
    if kind == 2:
        op = int(rng.integers(1, 4))
        values = []
        for name in transport.CONFIG_FIELDS:
            low, high, inclusive = transport.CONFIG_BOUNDS[name]
            if op == transport.CONFIG_READ:
                values.append(float(rng.normal(0.0, 1e3)))
            elif edge:
                values.append(float(rng.choice([low if inclusive else float(np.nextafter(np.float32(low), 1)), high])))
            else:
                values.append(float(np.clip(np.float32(rng.uniform(low, high)), np.nextafter(np.float32(low), 1), high)))
        watchdog = int(rng.integers(0, 65536)) if op == transport.CONFIG_READ else int(rng.choice([1, 60000, 100]))
        return transport.encode_config(*head, transport.Config(op, watchdog, *values))
    floats = rng.choice([-1.0, 0.0, 1e30]) if edge else rng.normal(0.0, 1e3, 5)
    floats = np.broadcast_to(floats, 5)
    diag = transport.Diagnostics(*(int(v) for v in rng.integers(0, 2**32, 4)), *(float(v) for v in floats),
                                 int(rng.integers(3)), tuple(int(v) for v in rng.integers(0, 2**32, rng.integers(0, 20))))
    return transport.encode_diagnostics(*head, diag)


def _base_frames():
    cfg = transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    rows = np.zeros(10, transport.TELEMETRY_DTYPE)
    rows["x"], rows["duty"] = np.linspace(0, 0.5, 10), 55.0
    return [transport.encode_setpoint(3, 100, 5, transport.MODE_UC, 10, 2.5),
            transport.encode_setpoint(3, 101, 5, transport.MODE_XD, 10, 0.3),
            transport.encode_telemetry(3, 7, 5, 10, 0, 100, 5, rows),
            transport.encode_config(3, 0, 0, cfg),
            transport.config_read_request(3),
            transport.encode_diagnostics(3, 0, 0, transport.Diagnostics(1, 0, 0, 0, 1.0, 1.0, 1.0, -1.0, -1.0, 1,
                                                                        (0,) * len(transport.REJECT_REASONS)))]


def _mutate(u: np.ndarray, r: np.ndarray, junk: np.ndarray, frame: bytes) -> bytes:
    """One mutation of ``frame`` driven by pre-drawn uniforms ``u``, integers ``r`` and bytes ``junk``:
    the kinds of tests/test_transport.py's ``_mutate`` (0-5), edge values in float, u16 and u8 fields
    with the CRC re-sealed (6-8), and a resized payload with L and the CRC made consistent (9)."""
    data = bytearray(frame)
    kind = int(u[0] * 10)
    n = len(data)
    if kind == 0:  # flip 1..8 bits
        for k in range(1 + int(u[1] * 8)):
            data[r[k] % n] ^= 1 << (r[k + 8] % 8)
    elif kind == 1:  # truncate
        data = data[: r[0] % n]
    elif kind == 2:  # extend with garbage
        data += junk[: 1 + r[0] % 39].tobytes()
    elif kind == 3:  # overwrite a field and re-seal the CRC: structurally valid, semantically hostile
        i = r[0] % (n - 4)
        width = min((1, 2, 4, 8)[r[1] % 4], n - 4 - i)
        data[i:i + width] = junk[:width].tobytes()
        _reseal(data)
    elif kind == 4:  # a float field set to NaN/inf/huge, CRC re-sealed
        i = 20 + 4 * (r[0] % max(1, (n - 24) // 4))
        data[i:i + 4] = struct.pack("<f", (math.nan, math.inf, -math.inf, 1e30, -1e30)[r[1] % 5])
        _reseal(data)
    elif kind == 5:  # random bytes of a random length, sometimes with a valid-looking header
        data = bytearray(junk[: r[0] % 300].tobytes())
        if u[1] < 0.5 and len(data) >= 8:
            data[:4] = bytes([0x54, 0x4E, 2, 1 + r[1] % 4])
            data[6:8] = struct.pack("<H", len(data) - 24) if len(data) >= 24 and u[2] < 0.7 else data[6:8]
            if len(data) >= 24:
                _reseal(data)
    elif kind == 6:  # a float-aligned field set to an edge value
        for k in range(1 + int(u[1] * 3)):
            i = 20 + 4 * (r[k] % max(1, (n - 24) // 4))
            if i + 4 <= n - 4:
                data[i:i + 4] = struct.pack("<f", _EDGE_FLOATS[r[k + 3] % len(_EDGE_FLOATS)])
        _reseal(data)
    elif kind == 7:  # a u16 field (aligned to 2) set to an edge value: counts, horizons, watchdogs, flags
        i = 2 * (r[0] % ((n - 4) // 2))
        data[i:i + 2] = struct.pack("<H", _EDGE_U16[r[1] % len(_EDGE_U16)])
        _reseal(data)
    elif kind == 8:  # a byte set to an edge value: mode, op, state, reserved, type, version
        i = r[0] % (n - 4) if u[1] < 0.5 else (20, 21, 56, 57, 3, 2)[r[0] % 6] % (n - 4)
        data[i] = int(_EDGE_U8[r[1] % len(_EDGE_U8)])
        _reseal(data)
    else:  # payload resized by a few samples/counters/bytes, L made to match: the payload's own length checks
        step = (1, 4, 24)[r[0] % 3]
        delta = step * (int(r[1] % 7) - 3)
        body = data[:-4]
        body = body[: len(body) + delta] if delta < 0 else body + junk[:delta].tobytes()
        if len(body) >= 20:
            body[6:8] = struct.pack("<H", len(body) - 20)
            if u[2] < 0.5 and body[3] == transport.TELEMETRY and len(body) >= 26:
                body[24:26] = struct.pack("<H", max(0, (len(body) - 36) // 24))
            elif u[2] < 0.5 and body[3] == transport.DIAGNOSTICS and len(body) >= 60:
                body[58:60] = struct.pack("<H", max(0, (len(body) - 60) // 4))
        data = body + b"\0\0\0\0"
        if len(data) >= 24:
            _reseal(data)
    return bytes(data)


def _fuzz_frames(seed: int, count: int):
    """``count`` frames: random valid ones and mutations of them and of the base frames, all four types."""
    rng = np.random.default_rng(seed)
    pool = _base_frames() + [_random_valid(rng) for _ in range(60)]
    u = rng.random((count, 3))
    r = rng.integers(0, 2**31, (count, 16))
    junk = rng.integers(0, 256, (count, 300), dtype=np.uint8)
    pick = rng.integers(0, len(pool), count)
    frames = list(pool)
    for k in range(count - len(pool)):
        frames.append(_mutate(u[k], r[k], junk[k], pool[pick[k]]) if u[k, 2] < 0.97 or k % 2 else pool[pick[k]])
    return frames


FUZZ_EXAMPLES, FUZZ_FRAMES = 5, 20_000


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_fuzz_c_and_python_decoders_agree_on_100k_frames(seed):
    """5 examples x 20 000 frames: every verdict the same, every accepted frame's fields the same."""
    decoder = transport.Decoder(sequenced=False)
    counters = fw.Counters()
    seen = dict.fromkeys(fw.REASONS, 0)
    for frame in _fuzz_frames(seed, FUZZ_FRAMES):
        expect, py = _py_verdict(decoder, frame)
        got, fields = fw.decode(frame, counters)
        assert got == expect, (frame.hex(), got, expect)
        seen[got] += 1
        if py is not None:
            assert _comparable(fields) == _comparable(_py_fields(py)), frame.hex()
    assert counters.accepted == decoder.accepted
    assert tuple(counters.rejected) == decoder.rejected_counts()
    assert sum(seen.values()) == FUZZ_FRAMES
    # the mutations reach every verdict a frame alone can get, each many times
    for verdict in ("ok", "short", "magic", "version", "type", "length", "crc", "non_finite", "out_of_range"):
        assert seen[verdict] >= 50, seen


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_c_encoders_match_python_encoders_on_random_valid_frames(seed):
    frame = _random_valid(np.random.default_rng(seed))
    assert _c_encode(transport.decode(frame)) == frame


# -- the receiving segment: sequence numbers --

def _mode_check(mode):
    def check(frame):
        return ("mode", "other mode") if frame.body.mode != mode else None
    return check


def test_rx_sequence_rules():
    rx = fw.Rx(transport.SETPOINT, 7, transport.MODE_UC)
    sp = lambda seq, sid=7, mode=transport.MODE_UC: transport.encode_setpoint(sid, seq, 0, mode, 10, 1.0)  # noqa: E731
    assert rx.last_seq is None
    assert rx.feed(sp(0xFFFFFFF0)) == "ok"  # the first frame: any seq
    assert rx.feed(sp(0xFFFFFFF0)) == "stale"  # a duplicate
    assert rx.feed(sp(0xFFFFFFEF)) == "stale"  # older
    assert rx.feed(sp(0xFFFFFFFF)) == "ok" and rx.lost == 14
    assert rx.feed(sp(0)) == "ok"  # wraps
    assert rx.feed(sp(2**31)) == "stale"  # a jump of exactly 2**31 is not newer
    assert rx.feed(sp(2**31 - 1)) == "ok"
    assert rx.feed(sp(5)) == "stale"  # replayed
    assert rx.feed(sp(2**31, sid=8)) == "segment"
    assert rx.feed(sp(2**31, mode=transport.MODE_XD)) == "mode"  # before the sequence check: does not consume it
    assert rx.feed(transport.config_read_request(7)) == "type"
    assert rx.feed(b"TN") == "short"
    assert rx.last_seq == 2**31 - 1
    rx.resync()  # the watchdog tripped: a restarted coordinator starts again at 1
    assert rx.last_seq is None
    assert rx.feed(sp(1)) == "ok" and rx.last_seq == 1 and rx.last()["seq"] == 1
    assert rx.accepted == 5
    assert rx.counts == dict(transport.Decoder().counts, stale=4, segment=1, mode=1, type=1, short=1)
    assert fw.lib().seg_seq_newer(1, 0xFFFFFFFF) and not fw.lib().seg_seq_newer(2**31, 0)


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from([transport.MODE_UC, transport.MODE_XD]))
def test_rx_matches_transport_decoder_on_random_sequences(seed, mode):
    """Duplicates, replays, gaps, 2**31 jumps, wraps, other segments, types and modes, corrupt frames, resyncs."""
    rng = np.random.default_rng(seed)
    sid = int(rng.integers(0, 65536))
    py = transport.Decoder(transport.SETPOINT, sid, check=_mode_check(mode))
    rx = fw.Rx(transport.SETPOINT, sid, mode)
    seq = int(rng.choice([0, 2**31 - 3, 2**32 - 3, int(rng.integers(0, 2**32))]))
    lost = 0
    for _ in range(300):
        action = int(rng.integers(12))
        delta = (1, 1, int(rng.integers(2, 5)), 0, -int(rng.integers(1, 4)), 2**31, 2**31 - 1, 2**31 + 1,
                 int(rng.integers(0, 2**32)), 1, 1, 1)[action]
        seq_now = (seq + delta) % 2**32
        frame_mode = 3 - mode if action == 9 else mode
        frame = transport.encode_setpoint(sid if action != 10 else (sid + 1) % 65536, seq_now, 0, frame_mode, 10, 0.5)
        if action == 11:
            frame = frame[:-1] + bytes([frame[-1] ^ 0x40]) if rng.random() < 0.5 else transport.config_read_request(sid)
        if rng.random() < 0.03:
            py.resync()
            rx.resync()
        last = py.last_seq.get(sid)
        expect, got_py = _py_verdict(py, frame)
        assert rx.feed(frame) == expect
        assert rx.last_seq == py.last_seq.get(sid)
        if got_py is not None:
            seq = seq_now
            lost += ((seq_now - last) % 2**32 - 1) if last is not None else 0
    assert rx.accepted == py.accepted and rx.counts == py.counts
    assert rx.lost == lost % 2**32


def test_rx_unsequenced_and_any_type_matches_decoder():
    py = transport.Decoder(None, 3, sequenced=False)
    rx = fw.Rx(0, 3, sequenced=False)
    for frame in _fuzz_frames(7, 3000):
        assert rx.feed(frame) == _py_verdict(py, frame)[0]
    assert rx.counts == py.counts and rx.accepted == py.accepted > 50


# -- COBS and the UART splitter --

def _cobs_cases():
    rng = np.random.default_rng(3)
    nz = lambda n: bytes((rng.integers(1, 256, n)).astype(np.uint8))  # noqa: E731
    cases = [b"", b"\0", b"\0" * 2, b"\0" * 300, b"\x01", b"\xff", b"\x11\x22\x00\x33"]
    for n in (1, 253, 254, 255, 256, 507, 508, 509, 762, 1000):
        cases += [nz(n), nz(n) + b"\0", b"\0" + nz(n), nz(n) + b"\0" + nz(3), nz(n) + b"\0\0"]
    for p_zero in (0.0, 0.003, 0.05, 0.5, 1.0):
        for n in (10, 300, 2000):
            data = rng.integers(1, 256, n).astype(np.uint8)
            data[rng.random(n) < p_zero] = 0
            cases.append(data.tobytes())
    return cases


def test_cobs_matches_serial_and_round_trips():
    for data in _cobs_cases():
        encoded = fw.cobs_encode(data)
        assert encoded == _serial.cobs_encode(data)
        assert b"\0" not in encoded and len(encoded) <= len(data) + len(data) // 254 + 1
        assert fw.cobs_decode(encoded) == data
    # the non-canonical form of a final full run (a trailing empty block) decodes too
    assert fw.cobs_decode(b"\xff" + b"\x01" * 254 + b"\x01") == b"\x01" * 254
    with pytest.raises(ValueError, match="fit"):
        fw.cobs_decode(fw.cobs_encode(b"abcdef"), cap=5)
    assert fw.cobs_decode(fw.cobs_encode(b"abcdef"), cap=6) == b"abcdef"


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(st.binary(max_size=600))
def test_cobs_decoder_agrees_with_serial_on_arbitrary_bytes(data):
    try:
        expect = _serial.cobs_decode(data)
    except _serial.FrameError:
        expect = None
    try:
        got = fw.cobs_decode(data)
    except ValueError:
        got = None
    assert got == expect
    assert fw.cobs_decode(fw.cobs_encode(data)) == data


def test_splitter_overflow_and_empty_chunks():
    s = fw.Splitter(8)
    assert s.feed(b"\0\0abc") == []
    assert s.feed(b"\0") == [b"abc"]
    assert s.feed(b"12345678\0") == [b"12345678"]  # exactly cap bytes is a frame
    assert s.feed(b"123456789\0xy\0") == [b"xy"] and s.overflows == 1
    assert s.feed(b"0123456789" * 5) == [] and s.feed(b"0123456789" * 5) == [] and s.overflows == 2  # one run
    assert s.feed(b"tail\0ok\0") == [b"ok"] and s.overflows == 2 and s.frames == 4


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_splitter_matches_serial_frame_splitter_across_any_chunking(seed):
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(60):
        kind = rng.integers(5)
        if kind == 0:  # a frame as a node sends it
            parts.append(_serial.encode_frame(_serial.FRAME_SENSOR, int(rng.integers(0, 2**32)),
                                              rng.normal(size=int(rng.integers(1, 256)))))
        elif kind == 1:  # a wire v2 frame, COBS-framed
            parts.append(fw.cobs_encode(_random_valid(rng)) + b"\0")
        elif kind == 2:  # junk, with or without delimiters
            parts.append(rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8).tobytes())
        elif kind == 3:  # an overlong run
            parts.append(rng.integers(1, 256, int(rng.integers(_serial.MAX_ENCODED - 2, 3 * _serial.MAX_ENCODED)),
                                      dtype=np.uint8).tobytes())
        else:
            parts.append(b"\0" * int(rng.integers(1, 3)))
    stream = b"".join(parts)
    cuts = np.sort(rng.integers(0, len(stream), int(rng.integers(0, 80))))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)])]
    py, c, c_bytes = _serial.FrameSplitter(), fw.Splitter(_serial.MAX_ENCODED), fw.Splitter(_serial.MAX_ENCODED)
    expect = [f for chunk in chunks for f in py.feed(chunk)]
    assert [f for chunk in chunks for f in c.feed(chunk)] == expect
    assert [f for i in range(len(stream)) for f in c_bytes.feed(stream[i:i + 1])] == expect
    assert c.overflows == c_bytes.overflows == py.overflows
    assert c.frames == len(expect)


# -- the whole codec under ASan + UBSan --

DRIVER = r"""
/* Decodes a file of frames (u32 LE length, bytes) with every entry point of seg_wire and seg_cobs;
 * prints the verdict counts. Each frame is copied into a buffer of exactly its size, so ASan sees
 * any read past its end. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "seg_cobs.h"
#include "seg_wire.h"

static int fail(const char *what, unsigned long k) {
    fprintf(stderr, "frame %lu: %s\n", k, what);
    return 1;
}

static size_t reencode(const uint8_t *f, size_t n, const seg_msg_t *m, uint8_t *out, size_t cap) {
    switch (f[3]) {
    case SEG_SETPOINT:
        return seg_encode_setpoint(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns, &m->body.setpoint);
    case SEG_TELEMETRY:
        return seg_encode_telemetry(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns, &m->body.telemetry,
                                    m->samples);
    case SEG_CONFIG:
        return seg_encode_config(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns, &m->body.config);
    default:
        (void)n;
        return seg_encode_diagnostics(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns,
                                      &m->body.diagnostics, m->rejected);
    }
}

int main(int argc, char **argv) {
    FILE *fp;
    long size;
    uint8_t *all, *split_buf;
    size_t pos = 0, total;
    unsigned long k = 0;
    unsigned r;
    seg_counters_t counters;
    seg_rx_t rx;
    seg_splitter_t splitter;
    seg_sample_t *samples = malloc(sizeof(seg_sample_t) * SEG_MAX_TELEMETRY_SAMPLES);
    uint32_t *rejected = malloc(sizeof(uint32_t) * SEG_MAX_DIAGNOSTICS_COUNTERS);
    seg_sample_t few[3];
    uint32_t few_rejected[2];
    const size_t split_cap = SEG_COBS_MAX_ENCODED(65559u);
    if (argc != 2 || (fp = fopen(argv[1], "rb")) == NULL) return 2;
    fseek(fp, 0, SEEK_END);
    size = ftell(fp);
    fseek(fp, 0, SEEK_SET);
    total = (size_t)size;
    all = malloc(total);
    split_buf = malloc(split_cap);
    if (all == NULL || split_buf == NULL || samples == NULL || rejected == NULL) return 2;
    if (fread(all, 1, total, fp) != total) return 2;
    fclose(fp);
    memset(&counters, 0, sizeof counters);
    seg_rx_init(&rx, SEG_SETPOINT, 3, SEG_MODE_UC, 1);
    seg_splitter_init(&splitter, split_buf, split_cap);
    while (pos + 4u <= total) {
        size_t n = (size_t)all[pos] | ((size_t)all[pos + 1] << 8) | ((size_t)all[pos + 2] << 16) |
                   ((size_t)all[pos + 3] << 24);
        uint8_t *f, *enc, *dec, *again;
        size_t m, got = 0, used, done;
        seg_msg_t msg, small;
        seg_reason_t verdict;
        const uint8_t *piece;
        size_t piece_len;
        int seen = 0;
        pos += 4u;
        if (n > total - pos) return fail("truncated file", k);
        f = n ? malloc(n) : NULL;
        if (n) memcpy(f, all + pos, n);
        pos += n;
        memset(&msg, 0, sizeof msg);
        msg.samples = samples;
        msg.samples_cap = SEG_MAX_TELEMETRY_SAMPLES;
        msg.rejected = rejected;
        msg.rejected_cap = SEG_MAX_DIAGNOSTICS_COUNTERS;
        memset(&small, 0, sizeof small);
        small.samples = few;
        small.samples_cap = 3;
        small.rejected = few_rejected;
        small.rejected_cap = 2;
        verdict = seg_decode(f, n, &msg, &counters);
        if (seg_decode(f, n, &small, NULL) != verdict || seg_decode(f, n, NULL, NULL) != verdict)
            return fail("verdict depends on the storage", k);
        (void)seg_rx_feed(&rx, f, n, (k & 1u) ? NULL : &small);
        if (verdict == SEG_OK) {
            again = malloc(n);
            if (reencode(f, n, &msg, again, n) != n || memcmp(again, f, n) != 0) return fail("re-encoding differs", k);
            if (reencode(f, n, &msg, again, n - 1u) != 0) return fail("encoded into a buffer too small", k);
            free(again);
        }
        /* COBS round trip, exact-size buffers, and in place */
        enc = malloc(SEG_COBS_MAX_ENCODED(n));
        m = seg_cobs_encode(f, n, enc, SEG_COBS_MAX_ENCODED(n));
        if (m == 0 || memchr(enc, 0, m) != NULL) return fail("COBS encode", k);
        if (seg_cobs_encode(f, n, enc, m - 1u) != 0) return fail("COBS encoded into a buffer too small", k);
        m = seg_cobs_encode(f, n, enc, m);
        dec = n ? malloc(n) : NULL;
        if (seg_cobs_decode(enc, m, dec, n, &got) != SEG_COBS_OK || got != n || (n && memcmp(dec, f, n) != 0))
            return fail("COBS decode", k);
        if (seg_cobs_decode(enc, m, enc, m, &got) != SEG_COBS_OK || got != n || (n && memcmp(enc, f, n) != 0))
            return fail("COBS decode in place", k);
        if (n) (void)seg_cobs_decode(f, n, dec, n - 1u, &got); /* the raw bytes as COBS: any status */
        (void)seg_cobs_decode(f, n, NULL, 0, &got);
        /* the splitter, fed the encoded frame and a delimiter in 7-byte pieces */
        m = seg_cobs_encode(f, n, enc, SEG_COBS_MAX_ENCODED(n));
        enc = realloc(enc, m + 1u);
        enc[m] = 0u;
        for (done = 0; done < m + 1u; done += used) {
            size_t len = (m + 1u - done) < 7u ? (m + 1u - done) : 7u;
            used = seg_splitter_feed(&splitter, enc + done, len, &piece, &piece_len);
            if (piece != NULL) {
                seen++;
                if (piece_len != m || memcmp(piece, enc, m) != 0) return fail("splitter frame", k);
            }
        }
        if (seen != 1) return fail("splitter count", k);
        free(f);
        free(enc);
        free(dec);
        k++;
    }
    printf("ok %lu\n", (unsigned long)counters.accepted);
    for (r = 0; r < SEG_N_REASONS; r++) printf("%s %lu\n", seg_reason_name((int)r + 1), (unsigned long)counters.rejected[r]);
    printf("rx_ok %lu\n", (unsigned long)rx.counters.accepted);
    for (r = 0; r < SEG_N_REASONS; r++) {
        printf("rx_%s %lu\n", seg_reason_name((int)r + 1), (unsigned long)rx.counters.rejected[r]);
    }
    free(all);
    free(split_buf);
    free(samples);
    free(rejected);
    return 0;
}
"""


def test_codec_under_address_and_undefined_behaviour_sanitizers(tmp_path):
    driver = tmp_path / "seg_wire_driver.c"
    driver.write_text(DRIVER)
    exe = _firmware.build(["seg_wire.c", "seg_cobs.c", str(driver)], "seg_wire_driver", shared=False, sanitize=True)
    frames = _fuzz_frames(11, 15_000) + [b"", b"T", b"TN\x02", bytes(24), transport.encode_telemetry(
        3, 1, 1, 0, 0, 0, 0, np.zeros(1000, transport.TELEMETRY_DTYPE))]
    data = tmp_path / "frames.bin"
    data.write_bytes(b"".join(struct.pack("<I", len(f)) + f for f in frames))
    run = subprocess.run([str(exe), str(data)], capture_output=True, text=True, timeout=120,
                         env={"ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"})
    assert run.returncode == 0, run.stderr
    assert "runtime error" not in run.stderr and "Sanitizer" not in run.stderr, run.stderr
    counts = {name: int(n) for name, n in (line.split() for line in run.stdout.splitlines())}
    decoder = transport.Decoder(sequenced=False)
    rx = transport.Decoder(transport.SETPOINT, 3, check=_mode_check(transport.MODE_UC))
    for f in frames:
        decoder.feed(f)
        rx.feed(f)
    assert counts == {"ok": decoder.accepted, **decoder.counts, "rx_ok": rx.accepted,
                      **{f"rx_{k}": v for k, v in rx.counts.items()}}
