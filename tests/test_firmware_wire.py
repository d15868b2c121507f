"""The firmware's C99 wire codec (``segment/firmware/seg_wire.c``) against the Python reference.

Every hex vector, the encoders and the range bounds, a 100 000-frame C-vs-Python differential fuzz
(verdicts and fields), and the segment receiver's sequence rules against ``transport.Decoder``.
COBS, the UART splitter and the whole codec under ASan + UBSan: tests/test_firmware_cobs.py.
"""

import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import segment.firmware as _firmware
import transport
from tests.helpers import BELOW_PI_F32, PI_F32, fuzz_frames, mode_check, random_valid, reseal

fw = _firmware.wire

try:
    _firmware.compiler()
except _firmware.FirmwareBuildError as exc:  # pragma: no cover - every CI image has gcc
    pytest.skip(f"no C compiler: {exc}", allow_module_level=True)

VECTORS = Path(transport.__file__).with_name("vectors.txt")


def _f32_bits(value) -> int:
    return struct.unpack("<I", struct.pack("<f", value))[0]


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
        out.update(mode=b.mode, horizon=b.horizon_ticks, value=b.value, u_ff=b.u_ff)
    elif frame.type == transport.TELEMETRY:
        out.update(first_tick=b.first_tick, count=len(b.samples), flags=b.flags, last_setpoint_seq=b.last_setpoint_seq,
                   applied_tick=b.applied_tick, samples=b.samples.view(np.float32).reshape(-1, 6))
    elif frame.type == transport.CONFIG:
        out.update(op=b.op, watchdog_ms=b.watchdog_ms, **{name: getattr(b, name) for name in transport.CONFIG_FLOATS})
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
        return fw.encode_setpoint(*head, b.mode, b.horizon_ticks, b.value, b.u_ff)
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
    fw.encode_setpoint(*sp, transport.MODE_XD, 10, 0.0, -100.0)  # u_ff's bound, in either mode
    fw.encode_setpoint(*sp, transport.MODE_UC, 10, 0.0, 100.0)
    for mode, horizon, value, u_ff in ((transport.MODE_XD, 10, PI_F32, 0.0), (transport.MODE_UC, 10, 100.0001, 0.0),
                                       (3, 10, 0.0, 0.0), (0, 10, 0.0, 0.0), (1, 0, 0.0, 0.0), (1, 1001, 0.0, 0.0),
                                       (1, 10, math.nan, 0.0), (2, 10, math.inf, 0.0), (1, 10, 0.0, math.nan),
                                       (2, 10, 0.0, -math.inf), (1, 10, 0.0, 100.0001), (2, 10, 0.0, -100.0001)):
        with pytest.raises(ValueError, match="refused"):
            fw.encode_setpoint(*sp, mode, horizon, value, u_ff)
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
    fw.encode_config(*sp, *cfg._replace(gamma_bias=1e5, gamma_lyapunov=1e5, normalization=1e5, sigma=1000.0,
                                        split=1.0, bias_limit=50.0))
    fw.encode_config(*sp, *cfg._replace(op=transport.CONFIG_READ, split=0.5))  # nor split
    for bad in (cfg._replace(op=4), cfg._replace(watchdog_ms=0), cfg._replace(watchdog_ms=60001), cfg._replace(a1m=0.0),
                cfg._replace(uc_limit=50.5), cfg._replace(theta_min=-100.5), cfg._replace(gamma=math.nan),
                cfg._replace(op=transport.CONFIG_READ, hold_s=math.inf), cfg._replace(split=0.5),
                cfg._replace(split=2.0), cfg._replace(sigma=1000.5), cfg._replace(bias_limit=-1.0),
                cfg._replace(gamma_bias=math.inf), cfg._replace(op=transport.CONFIG_READ, normalization=math.nan)):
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
            frames.append(reseal(base))
        base = bytearray(transport.encode_setpoint(3, 1, 0, mode, 10, 0.0))
        for u_ff in _around(100.0) + _around(-100.0):  # u_ff's bound, the same in both modes
            base[28:32] = struct.pack("<f", u_ff)
            frames.append(reseal(base))
    tel = bytearray(transport.encode_telemetry(3, 1, 0, 0, 0, 0, 0, np.zeros(2, transport.TELEMETRY_DTYPE)))
    for value in _around(0.0) + _around(100.0):
        tel[36 + 24 + 20: 36 + 24 + 24] = struct.pack("<f", value)
        frames.append(reseal(tel))
    cfg = transport.Config(transport.CONFIG_WRITE, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)
    for op in (transport.CONFIG_WRITE, transport.CONFIG_APPLIED):
        base = bytearray(transport.encode_config(3, 0, 0, cfg._replace(op=op)))
        for k, name in enumerate(transport.CONFIG_FLOATS):
            low, high, _ = transport.CONFIG_BOUNDS[name]
            for value in _around(low) + _around(high) + ([0.5, 0.9999999, 1e-45] if name == "split" else []):
                frame = bytearray(base)
                frame[24 + 4 * k: 28 + 4 * k] = struct.pack("<f", value)
                frames.append(reseal(frame))
        for watchdog in (0, 1, 60000, 60001):
            frame = bytearray(base)
            frame[22:24] = struct.pack("<H", watchdog)
            frames.append(reseal(frame))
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


# -- random valid frames of every type, and their mutations (tests.helpers.fuzz_frames) --

FUZZ_EXAMPLES, FUZZ_FRAMES = 5, 20_000


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_fuzz_c_and_python_decoders_agree_on_100k_frames(seed):
    """5 examples x 20 000 frames: every verdict the same, every accepted frame's fields the same."""
    decoder = transport.Decoder(sequenced=False)
    counters = fw.Counters()
    seen = dict.fromkeys(fw.REASONS, 0)
    for frame in fuzz_frames(seed, FUZZ_FRAMES):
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
    frame = random_valid(np.random.default_rng(seed))
    assert _c_encode(transport.decode(frame)) == frame


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_u_ff_and_the_law_gains_round_trip_through_both_codecs(seed):
    """v3's new fields (random, often at their bounds): each encoder gives the other's bytes, each
    decoder the other's fields; a rejection is the same reason in both, and counted as it."""
    rng = np.random.default_rng(seed)
    edge = rng.random() < 0.3
    mode = int(rng.integers(1, 3))
    u_ff = float(rng.choice([100.0, -100.0, 0.0, -0.0])) if edge else float(rng.uniform(-100.0, 100.0))
    sp = transport.encode_setpoint(5, int(rng.integers(1, 2**32)), 7, mode, 10, 0.25, u_ff)
    gains = {}
    for name in transport.CONFIG_GAINS:
        low, high, _ = transport.CONFIG_BOUNDS[name]
        gains[name] = float(rng.choice([low, high])) if edge or name == "split" else float(rng.uniform(low, high))
    cfg = transport.Config(transport.CONFIG_APPLIED, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0,
                           **gains)
    for frame in (sp, transport.encode_config(5, 0, 7, cfg)):
        assert _c_encode(transport.decode(frame)) == frame
        verdict, fields = fw.decode(frame)
        assert verdict == "ok" and _comparable(fields) == _comparable(_py_fields(transport.decode(frame)))
    assert transport.decode(sp).body.u_ff == np.float32(u_ff)
    bad_u_ff = float(rng.choice([math.nan, math.inf, -math.inf, 100.00001, -150.0, 1e30]))
    bad_gain = transport.CONFIG_GAINS[int(rng.integers(len(transport.CONFIG_GAINS)))]
    high = transport.CONFIG_BOUNDS[bad_gain][1]
    bad_value = float(rng.choice([math.nan, -math.inf, -1.0, float(np.nextafter(np.float32(high), np.float32(2e5)))]))
    for frame, offset, value in ((sp, 28, bad_u_ff), (transport.encode_config(5, 0, 7, cfg),
                                                      24 + 4 * transport.CONFIG_FLOATS.index(bad_gain), bad_value)):
        frame = bytearray(frame)
        frame[offset:offset + 4] = struct.pack("<f", value)
        frame = reseal(frame)
        py, counters = transport.Decoder(sequenced=False), fw.Counters()
        expect = "non_finite" if not math.isfinite(value) else "out_of_range"
        assert _py_verdict(py, frame)[0] == expect and fw.decode(frame, counters)[0] == expect, (frame.hex(), value)
        assert tuple(counters.rejected) == py.rejected_counts() and py.counts[expect] == 1


# -- the receiving segment: sequence numbers --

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
    py = transport.Decoder(transport.SETPOINT, sid, check=mode_check(mode))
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
    for frame in fuzz_frames(7, 3000):
        assert rx.feed(frame) == _py_verdict(py, frame)[0]
    assert rx.counts == py.counts and rx.accepted == py.accepted > 50
