"""A valve/sensor board on a serial line: :class:`SerialHardware` and the frame codec of both ends.

The host (this module, in the segment node's 1 kHz loop) and the board exchange small binary
frames. Every frame is COBS-encoded (so it contains no 0x00 byte) and followed by one 0x00
delimiter; a receiver splits the stream at 0x00, so it resynchronises at the next delimiter after
any corruption and an empty chunk (two 0x00 in a row) is ignored. Decoded, a frame is::

    offset   size  field
    0        1     type: 0x01 DUTY (host -> board), 0x02 SENSOR (board -> host), 0x03 SAFE (host -> board)
    1        4     tick, u32 little-endian: the embedded loop's tick [1 ms] modulo 2**32
    5        1     count n, u8: the number of segments in the payload (1..255; 0 for SAFE)
    6        s*n   payload, n values of s bytes, in the node's segment order:
                     DUTY   s = 2: u16 LE duty in units of 0.01 % (0..10000; 5000 = 50 %)
                     SENSOR s = 4: f32 LE (IEEE 754) bending angle [rad], finite
                     SAFE   s = 0: no payload (n = 0)
    6+s*n    2     CRC-16/CCITT-FALSE, u16 LE, over bytes 0 .. 5+s*n (poly 0x1021, init 0xFFFF,
                   not reflected, no final xor; check value 0x29B1 for b"123456789")

COBS (consistent overhead byte stuffing): the data is cut at each 0x00 into blocks; each block is
sent as one code byte (block length + 1) and the block's bytes, the 0x00 itself implied, except
after a code 0xFF, which carries 254 non-zero bytes and no implied 0x00. The encoder here is the
canonical one (no trailing empty block after a final 254-byte run); the decoder accepts both forms.
A frame is at most 1028 bytes decoded (SENSOR, n = 255) and :data:`MAX_ENCODED` bytes encoded.

Worked example, ``encode_frame(FRAME_DUTY, 0x01020304, [50, 12.34])`` (tick 16909060, two
valves at 50 % and 12.34 %)::

    decoded  01 04 03 02 01 02 88 13 d2 04 2f ca     (type, tick, n, 5000, 1234, CRC 0xca2f)
    on wire  0d 01 04 03 02 01 02 88 13 d2 04 2f ca 00

The exchange, one round per tick ``k`` of the loop:

* host -> board, DUTY(k, duty): apply the duties and hold them until the next DUTY or SAFE.
* board -> host, SENSOR(k, angles): sent after each DUTY (and SAFE) frame, echoing that frame's
  tick; a board may also send SENSOR periodically, with the tick of the last host frame it got.
  The host uses a reading only while its tick is at most ``max_age_ticks`` behind the tick the
  loop asks for, so a board that stops answering yields NaN (the laws then hold theta).
* host -> board, SAFE(tick of the last DUTY, n = 0): every valve to 50 % (no net bending moment),
  held until the next DUTY. Sent by :meth:`SerialHardware.safe_state` and on close. A board should
  also go to this state by itself when no DUTY has arrived for a few ticks (the host may be dead).

A receiver drops, and never acts on, a frame that fails any check (its reason in brackets, as
counted in :attr:`SerialHardware.errors` and carried by :class:`FrameError`): bad COBS [cobs],
shorter than the 8 bytes of an empty frame [short], wrong CRC [crc], unknown type [type], a count
that does not fit the frame [count], a length that does not match the count [length], a duty above
100 % [range], a non-finite angle [nonfinite]. The host also counts: a well-formed frame of the
wrong direction, e.g. its own DUTY echoed back [unexpected]; a SENSOR frame for another number of
segments [count]; more than :data:`MAX_ENCODED` bytes without a delimiter [overflow]; failed port
reads [read] and writes [write]; use after close [closed].
"""

from __future__ import annotations

import binascii
import math
import operator
import os
import struct

import numpy as np

__all__ = [
    "FRAME_DUTY", "FRAME_SENSOR", "FRAME_SAFE", "MAX_SEGMENTS", "MAX_ENCODED", "SAFE_DUTY",
    "FrameError", "FrameSplitter", "SerialHardware",
    "cobs_encode", "cobs_decode", "crc16_ccitt", "encode_frame", "decode_frame",
]

FRAME_DUTY = 0x01
FRAME_SENSOR = 0x02
FRAME_SAFE = 0x03
MAX_SEGMENTS = 255
SAFE_DUTY = 50.0  # [%] both chambers at the same pressure
DUTY_STEPS_PER_PERCENT = 100  # wire unit 0.01 %
_HEADER = struct.Struct("<BIB")  # type, tick, n
_CRC = struct.Struct("<H")
_EMPTY_LEN = _HEADER.size + _CRC.size
_VALUE_SIZE = {FRAME_DUTY: 2, FRAME_SENSOR: 4, FRAME_SAFE: 0}
_VALUE_DTYPE = {FRAME_DUTY: np.dtype("<u2"), FRAME_SENSOR: np.dtype("<f4")}
_MAX_DECODED = _EMPTY_LEN + 4 * MAX_SEGMENTS
MAX_ENCODED = _MAX_DECODED + math.ceil(_MAX_DECODED / 254)  # COBS adds at most one byte per 254
_TICK_MOD = 2**32
# Only for ports without a file descriptor: frames are written with os.write on the port's
# non-blocking fd, because pyserial's write spins forever on a full buffer with write_timeout=0
# and, with a timeout, raises after writing everything when the call straddles its deadline
# (any GIL wait does), so its exception says nothing about what reached the line.
_WRITE_TIMEOUT_S = 0.0005


class FrameError(ValueError):
    """A frame that cannot be decoded; :attr:`reason` is the short key it is counted under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, not reflected, no final xor)."""
    return binascii.crc_hqx(data, 0xFFFF)  # crc_hqx is this CRC with the init passed in


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``: the result has no 0x00 byte and is at most ``len(data) // 254 + 1`` bytes longer."""
    out = bytearray()
    parts = bytes(data).split(b"\x00")
    for i, part in enumerate(parts):
        full_run = False
        while len(part) >= 254:
            out += b"\xff" + part[:254]
            part, full_run = part[254:], True
        if not (full_run and not part and i == len(parts) - 1):  # canonical: no empty block after a final run
            out += bytes([len(part) + 1]) + part
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raises :class:`FrameError` (reason ``cobs``) for input no encoder makes."""
    data = bytes(data)
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n or 0 in data[i + 1:end]:
            raise FrameError("cobs", f"invalid code byte {code:#04x} at offset {i} of {n}")
        out += data[i + 1:end]
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(kind: int, tick: int, payload_values=()) -> bytes:
    """One frame, COBS-encoded and with its 0x00 delimiter, ready to write to the line.

    ``kind`` is :data:`FRAME_DUTY` (values: duty [%], 0..100, sent rounded to 0.01 %),
    :data:`FRAME_SENSOR` (values: angles [rad], finite, sent as f32) or :data:`FRAME_SAFE`
    (no values); ``tick`` is 0 .. 2**32 - 1. Raises ``ValueError`` for anything else.
    """
    if kind not in _VALUE_SIZE:
        raise ValueError(f"unknown frame kind {kind!r}; expected FRAME_DUTY, FRAME_SENSOR or FRAME_SAFE")
    tick = operator.index(tick)
    if not 0 <= tick < _TICK_MOD:
        raise ValueError(f"tick {tick} outside the u32 range 0 .. 2**32 - 1")
    values = np.asarray(payload_values, dtype=np.float64)
    if values.ndim != 1:
        raise ValueError(f"payload_values must be one-dimensional, got shape {values.shape}")
    n = values.size
    if kind == FRAME_SAFE:
        if n:
            raise ValueError(f"a SAFE frame carries no values, got {n}")
        payload = b""
    else:
        if not 1 <= n <= MAX_SEGMENTS:
            raise ValueError(f"a frame carries 1..{MAX_SEGMENTS} values, got {n}")
        if not np.isfinite(values).all():
            raise ValueError(f"non-finite value in {values}")
        if kind == FRAME_DUTY:
            if values.min() < 0.0 or values.max() > 100.0:
                raise ValueError(f"duty outside 0..100 %: {values}")
            payload = np.rint(values * DUTY_STEPS_PER_PERCENT).astype("<u2").tobytes()
        else:
            with np.errstate(over="ignore"):  # reported below as a ValueError
                wire = values.astype("<f4")
            if not np.isfinite(wire).all():
                raise ValueError(f"angle beyond the f32 range: {values}")
            payload = wire.tobytes()
    body = _HEADER.pack(kind, tick, n) + payload
    return cobs_encode(body + _CRC.pack(crc16_ccitt(body))) + b"\x00"


def decode_frame(data: bytes) -> tuple[int, int, np.ndarray]:
    """Decode one COBS-encoded frame (its trailing 0x00 delimiter optional) into ``(kind, tick, values)``.

    ``values`` is float64 ``(n,)``: duty [%] for DUTY, angles [rad] for SENSOR, empty for SAFE.
    Raises :class:`FrameError` (a ``ValueError``) whose ``reason`` says which check failed.
    """
    data = bytes(data)
    if data.endswith(b"\x00"):
        data = data[:-1]
    raw = cobs_decode(data)
    if len(raw) < _EMPTY_LEN:
        raise FrameError("short", f"{len(raw)} bytes, a frame has at least {_EMPTY_LEN}")
    body, (crc,) = raw[:-_CRC.size], _CRC.unpack(raw[-_CRC.size:])
    if crc16_ccitt(body) != crc:
        raise FrameError("crc", f"CRC {crc:#06x} in the frame, {crc16_ccitt(body):#06x} computed")
    kind, tick, n = _HEADER.unpack_from(body)
    if kind not in _VALUE_SIZE:
        raise FrameError("type", f"unknown frame type {kind:#04x}")
    if (kind == FRAME_SAFE) != (n == 0):
        raise FrameError("count", f"count {n} for frame type {kind:#04x}")
    payload = body[_HEADER.size:]
    if len(payload) != n * _VALUE_SIZE[kind]:
        raise FrameError("length", f"{len(payload)} payload bytes for count {n} of type {kind:#04x}")
    if kind == FRAME_SAFE:
        return kind, tick, np.zeros(0)
    values = np.frombuffer(payload, dtype=_VALUE_DTYPE[kind]).astype(np.float64)
    if kind == FRAME_DUTY:
        if values.max() > 100 * DUTY_STEPS_PER_PERCENT:
            raise FrameError("range", f"duty above 10000 (100 %): {values.max():.0f}")
        values /= DUTY_STEPS_PER_PERCENT
    elif not np.isfinite(values).all():
        raise FrameError("nonfinite", f"non-finite angle in {values}")
    return kind, tick, values


class FrameSplitter:
    """Cut a byte stream into encoded frames at the 0x00 delimiters, across reads of any size.

    :meth:`feed` returns the complete frames (without delimiter; empty ones skipped) and keeps a
    partial one for the next call. More than :data:`MAX_ENCODED` bytes without a delimiter cannot
    be a frame: they are dropped up to the next delimiter and counted in :attr:`overflows`.
    """

    def __init__(self, max_encoded: int | None = None):
        self.max_encoded = MAX_ENCODED if max_encoded is None else int(max_encoded)
        self._buffer = bytearray()
        self._discarding = False
        self.overflows = 0

    def feed(self, data: bytes) -> list[bytes]:
        """The frames completed by ``data``, oldest first."""
        self._buffer += data
        *chunks, rest = self._buffer.split(b"\x00")
        frames = []
        for chunk in chunks:
            if self._discarding:
                self._discarding = False  # the tail of an overflowed run, not a frame
            elif len(chunk) > self.max_encoded:  # one that completed within a single read
                self.overflows += 1
            elif chunk:
                frames.append(bytes(chunk))
        if len(rest) > self.max_encoded:
            self.overflows += not self._discarding  # one long run of junk is one overflow
            rest, self._discarding = b"", True  # bounded memory; resync at the next delimiter
        self._buffer = bytearray(rest)
        return frames


class SerialHardware:
    """The :class:`segment.embedded.HardwareAdapter` of a valve/sensor board on a serial line.

    Speaks the protocol of this module (:mod:`segment.embedded._serial`, one DUTY frame per tick, the board
    answering SENSOR). Nothing blocks: :meth:`read_sensor` takes the bytes already received and
    :meth:`write_duty` writes what the output buffer takes and counts a frame it cannot take in
    full (the next frame then starts with a delimiter, so the board drops the cut one). Nothing from the
    wire raises: bad frames and failed port I/O are counted in :attr:`errors` (reason -> count,
    reasons in the module docstring) and read as NaN. Not thread-safe: one loop owns it.

    ``port`` is the device (``/dev/ttyACM0``), opened exclusively; ``n_segments`` (1..255) the
    segments the board drives, in the loop's order; ``baudrate`` [bit/s]; ``max_age_ticks`` (>= 0)
    how many ticks a reading may lag the tick asked for before it reads as NaN.
    Requires pyserial (imported here, so :mod:`segment` imports without it).
    """

    def __init__(self, port: str, n_segments: int, baudrate: int = 1_000_000, max_age_ticks: int = 5):
        if not isinstance(port, str) or not port:
            raise ValueError(f"port must be a non-empty device path, got {port!r}")
        for name, value, low, high in (("n_segments", n_segments, 1, MAX_SEGMENTS),
                                       ("baudrate", baudrate, 1, None),
                                       ("max_age_ticks", max_age_ticks, 0, None)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) \
                    or value < low or (high is not None and value > high):
                bounds = f"{low}..{high}" if high is not None else f">= {low}"
                raise ValueError(f"{name} must be an integer {bounds}, got {value!r}")
        self.n_segments = int(n_segments)
        self.max_age_ticks = int(max_age_ticks)
        self.errors: dict[str, int] = {}
        self.stale_reads = 0  # reads that found no reading fresh enough (NaN returned)
        self.bytes_received = 0  # everything read from the line, frames or not: is the board talking at all
        self._splitter = FrameSplitter()
        self._angles: np.ndarray | None = None
        self._angles_tick = 0
        self._last_tick = 0
        # The first frame, and the one after a failed write, starts with a delimiter: the board
        # then drops whatever partial frame it holds instead of merging it into this one.
        self._resync = True

        import serial

        self._serial_errors = (OSError, serial.SerialException)
        try:
            # exclusive: a second process writing DUTY frames to the same valves would interleave them
            self._port = serial.Serial(port, baudrate=int(baudrate), timeout=0, write_timeout=_WRITE_TIMEOUT_S,
                                       exclusive=True)
        except self._serial_errors as exc:
            err = OSError(f"cannot open serial port {port!r}: {exc}")
            err.errno = getattr(exc, "errno", None)  # ENOENT, EACCES, EAGAIN (locked by another process)
            raise err from exc
        try:
            self._fd = self._port.fileno()
            os.set_blocking(self._fd, False)  # pyserial opens it so; the loop must never wait on a write
        except (AttributeError, *self._serial_errors):
            self._fd = None
        self.port = port
        self._port.reset_input_buffer()  # readings from before we opened answer nobody's tick
        self._open = True

    def _count(self, reason: str) -> None:
        self.errors[reason] = self.errors.get(reason, 0) + 1

    @property
    def reading_tick(self) -> int | None:
        """The tick [1 ms, modulo 2**32] of the newest valid SENSOR frame received, None before the first."""
        return None if self._angles is None else self._angles_tick

    def read_sensor(self, tick: int) -> np.ndarray:
        """The newest angles [rad] ``(n_segments,)`` float64, or all NaN if none is at most ``max_age_ticks`` old.

        Age is ``tick`` minus the tick in the SENSOR frame, modulo 2**32; a reading from a tick
        after ``tick`` (a restarted loop or board) is not fresh either.
        """
        tick = operator.index(tick)
        if self._open:
            self._receive()
        if self._angles is not None and (tick - self._angles_tick) % _TICK_MOD <= self.max_age_ticks:
            return self._angles.copy()
        self.stale_reads += 1
        return np.full(self.n_segments, np.nan)

    def _receive(self) -> None:
        try:
            waiting = self._port.in_waiting
            data = self._port.read(waiting) if waiting else b""
        except self._serial_errors:
            self._count("read")
            return
        self.bytes_received += len(data)
        overflows = self._splitter.overflows
        for chunk in self._splitter.feed(data):
            try:
                kind, frame_tick, values = decode_frame(chunk)
            except FrameError as exc:
                self._count(exc.reason)
                continue
            if kind != FRAME_SENSOR:
                self._count("unexpected")
            elif values.size != self.n_segments:
                self._count("count")
            else:
                # arrival order, not tick order: the line delivers in order, and a board restart
                # (ticks going back) should not freeze the readings on its last old tick
                self._angles, self._angles_tick = values, frame_tick
        for _ in range(self._splitter.overflows - overflows):
            self._count("overflow")

    def write_duty(self, tick: int, duty: np.ndarray) -> None:
        """Send the duty [%] ``(n_segments,)`` of tick ``tick``, clamped to 0..100 (NaN sent as 50 %)."""
        tick = operator.index(tick)
        duty = np.asarray(duty, dtype=np.float64)
        if duty.shape != (self.n_segments,):
            raise ValueError(f"duty must have shape ({self.n_segments},), got {duty.shape}")
        duty = np.clip(np.where(np.isnan(duty), SAFE_DUTY, duty), 0.0, 100.0)
        self._last_tick = tick % _TICK_MOD
        self._send(encode_frame(FRAME_DUTY, self._last_tick, duty))

    def safe_state(self) -> None:
        """Send SAFE: the board puts every valve at 50 % duty and holds it until the next DUTY."""
        self._send(encode_frame(FRAME_SAFE, self._last_tick))

    def _send(self, frame: bytes) -> None:
        if not self._open:
            self._count("closed")
            return
        if self._resync:
            frame = b"\x00" + frame
        try:
            written = os.write(self._fd, frame) if self._fd is not None else self._port.write(frame)
        except self._serial_errors:  # BlockingIOError (buffer full, the line is stalled), EIO (gone)
            written = None
        self._resync = written != len(frame)
        if self._resync:
            self._count("write")

    def close(self) -> None:
        """Send SAFE and close the port; later calls do nothing."""
        if not self._open:
            return
        try:
            self.safe_state()
        finally:
            self._open = False
            self._port.close()

    def __enter__(self) -> SerialHardware:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self._open else "closed"
        return f"SerialHardware({self.port!r}, n_segments={self.n_segments}, {state}, errors={self.errors})"
