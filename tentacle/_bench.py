"""``tentacle bench sim``: closed-loop throughput, JAX against plain NumPy, side by side.

Both run the same loop (full plant with noise, dead time, asymmetry, bias, moment
limit, drift, averaged PWM; inverse dynamics + MRAC; a knob reference) on the same
population, both in float32. JAX runs the whole ``duration_s``; NumPy, which steps tick by tick in
Python, runs ``numpy_duration_s`` (throughput is per actuator-step, so the shorter
horizon does not favour either side; the JSON says which horizon each used). The
two alternate, round by round, so both see the same machine.
"""

from __future__ import annotations

import os
import resource
import time

import jax
import numpy as np

import segment
import sims
from segment.internal import check_positive_int
from sims.internal import noise_seeds, numpy_baseline

from ._compile import CompileCounter


def _setup(n: int, duration_s: float, seed: int):
    plants = sims.sample_population(n, seed=seed)
    ctrl = segment.controller_params(gamma_paper=0.005, bm=segment.BM_STEP_PAPER)  # shared settings, heterogeneous plants
    ref = sims.knob(seed, duration_s, segment.deg_to_rad(30.0), n=n)
    return plants, ctrl, ref


def bench_sim(sizes=(1, 64, 1024, 8192), duration_s: float = 30.0, numpy_duration_s: float = 3.0,
              repeats: int = 3, seed: int = 0, progress=None) -> dict:
    """Measure JAX and NumPy actuator-steps per second for each population size.

    After one untimed JAX call (its ``compile_s`` is the tracing + lowering + XLA
    compile time, from JAX's own compile events), ``repeats`` rounds each time one
    NumPy run and then one JAX run, back to back. The machine is shared and its
    speed drifts over seconds, so interleaving puts both sides of every round under
    the same conditions; the rates are medians over the rounds, ``ratio`` is the
    ratio of those medians, and ``round_ratios`` lists each round's own ratio.
    ``peak_rss_mb`` is the process's peak resident set after the row.
    """
    repeats = check_positive_int("repeats", repeats)
    sizes = tuple(check_positive_int("--sizes entries", n) for n in sizes)
    for name, value in (("duration_s", duration_s), ("numpy_duration_s", numpy_duration_s)):
        if not value >= 0.01:  # also rejects NaN
            raise ValueError(f"{name} must be at least 0.01 s (10 ticks), got {value!r}")
    controller = segment.inverse_dynamics_mrac()
    rows = []
    for n in sizes:
        plants, ctrl, ref = _setup(n, duration_s, seed)
        np_ticks = int(round(numpy_duration_s / float(ctrl.dt_s)))
        seeds = np.asarray(noise_seeds(np.uint32(seed), n))
        with CompileCounter() as counter:
            sims.rollout(controller, ctrl, plants, ref, duration_s, seed=seed)
        np_rates, jax_rates, jax_times = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            numpy_baseline.simulate(ctrl, plants, ref, np_ticks, seeds,
                                     dtype=np.float32)  # the precision JAX runs at: like against like
            np_rates.append(n * np_ticks / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            trace = sims.rollout(controller, ctrl, plants, ref, duration_s, seed=seed)
            jax_times.append(time.perf_counter() - t0)
            jax_rates.append(n * trace.n_ticks / jax_times[-1])
        jax_rate, np_rate = float(np.median(jax_rates)), float(np.median(np_rates))
        rows.append(dict(
            n_actuators=int(n),
            actuator_steps_per_s=jax_rate,
            numpy_actuator_steps_per_s=np_rate,
            ratio=jax_rate / np_rate,
            round_ratios=[j / q for j, q in zip(jax_rates, np_rates)],
            compile_s=counter.seconds,
            peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            jax_median_s=float(np.median(jax_times)),
            jax_simulated_s=float(duration_s),
            numpy_simulated_s=float(numpy_duration_s),
            numpy_dtype="float32",
            finite=bool(np.isfinite(trace.x).all()),
        ))
        if progress is not None:
            progress(rows[-1])
    return {"benchmark": "sim", "devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "repeats": int(repeats), "results": rows}
