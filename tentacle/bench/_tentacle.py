"""``tentacle bench tentacle``: coupled closed-loop throughput, JAX against NumPy, side by side.

Both sides run the same closed loop on the same batch (the shipped 8-segment tentacle, or
its first / repeated ``segments`` as ``tentacle sim --segments`` resizes it; fabrication
variance per segment and tentacle): MRAC on the coordinator's u_c (planned
once, from a knob of per-segment angles), the plant chain per segment (averaged PWM,
dead time, asymmetry, bias, moment limit, drift, sensor noise) and the coupling
(:func:`tentacle._dynamics.coupling_terms`, the same equations with ``xp=numpy``),
both in float32. NumPy is vectorized over tentacles and steps tick by tick in Python.
Rounds alternate NumPy and JAX, as ``bench sim`` does; rates are medians.
"""

from __future__ import annotations

import functools
import os
import time

import jax
import numpy as np

import segment
import sims
from segment.internal import ParameterError, as_float_array, check_positive_int, check_seed
from sims.internal import noise_seeds, numpy_baseline

from .. import _plan
from .._chain import Geometry, geometry
from .._compile import CompileCounter
from .._description import batch_plants, read_tentacle, resize
from .._dynamics import COUPLINGS, tick_coupling
from .._rollout import check_memory, check_ticks, rollout_memory, segment_columns, tentacle_rollout
from .._tentacle_sim import PLAN_SAMPLE_BYTES

EVERY = 10  # ticks per coordinator update (100 Hz at 1 kHz)


def _setup(batch: int, duration_s: float, seed: int = 0, segments: int | None = None):
    """The shipped tentacle (or its first / repeated ``segments``), ``batch`` drawn copies, on the knob."""
    tentacle = read_tentacle() if segments is None else resize(read_tentacle(), segments, seed)
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    t = _plan._times(duration_s + 0.05, _plan.COORDINATOR_HZ)
    x_d = _plan.plan_angles(t, _plan.knob_angles(seed, t, tentacle.ranges_rad)).x_d
    setpoints, _ = _plan.plan_setpoints(tentacle.controllers.model, x_d, EVERY, dt)
    plants = batch_plants(tentacle, batch, seed)
    ctrl = segment_columns(tentacle.controllers)
    geo = geometry(tentacle.lengths_m[:, None], tentacle.twists_rad[:, None], tentacle.masses_kg[:, None],
                   tentacle.tip_payload_kg, tentacle.stiffness_nm_per_rad[:, None], np.asarray(plants.a1),
                   tentacle.gravity_m_s2)
    return ctrl, plants, geo, setpoints


def numpy_tentacles(ctrl, plants, geo: Geometry, setpoints, n_ticks: int, coupling: str, seed: int = 0):
    """The coupled closed loop in NumPy (float32), ``(S, B)`` arrays; returns the final angles."""
    f32 = np.float32
    s, b = np.shape(plants.a1)
    shape = (s, b)

    def full(a):
        return np.broadcast_to(np.asarray(a, f32), shape).copy()

    c = {k: full(v) for k, v in ctrl._asdict().items() if k not in ("model", "gains")}
    m = {k: full(v) for k, v in ctrl.model._asdict().items()}
    p = {k: full(v) for k, v in plants._asdict().items()}
    g = Geometry(*(np.asarray(np.broadcast_to(np.asarray(a, f32), shape if np.ndim(a) else ()), f32)
                   if name != "gravity" else np.asarray(a, f32) for name, a in zip(Geometry._fields, geo)))
    dt = float(c["dt_s"].reshape(-1)[0])
    phi, gam = (a.astype(f32).reshape((-1,) + shape)
                for a in numpy_baseline.discretize(p["a1"].ravel(), p["a2"].ravel(), p["b"].ravel(), dt))
    delay = np.clip(np.round(p["delay_s"] / dt), 0, sims.DELAY_LINE_LEN - 1).astype(np.int64)
    drift_alpha = (-np.expm1(-dt / p["drift_tau_s"])).astype(f32)
    knee = 0.8 * p["moment_limit"]
    span = p["moment_limit"] - knee
    seeds = np.asarray(noise_seeds(np.uint32(seed), s * b)).reshape(shape)
    rows, cols = np.indices(shape)
    x_m = np.zeros(shape, f32)
    v_m = np.zeros(shape, f32)
    theta = c["theta_init"].copy()
    x = np.zeros(shape, f32)
    v = np.zeros(shape, f32)
    drift = np.ones(shape, f32)
    line = np.full((sims.DELAY_LINE_LEN,) + shape, segment.DUTY_CENTER, f32)
    table = np.asarray(setpoints, f32)
    for tick in range(n_ticks):
        t = tick * dt
        u_c = np.clip(table[min(tick // EVERY, len(table) - 1)][:, None], -m["uc_limit"], m["uc_limit"])
        y = x + p["noise_std_rad"] * numpy_baseline.sensor_noise(seeds, tick)
        theta = np.clip(theta + c["gamma"] * (x_m - y) * x_m * f32(dt), c["theta_min"], c["theta_max"])
        duty = np.clip(u_c * theta + c["duty_center"], c["duty_min"], c["duty_max"])
        accel = np.where(t < m["hold_s"], f32(0.0), -m["a1m"] * x_m - m["a2m"] * v_m + m["bm"] * u_c)
        x_m, v_m = x_m + v_m * f32(dt) + f32(0.5 * dt * dt) * accel, v_m + accel * f32(dt)
        line[tick % sims.DELAY_LINE_LEN] = np.clip(duty, segment.DUTY_MIN, segment.DUTY_MAX)
        u = line[(tick - delay) % sims.DELAY_LINE_LEN, rows, cols] - f32(segment.DUTY_CENTER)
        u = np.where(u >= 0.0, p["gain_pos"], p["gain_neg"]) * u + p["bias_duty"]
        mag = np.abs(u)
        z = np.maximum(mag - knee, 0.0) / span
        drift = drift + (p["drift_gain"] - drift) * drift_alpha
        moment = drift * np.sign(u) * np.minimum(mag, knee + span * z / (1.0 + z))
        if coupling != "none":
            free = phi[2] * x + phi[3] * v + gam[1] * moment
            moment = moment + np.stack(tick_coupling(g, list(x), list(v), list(free), list(gam[1]), list(p["b"]),
                                                     f32(dt), coupling, xp=np))
        x, v = phi[0] * x + phi[1] * v + gam[0] * moment, phi[2] * x + phi[3] * v + gam[1] * moment
    return x


def bench_tentacle(batches=(1, 100, 1000), couplings=("full", "gravity"), duration_s: float = 2.0,
                   numpy_duration_s: float = 0.1, repeats: int = 3, seed: int = 0, segments: int | None = None,
                   progress=None) -> dict:
    """Segment-steps per second of B tentacles x S segments (the shipped 8, or ``segments``) on
    the coupled plant, JAX and NumPy.

    ``compile_s`` is JAX's own compile time for the first call (tracing, lowering, XLA).
    Each of ``repeats`` rounds runs NumPy then JAX back to back; ``ratio`` is the ratio of
    the median rates and ``round_ratios`` each round's own.
    """
    repeats = check_positive_int("repeats", repeats)
    seed = check_seed(seed)
    if segments is not None:
        segments = check_positive_int("--segments", segments)
    batches = tuple(check_positive_int("--batches entries", n) for n in batches)
    couplings = tuple(couplings)
    if not batches or not couplings:  # a benchmark of nothing would report nothing, and exit 0
        raise ValueError(f"--{'batches' if not batches else 'couplings'} names nothing to measure")
    for c in couplings:
        if c not in COUPLINGS:
            raise ValueError(f"unknown coupling {c!r} in --couplings; choose from {', '.join(COUPLINGS)}")
    for name, value in (("duration_s", duration_s), ("numpy_duration_s", numpy_duration_s)):
        value = float(as_float_array(name, value))  # finite: inf would overflow the tick count
        if not value >= 0.01:
            raise ParameterError(name, f"{name} must be at least 0.01 s (10 ticks), got {value!r}")
        check_ticks(name, value, segment.DT_PAPER_S)  # within the tick counter
    # Every row's memory before the first is run: the largest batch of each coupling.
    n_seg = len(read_tentacle().lengths_m) if segments is None else segments
    n_ticks = sims.tick_count(duration_s, segment.DT_PAPER_S)
    records = -(-n_ticks // int(round(1.0 / (segment.RECORD_HZ_PAPER * segment.DT_PAPER_S))))
    plan_samples = int(round((max(duration_s, numpy_duration_s) + 0.05) * _plan.COORDINATOR_HZ)) + 1
    for coupling in couplings:
        parts = rollout_memory(n_seg, max(batches), records, coupling)
        parts["plan"] = float(PLAN_SAMPLE_BYTES) * plan_samples * n_seg + 4.0 * plan_samples * n_seg * max(batches)
        check_memory(parts, f"bench tentacle of {max(batches)} tentacles x {n_seg} segments over {duration_s:g} s "
                            f"({coupling} coupling)")
    rows = []
    for coupling in couplings:
        for batch in batches:
            ctrl, plants, geo, setpoints = _setup(batch, max(duration_s, numpy_duration_s), seed, segments)
            n_seg = int(np.shape(plants.a1)[0])
            np_ticks = int(round(numpy_duration_s * 1000))

            run_jax = functools.partial(tentacle_rollout, ctrl, plants, geo, setpoints, EVERY, duration_s,
                                        coupling=coupling, seed=seed)

            with CompileCounter() as counter:
                run_jax()
            np_rates, jax_rates = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                final = numpy_tentacles(ctrl, plants, geo, setpoints, np_ticks, coupling, seed)
                np_rates.append(n_seg * batch * np_ticks / (time.perf_counter() - t0))
                t0 = time.perf_counter()
                trace = run_jax()
                jax_rates.append(n_seg * batch * trace.n_ticks / (time.perf_counter() - t0))
            jax_rate, np_rate = float(np.median(jax_rates)), float(np.median(np_rates))
            rows.append(dict(coupling=coupling, n_tentacles=int(batch), n_segments=n_seg,
                             segment_steps_per_s=jax_rate, numpy_segment_steps_per_s=np_rate,
                             ratio=jax_rate / np_rate, round_ratios=[j / q for j, q in zip(jax_rates, np_rates)],
                             compile_s=counter.seconds, jax_simulated_s=float(duration_s),
                             numpy_simulated_s=float(numpy_duration_s),
                             finite=bool(np.isfinite(trace.q).all() and np.isfinite(final).all())))
            if progress is not None:
                progress(rows[-1])
    return {"benchmark": "tentacle", "devices": [str(d) for d in jax.devices()],
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "repeats": int(repeats), "results": rows}
