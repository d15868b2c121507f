"""ctypes binding of the firmware's wire codec (``segment/firmware/seg_wire.c``, ``seg_cobs.c``), for parity tests.

The C codec is what a segment MCU runs to speak wire format v3 (``docs/protocol.md``) and to frame
it with COBS on a UART. This module compiles it for the host (:func:`segment.firmware._build.build`,
cached) and wraps it: :func:`decode` gives ``(verdict, fields)`` with the verdict a name of
``transport.REJECT_REASONS`` or ``"ok"``; the encoders return frame bytes or raise ``ValueError``
when the C encoder refuses (it never emits what a receiver would reject); :class:`Rx` is the C
receiver of one segment (``seg_rx_t``), :class:`Splitter` the C UART splitter.
"""

from __future__ import annotations

import ctypes
import functools

import numpy as np

from . import _build

#: Verdict names by C reason code: 0 ok, then 1 + index in transport.REJECT_REASONS.
REASONS = ("ok", "short", "magic", "version", "type", "length", "crc", "non_finite", "out_of_range", "stale",
           "segment", "mode")
N_REASONS = len(REASONS) - 1
SAMPLE_FIELDS = ("x", "x_m", "v_m", "theta", "u_c", "duty")
#: The config payload's floats, in order: the settings, then (v3) the adaptive law's gains.
CONFIG_FLOATS = ("gamma", "a1m", "a2m", "bm", "hold_s", "uc_limit", "duty_min", "duty_max", "theta_min", "theta_max",
                 "gamma_bias", "gamma_lyapunov", "normalization", "sigma", "split", "bias_limit")
DIAGNOSTICS_FLOATS = ("lateness_p50_us", "lateness_p99_us", "lateness_max_us", "setpoint_latency_p50_us",
                      "setpoint_latency_p99_us")
MAX_SAMPLES = 1000
MAX_COUNTERS = 16373
_u8, _u16, _u32, _u64, _f32, _size = (ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_uint64,
                                      ctypes.c_float, ctypes.c_size_t)


class Header(ctypes.Structure):
    _fields_ = [("type", _u8), ("segment_id", _u16), ("length", _u16), ("seq", _u32), ("stamp_ns", _u64)]


class SetpointBody(ctypes.Structure):
    _fields_ = [("mode", _u8), ("horizon", _u16), ("value", _f32), ("u_ff", _f32)]


class Sample(ctypes.Structure):
    _fields_ = [(name, _f32) for name in SAMPLE_FIELDS]


class TelemetryBody(ctypes.Structure):
    _fields_ = [("first_tick", _u32), ("count", _u16), ("flags", _u16), ("last_setpoint_seq", _u32),
                ("applied_tick", _u32)]


class ConfigBody(ctypes.Structure):
    _fields_ = [("op", _u8), ("watchdog_ms", _u16), *((name, _f32) for name in CONFIG_FLOATS)]


class DiagnosticsBody(ctypes.Structure):
    _fields_ = [("ticks", _u32), ("missed_ticks", _u32), ("watchdog_trips", _u32), ("applied_setpoints", _u32),
                *((name, _f32) for name in DIAGNOSTICS_FLOATS), ("state", _u8), ("n_rejected", _u16)]


class Body(ctypes.Union):
    _fields_ = [("setpoint", SetpointBody), ("telemetry", TelemetryBody), ("config", ConfigBody),
                ("diagnostics", DiagnosticsBody)]


class Msg(ctypes.Structure):
    _fields_ = [("hdr", Header), ("body", Body), ("samples", ctypes.POINTER(Sample)), ("samples_cap", _size),
                ("rejected", ctypes.POINTER(_u32)), ("rejected_cap", _size)]


class Counters(ctypes.Structure):
    _fields_ = [("accepted", _u32), ("rejected", _u32 * N_REASONS)]


class RxState(ctypes.Structure):
    _fields_ = [("type", _u8), ("mode", _u8), ("sequenced", _u8), ("has_last", _u8), ("segment_id", _u16),
                ("last_seq", _u32), ("lost", _u32), ("counters", Counters)]


class SplitterState(ctypes.Structure):
    _fields_ = [("buf", ctypes.POINTER(_u8)), ("cap", _size), ("len", _size), ("discarding", _u8),
                ("complete", _u8), ("frames", _u32), ("overflows", _u32)]


_P = ctypes.POINTER
_BYTES = ctypes.c_char_p  # input buffers: a bytes object passed without a copy
_OUT = _P(_u8)
_SIGNATURES = {
    "seg_crc32": (_u32, [_BYTES, _size]),
    "seg_reason_name": (ctypes.c_char_p, [ctypes.c_int]),
    "seg_decode": (ctypes.c_int, [_BYTES, _size, _P(Msg), _P(Counters)]),
    "seg_encode_setpoint": (_size, [_OUT, _size, _u16, _u32, _u64, _P(SetpointBody)]),
    "seg_encode_telemetry": (_size, [_OUT, _size, _u16, _u32, _u64, _P(TelemetryBody), _P(Sample)]),
    "seg_encode_config": (_size, [_OUT, _size, _u16, _u32, _u64, _P(ConfigBody)]),
    "seg_encode_diagnostics": (_size, [_OUT, _size, _u16, _u32, _u64, _P(DiagnosticsBody), _P(_u32)]),
    "seg_seq_newer": (ctypes.c_int, [_u32, _u32]),
    "seg_rx_init": (None, [_P(RxState), _u8, _u16, _u8, _u8]),
    "seg_rx_resync": (None, [_P(RxState)]),
    "seg_rx_feed": (ctypes.c_int, [_P(RxState), _BYTES, _size, _P(Msg)]),
    "seg_cobs_encode": (_size, [_BYTES, _size, _OUT, _size]),
    "seg_cobs_decode": (ctypes.c_int, [_BYTES, _size, _OUT, _size, _P(_size)]),
    "seg_splitter_init": (None, [_P(SplitterState), _OUT, _size]),
    "seg_splitter_feed": (_size, [_P(SplitterState), _BYTES, _size, _P(_OUT), _P(_size)]),
}


@functools.cache
def lib() -> ctypes.CDLL:
    """The codec as a shared library (built once per source version; ``FirmwareBuildError`` without a compiler)."""
    dll = ctypes.CDLL(str(_build.build(["seg_wire.c", "seg_cobs.c"], "seg_wire")))
    for name, (restype, argtypes) in _SIGNATURES.items():
        fn = getattr(dll, name)
        fn.restype, fn.argtypes = restype, argtypes
    return dll


def crc32(data: bytes) -> int:
    """CRC-32 of ``data`` by the C codec (equals ``zlib.crc32``)."""
    data = bytes(data)
    return lib().seg_crc32(data, len(data))


def reason_name(code: int) -> str:
    return lib().seg_reason_name(code).decode()


class _Storage:
    """A :class:`Msg` with room for the most samples and counters a frame can carry."""

    def __init__(self, samples_cap: int = MAX_SAMPLES, rejected_cap: int = MAX_COUNTERS):
        self.samples = (Sample * max(1, samples_cap))()
        self.rejected = (_u32 * max(1, rejected_cap))()
        self.msg = Msg(samples=ctypes.cast(self.samples, _P(Sample)), samples_cap=samples_cap,
                       rejected=ctypes.cast(self.rejected, _P(_u32)), rejected_cap=rejected_cap)


def fields(msg: Msg, storage: _Storage | None = None) -> dict:
    """The decoded frame in ``msg`` as a dict (names as in ``transport/vectors.txt``; telemetry samples
    as a float32 ``(n, 6)`` array in :data:`SAMPLE_FIELDS` order, diagnostics counters as a tuple)."""
    h = msg.hdr
    out = dict(type=h.type, segment=h.segment_id, seq=h.seq, stamp_ns=h.stamp_ns)
    if h.type == 1:
        b = msg.body.setpoint
        out.update(mode=b.mode, horizon=b.horizon, value=b.value, u_ff=b.u_ff)
    elif h.type == 2:
        b = msg.body.telemetry
        out.update(first_tick=b.first_tick, count=b.count, flags=b.flags, last_setpoint_seq=b.last_setpoint_seq,
                   applied_tick=b.applied_tick)
        n = min(b.count, msg.samples_cap)
        raw = ctypes.string_at(msg.samples, ctypes.sizeof(Sample) * n) if n else b""
        out["samples"] = np.frombuffer(raw, np.float32).reshape(n, len(SAMPLE_FIELDS)).copy()
    elif h.type == 3:
        b = msg.body.config
        out.update(op=b.op, watchdog_ms=b.watchdog_ms, **{name: getattr(b, name) for name in CONFIG_FLOATS})
    else:
        b = msg.body.diagnostics
        out.update(ticks=b.ticks, missed_ticks=b.missed_ticks, watchdog_trips=b.watchdog_trips,
                   applied_setpoints=b.applied_setpoints, **{name: getattr(b, name) for name in DIAGNOSTICS_FLOATS},
                   state=b.state, reasons=b.n_rejected)
        n = min(b.n_rejected, msg.rejected_cap)
        out["rejected"] = tuple(msg.rejected[:n]) if n else ()
    return out


_STORAGE = None


def decode(data: bytes, counters: Counters | None = None) -> tuple[str, dict | None]:
    """``(verdict, fields)``: ``("ok", {...})`` or ``(reason, None)``, by ``seg_decode``."""
    global _STORAGE
    if _STORAGE is None:
        _STORAGE = _Storage()
    data = bytes(data)
    code = lib().seg_decode(data, len(data), ctypes.byref(_STORAGE.msg),
                            ctypes.byref(counters) if counters is not None else None)
    if code:
        return REASONS[code], None
    return "ok", fields(_STORAGE.msg)


def verdict(data: bytes) -> str:
    """Only the verdict of ``seg_decode`` (nothing copied out)."""
    data = bytes(data)
    return REASONS[lib().seg_decode(data, len(data), None, None)]


def _encoded(buf, n: int, what: str) -> bytes:
    if n == 0:
        raise ValueError(f"the C encoder refused the {what} (a field out of range or non-finite)")
    return bytes(buf[:n])


def encode_setpoint(segment_id: int, seq: int, stamp_ns: int, mode: int, horizon_ticks: int, value: float,
                    u_ff: float = 0.0) -> bytes:
    buf = (_u8 * 36)()
    n = lib().seg_encode_setpoint(buf, len(buf), segment_id, seq, stamp_ns,
                                  ctypes.byref(SetpointBody(mode, horizon_ticks, value, u_ff)))
    return _encoded(buf, n, "setpoint")


def encode_telemetry(segment_id: int, seq: int, stamp_ns: int, first_tick: int, flags: int, last_setpoint_seq: int,
                     applied_tick: int, samples) -> bytes:
    """``samples``: ``(n, 6)`` floats in :data:`SAMPLE_FIELDS` order, or a structured array of those fields."""
    arr = np.asarray(samples)
    if arr.dtype.names is not None:
        arr = np.stack([arr[name] for name in SAMPLE_FIELDS], axis=-1)
    arr = np.ascontiguousarray(arr, np.float32).reshape(-1, len(SAMPLE_FIELDS))
    count = len(arr)
    if not 1 <= count <= MAX_SAMPLES:
        raise ValueError(f"telemetry carries 1..{MAX_SAMPLES} samples, got {count}")
    rows = (Sample * count).from_buffer_copy(arr.tobytes())
    buf = (_u8 * (40 + 24 * count))()
    head = TelemetryBody(first_tick, count, flags, last_setpoint_seq, applied_tick)
    n = lib().seg_encode_telemetry(buf, len(buf), segment_id, seq, stamp_ns, ctypes.byref(head), rows)
    return _encoded(buf, n, "telemetry")


def encode_config(segment_id: int, seq: int, stamp_ns: int, op: int, watchdog_ms: int, *values: float) -> bytes:
    """``values``: the 16 floats of :data:`CONFIG_FLOATS`, so ``encode_config(sid, seq, stamp, *transport.Config)``."""
    if len(values) != len(CONFIG_FLOATS):
        raise ValueError(f"a config carries {len(CONFIG_FLOATS)} floats, got {len(values)}")
    buf = (_u8 * 92)()
    n = lib().seg_encode_config(buf, len(buf), segment_id, seq, stamp_ns, ctypes.byref(ConfigBody(op, watchdog_ms,
                                                                                                   *values)))
    return _encoded(buf, n, "config")


def encode_diagnostics(segment_id: int, seq: int, stamp_ns: int, ticks: int, missed_ticks: int, watchdog_trips: int,
                       applied_setpoints: int, lateness_p50_us: float, lateness_p99_us: float, lateness_max_us: float,
                       setpoint_latency_p50_us: float, setpoint_latency_p99_us: float, state: int, rejected) -> bytes:
    """Arguments in ``transport.Diagnostics`` order, so ``encode_diagnostics(sid, seq, stamp, *diag)``."""
    rejected = tuple(rejected)
    if len(rejected) > MAX_COUNTERS:
        raise ValueError(f"a diagnostics frame carries at most {MAX_COUNTERS} counters, got {len(rejected)}")
    counts = (_u32 * max(1, len(rejected)))(*rejected)
    body = DiagnosticsBody(ticks, missed_ticks, watchdog_trips, applied_setpoints, lateness_p50_us, lateness_p99_us,
                           lateness_max_us, setpoint_latency_p50_us, setpoint_latency_p99_us, state, len(rejected))
    buf = (_u8 * (64 + 4 * len(rejected)))()
    n = lib().seg_encode_diagnostics(buf, len(buf), segment_id, seq, stamp_ns, ctypes.byref(body), counts)
    return _encoded(buf, n, "diagnostics")


class Rx:
    """``seg_rx_t``: the receiver of one segment (``type`` 0 = any, ``mode`` 0 = not checked)."""

    def __init__(self, type: int, segment_id: int, mode: int = 0, sequenced: bool = True):
        self.state = RxState()
        self._storage = _Storage()
        lib().seg_rx_init(ctypes.byref(self.state), type, segment_id, mode, int(bool(sequenced)))

    def feed(self, data: bytes) -> str:
        """The verdict on ``data``; :meth:`last` then has the fields of an accepted frame."""
        data = bytes(data)
        return REASONS[lib().seg_rx_feed(ctypes.byref(self.state), data, len(data), ctypes.byref(self._storage.msg))]

    def last(self) -> dict:
        return fields(self._storage.msg)

    def resync(self) -> None:
        lib().seg_rx_resync(ctypes.byref(self.state))

    @property
    def last_seq(self) -> int | None:
        return self.state.last_seq if self.state.has_last else None

    @property
    def lost(self) -> int:
        return self.state.lost

    @property
    def accepted(self) -> int:
        return self.state.counters.accepted

    @property
    def counts(self) -> dict:
        return dict(zip(REASONS[1:], self.state.counters.rejected))


def cobs_encode(data: bytes) -> bytes:
    data = bytes(data)
    cap = len(data) + len(data) // 254 + 1
    buf = (_u8 * cap)()
    n = lib().seg_cobs_encode(data, len(data), buf, cap)
    if n == 0:
        raise RuntimeError("seg_cobs_encode: no room in SEG_COBS_MAX_ENCODED bytes")
    return bytes(buf[:n])


def cobs_decode(data: bytes, cap: int | None = None) -> bytes:
    """Decode one COBS frame; ``ValueError`` for input no encoder makes (or no room in ``cap`` bytes)."""
    data = bytes(data)
    cap = max(0, len(data) - 1) if cap is None else cap
    buf = (_u8 * max(1, cap))()
    out = _size()
    status = lib().seg_cobs_decode(data, len(data), buf, cap, ctypes.byref(out))
    if status:
        raise ValueError("invalid COBS data" if status == 1 else f"COBS data does not fit in {cap} bytes")
    return bytes(buf[:out.value])


class Splitter:
    """``seg_splitter_t`` over a buffer of ``cap`` bytes: :meth:`feed` returns the frames a chunk completes."""

    def __init__(self, cap: int):
        self.cap = cap
        self._buf = (_u8 * max(1, cap))()
        self.state = SplitterState()
        lib().seg_splitter_init(ctypes.byref(self.state), self._buf, cap)

    def feed(self, data: bytes) -> list[bytes]:
        data = bytes(data)
        frames, pos = [], 0
        frame, length = _OUT(), _size()
        while pos < len(data):
            used = lib().seg_splitter_feed(ctypes.byref(self.state), data[pos:], len(data) - pos, ctypes.byref(frame),
                                           ctypes.byref(length))
            pos += used
            if frame:
                frames.append(ctypes.string_at(frame, length.value))
        return frames

    @property
    def overflows(self) -> int:
        return self.state.overflows

    @property
    def frames(self) -> int:
        return self.state.frames
