"""Wire format of setpoint and telemetry frames (little-endian, CRC-32 checked).

Frame layout::

    offset size field
    0      2    magic b"TN"
    2      1    version (1)
    3      1    kind: 1 setpoint, 2 telemetry
    4      2    segment id (u16)
    6      4    sequence number (u32), per publisher, wraps
    10     2    sample count n (u16)
    12     ...  n samples (layout by kind, below)
    end-4  4    CRC-32 (zlib) of every byte before it

    setpoint sample  (12 B): t [s] f64, x_desired [rad] f32
    telemetry sample (20 B): tick u32, x [rad] f32, x_m [rad] f32, theta [-] f32, duty [%] f32

Telemetry is batched (several 1 kHz ticks per frame): one message per tick costs
more than the loop itself on a shared link. Units are SI as everywhere inside.
Decoding never returns a partial frame: any defect raises :class:`WireError`.
"""

from __future__ import annotations

import struct
import zlib
from typing import NamedTuple

import numpy as np

MAGIC = b"TN"
VERSION = 1
KIND_SETPOINT = 1
KIND_TELEMETRY = 2
_HEADER = struct.Struct("<2sBBHIH")
_CRC = struct.Struct("<I")
SETPOINT_DTYPE = np.dtype([("t", "<f8"), ("x_desired", "<f4")])
TELEMETRY_DTYPE = np.dtype([("tick", "<u4"), ("x", "<f4"), ("x_m", "<f4"), ("theta", "<f4"), ("duty", "<f4")])
_DTYPES = {KIND_SETPOINT: SETPOINT_DTYPE, KIND_TELEMETRY: TELEMETRY_DTYPE}
MAX_SAMPLES = 0xFFFF


class WireError(ValueError):
    """A frame that cannot be decoded; the message says why."""


class Frame(NamedTuple):
    """A decoded frame: ``kind``, ``segment_id``, ``seq`` and ``samples`` (a structured array)."""

    kind: int
    segment_id: int
    seq: int
    samples: np.ndarray


def _check_int(name: str, value, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= high:
        raise WireError(f"{name} must be an integer in 0..{high}, got {value!r}")
    return int(value)


def encode(kind: int, segment_id: int, seq: int, samples) -> bytes:
    """Encode ``samples``: a 1-D structured array of the kind's dtype, or a list of tuples.

    ``seq`` wraps modulo 2**32. Raises ``WireError`` for an unknown kind, ids that are
    not integers in range, samples of the wrong layout, too many samples, or
    non-finite values: a NaN never leaves the process.
    """
    dtype = _DTYPES.get(kind) if isinstance(kind, int | np.integer) else None
    if dtype is None:
        raise WireError(f"unknown frame kind {kind!r}")
    segment_id = _check_int("segment id", segment_id, 0xFFFF)
    if isinstance(seq, bool) or not isinstance(seq, int | np.integer):
        raise WireError(f"sequence number must be an integer, got {seq!r}")
    try:
        if isinstance(samples, np.ndarray):
            if samples.dtype.names != dtype.names:
                raise WireError(f"samples must have fields {dtype.names}, got {samples.dtype.names}")
            arr = samples.astype(dtype)
        else:
            arr = np.array([tuple(row) for row in samples], dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"samples do not fit the {dtype.names} layout: {exc}") from None
    if arr.ndim != 1:
        raise WireError(f"samples must be one-dimensional, got shape {arr.shape}")
    if arr.size > MAX_SAMPLES:
        raise WireError(f"{arr.size} samples exceed the frame limit of {MAX_SAMPLES}")
    _check_finite(arr)
    body = _HEADER.pack(MAGIC, VERSION, int(kind), segment_id, int(seq) & 0xFFFFFFFF, arr.size) + arr.tobytes()
    return body + _CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Frame:
    """Decode one frame; raises :class:`WireError` naming the defect."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"a frame is bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < _HEADER.size + _CRC.size:
        raise WireError(f"frame too short: {len(data)} bytes, need at least {_HEADER.size + _CRC.size}")
    magic, version, kind, segment_id, seq, count = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireError(f"unsupported wire version {version}, this build speaks {VERSION}")
    dtype = _DTYPES.get(kind)
    if dtype is None:
        raise WireError(f"unknown frame kind {kind}")
    expected = _HEADER.size + count * dtype.itemsize + _CRC.size
    if len(data) != expected:
        raise WireError(f"frame length {len(data)} does not match {count} samples ({expected} bytes expected)")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if crc != zlib.crc32(data[: -_CRC.size]):
        raise WireError("CRC mismatch: frame corrupted in transit")
    samples = np.frombuffer(data, dtype=dtype, count=count, offset=_HEADER.size).copy()
    _check_finite(samples)
    return Frame(kind, segment_id, seq, samples)


def _check_finite(arr: np.ndarray) -> None:
    for name in arr.dtype.names:
        if arr.dtype[name].kind == "f" and not np.all(np.isfinite(arr[name])):
            raise WireError(f"non-finite {name} in frame")
