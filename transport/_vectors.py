"""Hex test vectors of wire format v3, for other implementations (C firmware, Rust) to check against.

``transport/vectors.txt`` is generated from this module (``python -m transport._vectors >
transport/vectors.txt``) and a test proves the file and the encoder agree. One vector per line::

    <name> <expect> <hex> [field=value ...]

``expect`` is ``ok`` (the frame decodes to the listed fields) or the reason a decoder must
reject it with (one of :data:`transport.REJECT_REASONS`). Floats are written with ``repr``
of the float32 value the frame carries. Lines starting with ``#`` are comments.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from . import _wire as w

HEADER_LINE = "# tentacle wire format v3 test vectors: <name> <expect> <hex> [field=value ...]\n"


def _f32(value) -> str:
    return repr(float(np.float32(value)))


def _recrc(frame: bytes) -> bytes:
    body = frame[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def _patch(frame: bytes, offset: int, data: bytes, fix_crc: bool = True) -> bytes:
    patched = frame[:offset] + data + frame[offset + len(data):]
    return _recrc(patched) if fix_crc else patched


def vectors() -> list:
    """``(name, expect, frame bytes, fields)`` for every vector."""
    out = []
    sp = w.encode_setpoint(3, 41, 1_000_000_123, w.MODE_UC, 10, 12.5, -2.25)
    out.append(("setpoint_uc", "ok", sp, dict(type=1, segment=3, seq=41, stamp_ns=1_000_000_123, mode=1, horizon=10,
                                              value=_f32(12.5), u_ff=_f32(-2.25))))
    xd = w.encode_setpoint(0xFFFF, 0xFFFFFFFF, 2**64 - 1, w.MODE_XD, 1000, -0.5, 100.0)
    out.append(("setpoint_xd_extremes", "ok", xd, dict(type=1, segment=65535, seq=4294967295,
                                                       stamp_ns=2**64 - 1, mode=2, horizon=1000, value=_f32(-0.5),
                                                       u_ff=_f32(100.0))))
    rows = np.array([(0.1, 0.11, -0.2, 1.0, 5.0, 55.0), (0.12, 0.115, -0.1, 1.01, 5.0, 55.05)], w.TELEMETRY_DTYPE)
    tel = w.encode_telemetry(7, 9, 5_000_000, 120, w.FLAG_SENSOR_FAULT, 41, 115, rows)
    fields = dict(type=2, segment=7, seq=9, stamp_ns=5_000_000, first_tick=120, count=2, flags=4, last_setpoint_seq=41,
                  applied_tick=115)
    for j, row in enumerate(rows):
        fields.update({f"{name}{j}": _f32(row[name]) for name in w.TELEMETRY_DTYPE.names})
    out.append(("telemetry_two_ticks", "ok", tel, fields))
    # the combined law (segment.law_gains("combined")) with a Lyapunov gain as well: every gain non-zero
    cfg = w.Config(w.CONFIG_WRITE, 100, 16.41, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0,
                   500.0, 1.0, 4.0, 0.1, 1.0, 6.0)
    out.append(("config_write", "ok", w.encode_config(2, 0, 0, cfg),
                dict(type=3, segment=2, op=2, watchdog_ms=100, **{k: _f32(getattr(cfg, k)) for k in w.CONFIG_FLOATS})))
    out.append(("config_read", "ok", w.config_read_request(2), dict(type=3, segment=2, op=1)))
    diag = w.Diagnostics(1000, 2, 1, 100, 45.0, 310.5, 900.0, 800.0, 1900.0, w.STATE_RUNNING,
                         tuple(range(len(w.REJECT_REASONS))))
    out.append(("diagnostics", "ok", w.encode_diagnostics(4, 3, 77, diag),
                dict(type=4, segment=4, ticks=1000, missed_ticks=2, watchdog_trips=1, applied_setpoints=100,
                     state=1, reasons=len(w.REJECT_REASONS))))
    # What every decoder must refuse, and why.
    out += [
        ("short_frame", "short", sp[:23], {}),
        ("bad_magic", "magic", _patch(sp, 0, b"XN"), {}),
        ("version_1", "version", _patch(sp, 2, b"\x01"), {}),
        # v2's own setpoint_uc vector: version 2 and its 8-byte payload (no u_ff)
        ("version_2", "version", _recrc(_patch(sp, 2, b"\x02\x01\x03\x00\x08", False)[:28] + bytes(4)), {}),
        ("unknown_type", "type", _patch(sp, 3, b"\x09"), {}),
        ("length_mismatch", "length", _patch(sp, 6, struct.pack("<H", 9)), {}),
        ("bad_crc", "crc", sp[:-1] + bytes([sp[-1] ^ 0x01]), {}),
        ("nan_setpoint", "non_finite", _patch(sp, 24, struct.pack("<f", float("nan"))), {}),
        ("inf_setpoint", "non_finite", _patch(sp, 24, struct.pack("<f", float("inf"))), {}),
        ("uc_out_of_range", "out_of_range", _patch(sp, 24, struct.pack("<f", 150.0)), {}),
        ("nan_u_ff", "non_finite", _patch(sp, 28, struct.pack("<f", float("nan"))), {}),
        ("u_ff_out_of_range", "out_of_range", _patch(sp, 28, struct.pack("<f", -150.0)), {}),
        ("angle_out_of_range", "out_of_range", _patch(xd, 24, struct.pack("<f", 4.0)), {}),
        ("horizon_zero", "out_of_range", _patch(sp, 22, struct.pack("<H", 0)), {}),
        ("unknown_mode", "out_of_range", _patch(sp, 20, b"\x07"), {}),
        ("setpoint_flags_set", "out_of_range", _patch(sp, 21, b"\x01"), {}),
        ("nan_telemetry_x", "non_finite", _patch(tel, 36, struct.pack("<f", float("nan"))), {}),
        ("telemetry_duty_101", "out_of_range", _patch(tel, 36 + 20, struct.pack("<f", 101.0)), {}),
        ("telemetry_count_mismatch", "length", _patch(tel, 24, struct.pack("<H", 3)), {}),
        ("config_gamma_negative", "out_of_range", _patch(w.encode_config(2, 0, 0, cfg), 24, struct.pack("<f", -1.0)),
         {}),
        ("config_split_half", "out_of_range", _patch(w.encode_config(2, 0, 0, cfg), 80, struct.pack("<f", 0.5)), {}),
        ("config_sigma_inf", "non_finite", _patch(w.encode_config(2, 0, 0, cfg), 76, struct.pack("<f", float("inf"))),
         {}),
    ]
    return out


def render() -> str:
    lines = [HEADER_LINE]
    for name, expect, frame, fields in vectors():
        extra = "".join(f" {k}={v}" for k, v in fields.items())
        lines.append(f"{name} {expect} {frame.hex()}{extra}\n")
    return "".join(lines)


if __name__ == "__main__":
    print(render(), end="")
