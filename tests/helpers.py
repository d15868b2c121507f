"""Helpers shared by the tests: plants, step series, the compile counter, loopback ports, polling,
wire frames (random valid ones and their mutations, for the firmware codec's fuzzing)."""

import math
import os
import socket
import struct
import subprocess
import sys
import time
import zlib

import numpy as np

import segment
import sims
import transport
from tentacle.internal import CompileCounter

__all__ = ["BELOW_PI_F32", "NOISE_LOW", "PI_F32", "CompileCounter", "free_endpoint", "free_port", "fuzz_frames",
           "linear_plants", "mode_check", "random_valid", "reseal", "run", "step_series", "wait_until"]

#: A good encoder's noise [rad]: the fast pole is resolvable at 1 kHz.
NOISE_LOW = float(np.deg2rad(0.05))


def linear_plants(n=None, **overrides):
    """Plants with no bias, drift or moment limit: eq. 1 plus dead time, asymmetry and noise."""
    values = dict(a1=[4221.8, 4750.0, 3900.0], a2=[476.49, 520.0, 450.0],
                  b=[117.74, 122.0, 108.0], delay_s=[0.05, 0.04, 0.062], moment_limit=1000.0,
                  noise_std_rad=0.0)
    values.update(overrides)
    return sims.plant_params(**{k: np.asarray(v, np.float64) for k, v in values.items()})


def step_series(plants, *, seed=0, level=30.0, duration=3.0, record_hz=None):
    """Open-loop step responses (u = ``level`` from 0.1 s) of ``plants``, as fit-ready series."""
    trace = sims.rollout(segment.mrac(), segment.controller_params(gamma_paper=0.0), plants, sims.step(level, 0.1),
                         duration, seed=seed, full_rate=record_hz is None, record_hz=record_hz or 40.0)
    return segment.split_series(trace.to_segment_trace())


def run(*args, timeout=300, env=None, product_xla=False):
    """The command as a user runs it: a fresh process. With ``product_xla`` it also gets no
    ``XLA_FLAGS``, so the CLI configures XLA as on a user's machine instead of inheriting the
    suite's flags (tests/conftest.py)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0", **(env or {}))
    if product_xla:
        env.pop("XLA_FLAGS", None)
    return subprocess.run([sys.executable, "-m", "tentacle", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A zenoh endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(predicate, timeout: float = 30.0) -> bool:
    """Poll ``predicate`` every 5 ms until it is true or ``timeout`` [s] passes; its last value.

    The timeouts only catch hangs (the suite must pass on a machine starved by other jobs):
    a predicate that holds returns at once, so a long one costs nothing when things work."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


# -- wire frames --

PI_F32 = float(np.float32(math.pi))  # just above pi: rejected as an angle
BELOW_PI_F32 = float(np.nextafter(np.float32(math.pi), np.float32(0)))  # the largest float <= pi


def reseal(data: bytearray) -> bytes:
    """``data`` with its CRC (the last 4 bytes) made right again."""
    data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))
    return bytes(data)


def mode_check(mode):
    """A ``transport.Decoder`` check that rejects a setpoint of any mode but ``mode`` (reason ``"mode"``)."""
    def check(frame):
        return ("mode", "other mode") if frame.body.mode != mode else None
    return check


_EDGE_FLOATS = np.array([0.0, -0.0, 1.0, -1.0, 10.0, 50.0, 100.0, -100.0, 1e5, 1e7, 1e-45, -1e-45, 1e30, -1e30,
                         PI_F32, BELOW_PI_F32, -PI_F32, -BELOW_PI_F32, float(np.nextafter(np.float32(100), 200)),
                         float(np.nextafter(np.float32(0), 1)), float(np.nextafter(np.float32(1e5), 2e5)),
                         float(np.nextafter(np.float32(1e7), 2e7)), float(np.nextafter(np.float32(50), 60)),
                         float(np.nextafter(np.float32(10), 20)), float(np.nextafter(np.float32(-100), -200)),
                         math.nan, math.inf, -math.inf], np.float64)
_EDGE_U16 = np.array([0, 1, 2, 3, 4, 5, 8, 10, 11, 44, 999, 1000, 1001, 60000, 60001, 65535])
_EDGE_U8 = np.array([0, 1, 2, 3, 4, 5, 7, 0x4E, 0x54, 0x80, 0xFF])


def random_valid(rng: np.random.Generator) -> bytes:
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
        reseal(data)
    elif kind == 4:  # a float field set to NaN/inf/huge, CRC re-sealed
        i = 20 + 4 * (r[0] % max(1, (n - 24) // 4))
        data[i:i + 4] = struct.pack("<f", (math.nan, math.inf, -math.inf, 1e30, -1e30)[r[1] % 5])
        reseal(data)
    elif kind == 5:  # random bytes of a random length, sometimes with a valid-looking header
        data = bytearray(junk[: r[0] % 300].tobytes())
        if u[1] < 0.5 and len(data) >= 8:
            data[:4] = bytes([0x54, 0x4E, 2, 1 + r[1] % 4])
            data[6:8] = struct.pack("<H", len(data) - 24) if len(data) >= 24 and u[2] < 0.7 else data[6:8]
            if len(data) >= 24:
                reseal(data)
    elif kind == 6:  # a float-aligned field set to an edge value
        for k in range(1 + int(u[1] * 3)):
            i = 20 + 4 * (r[k] % max(1, (n - 24) // 4))
            if i + 4 <= n - 4:
                data[i:i + 4] = struct.pack("<f", _EDGE_FLOATS[r[k + 3] % len(_EDGE_FLOATS)])
        reseal(data)
    elif kind == 7:  # a u16 field (aligned to 2) set to an edge value: counts, horizons, watchdogs, flags
        i = 2 * (r[0] % ((n - 4) // 2))
        data[i:i + 2] = struct.pack("<H", _EDGE_U16[r[1] % len(_EDGE_U16)])
        reseal(data)
    elif kind == 8:  # a byte set to an edge value: mode, op, state, reserved, type, version
        i = r[0] % (n - 4) if u[1] < 0.5 else (20, 21, 56, 57, 3, 2)[r[0] % 6] % (n - 4)
        data[i] = int(_EDGE_U8[r[1] % len(_EDGE_U8)])
        reseal(data)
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
            reseal(data)
    return bytes(data)


def fuzz_frames(seed: int, count: int):
    """``count`` frames: random valid ones and mutations of them and of the base frames, all four types."""
    rng = np.random.default_rng(seed)
    pool = _base_frames() + [random_valid(rng) for _ in range(60)]
    u = rng.random((count, 3))
    r = rng.integers(0, 2**31, (count, 16))
    junk = rng.integers(0, 256, (count, 300), dtype=np.uint8)
    pick = rng.integers(0, len(pool), count)
    frames = list(pool)
    for k in range(count - len(pool)):
        frames.append(_mutate(u[k], r[k], junk[k], pool[pick[k]]) if u[k, 2] < 0.97 or k % 2 else pool[pick[k]])
    return frames
