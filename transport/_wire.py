"""Wire format v3: fixed little-endian binary frames, CRC-32 checked (``docs/protocol.md``).

Every frame is a 20-byte header, a payload whose layout the message type fixes, and a CRC::

    offset size field
    0      2    magic b"TN" (0x54 0x4E)
    2      1    version (3)
    3      1    message type: 1 setpoint, 2 telemetry, 3 config, 4 diagnostics
    4      2    segment id (u16)
    6      2    payload length L [bytes] (u16)
    8      4    sequence number (u32), per sender and segment, +1 per frame, wraps
    12     8    timestamp [ns] (u64): the sender's monotonic clock (setpoint: when the
                coordinator sent it; telemetry: when the batch's last tick ran)
    20     L    payload
    20+L   4    CRC-32 (IEEE 802.3, as zlib.crc32) of bytes 0 .. 20+L-1

Payloads (all fields little-endian; f32 are IEEE 754 binary32; units SI except duty [%]):

* setpoint (12 B): mode u8 (1 u_c, 2 x_d), flags u8 (0), horizon [ticks] u16,
  value f32 (u_c [duty units] or x_d [rad]), u_ff f32 (the second channel [duty units], added
  to the duty past the reference model; 0 for the paper's law).
* telemetry (16 + 24 n B): first tick u32, count n u16, flags u16, last applied setpoint
  seq u32, tick it was applied at u32, then n samples of x, x_m, v_m, theta, u_c, duty (f32 each).
* config (68 B): op u8 (1 read, 2 write, 3 applied), reserved u8, watchdog [ms] u16, then
  gamma [1/(rad^2 s)], a1m [1/s^2], a2m [1/s], b_m, hold [s], u_c limit [duty units],
  duty min, duty max [%], theta min, theta max, then the adaptive law's gains
  (:class:`segment.AdaptiveGains` order) gamma_bias, gamma_lyapunov, normalization, sigma,
  split (0 or 1), bias_limit (f32 each).
* diagnostics (40 + 4 R B): ticks, missed ticks, watchdog trips, applied setpoints (u32 each),
  lateness p50, p99 and max [us], setpoint latency p50 and p99 [us] (f32, -1 when unknown),
  state u8 (0 waiting, 1 running, 2 safe), reserved u8, R u16, then R u32 rejection
  counters in :data:`REJECT_REASONS` order.

Versions 1 (a 12-byte header, setpoints as (t, x_d) samples, no timestamps) and 2 (an 8-byte
setpoint without u_ff, a 44-byte config without the law's gains) are retired: their frames are
rejected as an unsupported version. :class:`Decoder` is the receive path for
control loops: it never raises, drops every malformed frame, and counts why.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

import segment

MAGIC = b"TN"
VERSION = 3
SETPOINT, TELEMETRY, CONFIG, DIAGNOSTICS = 1, 2, 3, 4
MESSAGE_TYPES = {SETPOINT: "setpoint", TELEMETRY: "telemetry", CONFIG: "config", DIAGNOSTICS: "diagnostics"}
MODE_UC, MODE_XD = 1, 2
SETPOINT_MODES = {MODE_UC: "u_c", MODE_XD: "x_d"}
CONFIG_READ, CONFIG_WRITE, CONFIG_APPLIED = 1, 2, 3
STATE_WAITING, STATE_RUNNING, STATE_SAFE = 0, 1, 2

#: Telemetry flags (u16 bit mask).
FLAG_SAFE = 1  # the watchdog holds the segment in its safe state at the batch's last tick
FLAG_WATCHDOG_TRIPPED = 2  # the watchdog tripped during this batch
FLAG_SENSOR_FAULT = 4  # a sensor read failed in this batch (x repeats the last good reading)
FLAG_SETPOINT_REJECTED = 8  # a setpoint frame was rejected since the previous batch
TELEMETRY_FLAGS = FLAG_SAFE | FLAG_WATCHDOG_TRIPPED | FLAG_SENSOR_FAULT | FLAG_SETPOINT_REJECTED

#: Why a frame was dropped, in the order diagnostics carry the counters.
REJECT_REASONS = ("short", "magic", "version", "type", "length", "crc", "non_finite", "out_of_range",
                  "stale", "segment", "mode")

HEADER = struct.Struct("<2sBBHHIQ")
CRC = struct.Struct("<I")
_SETPOINT = struct.Struct("<BBHff")
_TELEMETRY_HEAD = struct.Struct("<IHHII")
_CONFIG = struct.Struct("<BBH16f")
_DIAGNOSTICS_HEAD = struct.Struct("<IIII5fBBH")
TELEMETRY_DTYPE = np.dtype([("x", "<f4"), ("x_m", "<f4"), ("v_m", "<f4"), ("theta", "<f4"), ("u_c", "<f4"),
                            ("duty", "<f4")])
#: Most ticks one telemetry frame carries (a 1 kHz loop batches 10 at 100 Hz).
MAX_TELEMETRY_SAMPLES = 1000
MAX_HORIZON_TICKS = 1000
#: Plausibility bounds a decoded value must lie in (the segment then applies its own limits).
UC_BOUND = 100.0  # duty units: u_c (and u_ff) beyond +/- 100 cannot be a setpoint (the valves span +/- 50)
ANGLE_BOUND = math.pi  # rad
CONFIG_FIELDS = ("gamma", "a1m", "a2m", "bm", "hold_s", "uc_limit", "duty_min", "duty_max", "theta_min", "theta_max")
#: The adaptive law's gains after them (v3), in :class:`segment.AdaptiveGains` order.
CONFIG_GAINS = ("gamma_bias", "gamma_lyapunov", "normalization", "sigma", "split", "bias_limit")
#: Every f32 of a config payload, in order.
CONFIG_FLOATS = CONFIG_FIELDS + CONFIG_GAINS
CONFIG_BOUNDS = {  # (low, high, low is inclusive)
    "gamma": (0.0, 1e5, True), "a1m": (0.0, 1e7, False), "a2m": (0.0, 1e5, False), "bm": (0.0, 1e5, False),
    "hold_s": (0.0, 10.0, True), "uc_limit": (0.0, 50.0, False), "duty_min": (0.0, 100.0, True),
    "duty_max": (0.0, 100.0, True), "theta_min": (-100.0, 100.0, True), "theta_max": (-100.0, 100.0, True),
    # the law's gains (``segment.CONFIG_BOUNDS`` says why these highs); split is 0 or 1 as well
    "gamma_bias": (0.0, 1e5, True), "gamma_lyapunov": (0.0, 1e5, True), "normalization": (0.0, 1e5, True),
    "sigma": (0.0, 1000.0, True), "split": (0.0, 1.0, True), "bias_limit": (0.0, 50.0, True),
}
#: The law's gains of a Config left out: the MIT rule's (``segment.law_gains("mit")``).
MIT_GAINS = segment.law_gains("mit")


class WireError(ValueError):
    """A frame that cannot be encoded or decoded; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, message: str, reason: str = "out_of_range"):
        super().__init__(message)
        self.reason = reason


class Setpoint(NamedTuple):
    """mode (:data:`MODE_UC` or :data:`MODE_XD`), horizon [ticks], value (u_c [duty units] or x_d [rad])
    and u_ff, the second channel [duty units] the segment adds to its duty past the reference model."""

    mode: int
    horizon_ticks: int
    value: float
    u_ff: float = 0.0


class Telemetry(NamedTuple):
    """A batch of consecutive ticks: ``samples`` is a structured array of :data:`TELEMETRY_DTYPE`."""

    first_tick: int
    flags: int
    last_setpoint_seq: int
    applied_tick: int
    samples: np.ndarray


class Config(NamedTuple):
    """A segment's run-time settings (SI, duty in %); ``op`` says read, write or applied.

    The law's gains (:data:`CONFIG_GAINS`, as :class:`segment.AdaptiveGains`) default to the
    MIT rule's (:data:`MIT_GAINS`)."""

    op: int
    watchdog_ms: int
    gamma: float
    a1m: float
    a2m: float
    bm: float
    hold_s: float
    uc_limit: float
    duty_min: float
    duty_max: float
    theta_min: float
    theta_max: float
    gamma_bias: float = MIT_GAINS["gamma_bias"]
    gamma_lyapunov: float = MIT_GAINS["gamma_lyapunov"]
    normalization: float = MIT_GAINS["normalization"]
    sigma: float = MIT_GAINS["sigma"]
    split: float = MIT_GAINS["split"]
    bias_limit: float = MIT_GAINS["bias_limit"]


class Diagnostics(NamedTuple):
    """A segment node's health: tick counts, lateness [us], setpoint latency [us], rejections."""

    ticks: int
    missed_ticks: int
    watchdog_trips: int
    applied_setpoints: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    setpoint_latency_p50_us: float
    setpoint_latency_p99_us: float
    state: int
    rejected: tuple


class Frame(NamedTuple):
    """A decoded frame: header fields and the typed ``body``."""

    type: int
    segment_id: int
    seq: int
    stamp_ns: int
    body: Setpoint | Telemetry | Config | Diagnostics


def _int(name: str, value, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= high:
        raise WireError(f"{name} must be an integer in 0..{high}, got {value!r}")
    return int(value)


def _frame(msg_type: int, segment_id, seq, stamp_ns, payload: bytes) -> bytes:
    if isinstance(seq, bool) or not isinstance(seq, int | np.integer):
        raise WireError(f"sequence number must be an integer, got {seq!r}")
    head = HEADER.pack(MAGIC, VERSION, msg_type, _int("segment id", segment_id, 0xFFFF), len(payload),
                       int(seq) & 0xFFFFFFFF, _int("timestamp", stamp_ns, 2**64 - 1))
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def _finite(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise WireError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise WireError(f"non-finite {name}", "non_finite")
    return value


def _check_setpoint(sp: Setpoint) -> Setpoint:
    if sp.mode not in SETPOINT_MODES:
        raise WireError(f"unknown setpoint mode {sp.mode!r}; modes are {SETPOINT_MODES}")
    if not 1 <= sp.horizon_ticks <= MAX_HORIZON_TICKS:
        raise WireError(f"setpoint horizon must be 1..{MAX_HORIZON_TICKS} ticks, got {sp.horizon_ticks}")
    bound, unit = (UC_BOUND, "duty units") if sp.mode == MODE_UC else (ANGLE_BOUND, "rad")
    if not abs(sp.value) <= bound:
        raise WireError(f"setpoint {SETPOINT_MODES[sp.mode]} = {sp.value:g} is outside +/- {bound:g} {unit}")
    if not abs(sp.u_ff) <= UC_BOUND:
        raise WireError(f"setpoint u_ff = {sp.u_ff:g} is outside +/- {UC_BOUND:g} duty units")
    return sp


def _f32(name: str, value) -> float:
    value = _finite(name, value)
    with np.errstate(over="ignore"):
        single = np.float32(value)
    if not math.isfinite(single):
        raise WireError(f"{name} {value!r} overflows float32", "non_finite")
    return float(single)


def encode_setpoint(segment_id: int, seq: int, stamp_ns: int, mode: int, horizon_ticks: int, value,
                    u_ff=0.0) -> bytes:
    """A setpoint frame (``u_ff``: the second channel [duty units], 0 for the paper's law);
    ``WireError`` for anything out of range or non-finite (a NaN never leaves)."""
    mode = _int("setpoint mode", mode, 0xFF)
    # Checked as the receiver will see them, rounded to float32 (float32(pi) is above pi).
    value, u_ff = _f32("setpoint value", value), _f32("setpoint u_ff", u_ff)
    sp = _check_setpoint(Setpoint(mode, _int("horizon", horizon_ticks, 0xFFFF), value, u_ff))
    return _frame(SETPOINT, segment_id, seq, stamp_ns, _SETPOINT.pack(sp.mode, 0, sp.horizon_ticks, sp.value, sp.u_ff))


def encode_telemetry(segment_id: int, seq: int, stamp_ns: int, first_tick: int, flags: int,
                     last_setpoint_seq: int, applied_tick: int, samples) -> bytes:
    """A telemetry frame of ``samples`` (a structured array of :data:`TELEMETRY_DTYPE`, or rows)."""
    try:
        if isinstance(samples, np.ndarray) and samples.dtype.names is not None:
            if samples.dtype.names != TELEMETRY_DTYPE.names:
                raise WireError(f"samples must have fields {TELEMETRY_DTYPE.names}, got {samples.dtype.names}")
            arr = samples.astype(TELEMETRY_DTYPE)
        else:
            arr = np.array([tuple(row) for row in samples], dtype=TELEMETRY_DTYPE)
    except (TypeError, ValueError, OverflowError) as exc:
        if isinstance(exc, WireError):
            raise
        raise WireError(f"samples do not fit the {TELEMETRY_DTYPE.names} layout: {exc}") from None
    if arr.ndim != 1 or not 1 <= arr.size <= MAX_TELEMETRY_SAMPLES:
        raise WireError(f"telemetry carries 1..{MAX_TELEMETRY_SAMPLES} samples in one dimension, got shape {arr.shape}")
    _check_samples(arr)
    flags = _int("telemetry flags", flags, 0xFFFF)
    if flags & ~TELEMETRY_FLAGS:
        raise WireError(f"unknown telemetry flags {flags:#x}")
    head = _TELEMETRY_HEAD.pack(_int("first tick", first_tick, 2**32 - 1), arr.size, flags,
                                int(last_setpoint_seq) & 0xFFFFFFFF, _int("applied tick", applied_tick, 2**32 - 1))
    return _frame(TELEMETRY, segment_id, seq, stamp_ns, head + arr.tobytes())


def _check_config(c: Config) -> Config:
    if c.op not in (CONFIG_READ, CONFIG_WRITE, CONFIG_APPLIED):
        raise WireError(f"unknown config op {c.op!r}")
    if c.op == CONFIG_READ:
        return c
    if not 1 <= c.watchdog_ms <= 60000:
        raise WireError(f"watchdog must be 1..60000 ms, got {c.watchdog_ms}")
    for name in CONFIG_FLOATS:
        value = getattr(c, name)
        if not math.isfinite(value):
            raise WireError(f"non-finite {name}", "non_finite")
        low, high, inclusive = CONFIG_BOUNDS[name]
        if not ((value >= low) if inclusive else (value > low)) or value > high:
            raise WireError(f"config {name} = {value:g} is outside {'[' if inclusive else '('}{low:g}, {high:g}]")
    if c.split not in (0.0, 1.0):
        raise WireError(f"config split = {c.split:g} must be 0 (one gain) or 1 (a gain per sign of u_c)")
    return c


def encode_config(segment_id: int, seq: int, stamp_ns: int, config: Config) -> bytes:
    """A config frame (a read request, a write request, or the applied settings)."""
    values = [_finite(name, getattr(config, name)) for name in CONFIG_FLOATS]
    config = _check_config(config._replace(**dict(zip(CONFIG_FLOATS, values))))
    payload = _CONFIG.pack(_int("config op", config.op, 0xFF), 0, _int("watchdog", config.watchdog_ms, 0xFFFF), *values)
    return _frame(CONFIG, segment_id, seq, stamp_ns, payload)


def reseal(body: bytes) -> bytes:
    """A frame from its bytes before the CRC (a header field rewritten), with the CRC appended."""
    return bytes(body) + CRC.pack(zlib.crc32(body))


def config_read_request(segment_id: int, seq: int = 0, stamp_ns: int = 0) -> bytes:
    """The frame that asks a segment for its settings."""
    return encode_config(segment_id, seq, stamp_ns, Config(CONFIG_READ, 0, *([0.0] * len(CONFIG_FLOATS))))


def encode_diagnostics(segment_id: int, seq: int, stamp_ns: int, diag: Diagnostics) -> bytes:
    """A diagnostics frame."""
    floats = [_finite(name, getattr(diag, name)) for name in
              ("lateness_p50_us", "lateness_p99_us", "lateness_max_us", "setpoint_latency_p50_us",
               "setpoint_latency_p99_us")]
    counts = [_int("rejection count", c, 2**32 - 1) for c in diag.rejected]
    head = _DIAGNOSTICS_HEAD.pack(*(_int(n, getattr(diag, n), 2**32 - 1) for n in
                                    ("ticks", "missed_ticks", "watchdog_trips", "applied_setpoints")),
                                  *floats, _int("state", diag.state, 2), 0, len(counts))
    return _frame(DIAGNOSTICS, segment_id, seq, stamp_ns, head + struct.pack(f"<{len(counts)}I", *counts))


def _check_samples(arr: np.ndarray) -> None:
    # One pass over all fields (every field is a float32): the common, valid case is cheap.
    flat = arr.view(np.float32).reshape(arr.size, len(TELEMETRY_DTYPE.names))
    if not np.isfinite(flat).all():
        bad = TELEMETRY_DTYPE.names[int(np.flatnonzero(~np.isfinite(flat).all(axis=0))[0])]
        raise WireError(f"non-finite {bad} in telemetry", "non_finite")
    duty = flat[:, -1]
    if duty.min() < 0.0 or duty.max() > 100.0:
        raise WireError("telemetry duty outside 0..100 %")


def _payload(msg_type: int, payload: bytes):
    n = len(payload)
    if msg_type == SETPOINT:
        if n != _SETPOINT.size:
            raise WireError(f"setpoint payload is {_SETPOINT.size} bytes, got {n}", "length")
        mode, flags, horizon, value, u_ff = _SETPOINT.unpack(payload)
        if flags:
            raise WireError(f"setpoint flags must be 0, got {flags:#x}")
        if not math.isfinite(value):
            raise WireError("non-finite setpoint value", "non_finite")
        if not math.isfinite(u_ff):
            raise WireError("non-finite setpoint u_ff", "non_finite")
        return _check_setpoint(Setpoint(mode, horizon, value, u_ff))
    if msg_type == TELEMETRY:
        if n < _TELEMETRY_HEAD.size:
            raise WireError(f"telemetry payload of {n} bytes is shorter than its {_TELEMETRY_HEAD.size}-byte head",
                            "length")
        first, count, flags, last_seq, applied = _TELEMETRY_HEAD.unpack_from(payload)
        if n != _TELEMETRY_HEAD.size + count * TELEMETRY_DTYPE.itemsize:
            raise WireError(f"telemetry payload of {n} bytes does not hold {count} samples", "length")
        if not 1 <= count <= MAX_TELEMETRY_SAMPLES:
            raise WireError(f"telemetry sample count {count} is outside 1..{MAX_TELEMETRY_SAMPLES}")
        if flags & ~TELEMETRY_FLAGS:
            raise WireError(f"unknown telemetry flags {flags:#x}")
        samples = np.frombuffer(payload, TELEMETRY_DTYPE, count, _TELEMETRY_HEAD.size).copy()
        _check_samples(samples)
        return Telemetry(first, flags, last_seq, applied, samples)
    if msg_type == CONFIG:
        if n != _CONFIG.size:
            raise WireError(f"config payload is {_CONFIG.size} bytes, got {n}", "length")
        op, reserved, watchdog, *values = _CONFIG.unpack(payload)
        if reserved:
            raise WireError(f"config reserved byte must be 0, got {reserved}")
        if not all(math.isfinite(v) for v in values):
            raise WireError("non-finite config value", "non_finite")
        return _check_config(Config(op, watchdog, *values))
    if n < _DIAGNOSTICS_HEAD.size:
        raise WireError(f"diagnostics payload of {n} bytes is shorter than its {_DIAGNOSTICS_HEAD.size}-byte head",
                        "length")
    *head, state, reserved, count = _DIAGNOSTICS_HEAD.unpack_from(payload)
    if n != _DIAGNOSTICS_HEAD.size + 4 * count:
        raise WireError(f"diagnostics payload of {n} bytes does not hold {count} counters", "length")
    if not all(math.isfinite(v) for v in head[4:]):
        raise WireError("non-finite diagnostics value", "non_finite")
    if state > STATE_SAFE or reserved:
        raise WireError(f"diagnostics state {state} / reserved {reserved} out of range")
    rejected = struct.unpack_from(f"<{count}I", payload, _DIAGNOSTICS_HEAD.size)
    return Diagnostics(*head, state, tuple(rejected))


def decode(data) -> Frame:
    """Decode one frame; raises :class:`WireError` naming the defect (``.reason`` says which kind)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"a frame is bytes, got {type(data).__name__}", "short")
    data = bytes(data)
    least = HEADER.size + CRC.size
    if len(data) < least:
        raise WireError(f"frame too short: {len(data)} bytes, need at least {least}", "short")
    magic, version, msg_type, segment_id, length, seq, stamp = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError(f"bad magic {magic!r}, expected {MAGIC!r}", "magic")
    if version != VERSION:
        raise WireError(f"unsupported wire version {version}, this build speaks {VERSION}", "version")
    if msg_type not in MESSAGE_TYPES:
        raise WireError(f"unknown message type {msg_type}", "type")
    if len(data) != least + length:
        raise WireError(f"frame length {len(data)} does not match its payload length {length} "
                        f"({least + length} bytes expected)", "length")
    (crc,) = CRC.unpack_from(data, len(data) - CRC.size)
    if crc != zlib.crc32(memoryview(data)[: -CRC.size]):
        raise WireError("CRC mismatch: frame corrupted in transit", "crc")
    body = _payload(msg_type, data[HEADER.size: HEADER.size + length])
    return Frame(msg_type, segment_id, seq, stamp, body)


def seq_newer(seq: int, last: int) -> bool:
    """Serial-number arithmetic (RFC 1982) on u32: ``seq`` comes after ``last`` (by less than 2**31)."""
    return 0 < ((seq - last) & 0xFFFFFFFF) < 0x80000000


class Decoder:
    """The receive path of a control loop: ``feed(data)`` returns a :class:`Frame` or ``None``.

    It never raises. A frame is dropped, and ``counts[reason]`` incremented, when it is
    malformed (any :class:`WireError` of :func:`decode`), is not of ``message_type``, is for
    another segment than ``segment_id`` (when given), or, with ``sequenced``, does not come
    after the last accepted sequence number (a stale, duplicated or replayed frame).
    :meth:`resync` accepts the next sequence number whatever it is (a new sender after
    the watchdog tripped). ``check(frame)`` may refuse a well-formed frame for the receiver's
    own reasons, returning ``(reason, message)``; it runs before the sequence number is taken,
    so a refused frame cannot make a later valid one look stale.
    """

    def __init__(self, message_type: int | None = None, segment_id: int | None = None, sequenced: bool = True,
                 check=None):
        self.message_type = message_type
        self.segment_id = segment_id
        self.sequenced = sequenced
        self.check = check
        self.counts: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.last_seq: dict[int, int] = {}
        self.last_error = ""
        #: The reason (:data:`REJECT_REASONS`) of the last frame dropped.
        self.last_reason = ""

    def reject(self, reason: str, message: str = "") -> None:
        self.counts[reason] += 1
        self.last_error = message or reason
        self.last_reason = reason

    def resync(self, segment_id: int | None = None) -> None:
        """Forget the last sequence number (of one segment, or of all)."""
        if segment_id is None:
            self.last_seq.clear()
        else:
            self.last_seq.pop(segment_id, None)

    def feed(self, data) -> Frame | None:
        try:
            frame = decode(data)
        except WireError as exc:
            self.reject(exc.reason, str(exc))
            return None
        except Exception as exc:  # noqa: BLE001 - a control loop must never see a decoder bug
            self.reject("length", f"undecodable frame: {exc!r}")
            return None
        if self.message_type is not None and frame.type != self.message_type:
            self.reject("type", f"expected a {MESSAGE_TYPES[self.message_type]} frame, got a {MESSAGE_TYPES[frame.type]}")
            return None
        if self.segment_id is not None and frame.segment_id != self.segment_id:
            self.reject("segment", f"frame for segment {frame.segment_id} on segment {self.segment_id}'s key")
            return None
        if self.check is not None:
            refused = self.check(frame)
            if refused is not None:
                self.reject(*refused)
                return None
        if self.sequenced:
            last = self.last_seq.get(frame.segment_id)
            if last is not None and not seq_newer(frame.seq, last):
                self.reject("stale", f"sequence number {frame.seq} does not follow {last}")
                return None
            self.last_seq[frame.segment_id] = frame.seq
        self.accepted += 1
        return frame

    def rejected_counts(self) -> tuple:
        return tuple(self.counts[r] for r in REJECT_REASONS)


def merge_counts(*counts: Mapping[str, int]) -> dict:
    """Sum rejection counters by reason."""
    total = dict.fromkeys(REJECT_REASONS, 0)
    for c in counts:
        for reason, n in c.items():
            total[reason] = total.get(reason, 0) + int(n)
    return total
