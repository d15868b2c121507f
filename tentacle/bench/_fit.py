"""``tentacle bench fit``: the batched step-response fit against SciPy, side by side.

The data: ``n`` actuators drawn from the fabrication population (their own a1, a2,
b, dead time and sensor noise), each stepped open loop to ``u = 30`` (80 % duty)
at 0.1 s and recorded for 3 s at 1 kHz, simulated by :func:`sims.rollout`. The
plants are linear here (no bias, drift or moment limit; the step is positive, so
the positive chamber's gain is the truth) so every parameter has one true value.

Both fitters solve the same problem: eq. 2 with the eq. 3 constraints, the same
parameterization, the same initial point (from :func:`segment.step_features`):

* JAX: :func:`segment.fit_segments`, Levenberg-Marquardt ``vmap``-ed over segments,
  float64, compiled once (``compile_s`` reports that time separately);
* SciPy: ``scipy.optimize.least_squares`` (trust-region reflective, its defaults,
  finite-difference Jacobian) called once per segment in a Python loop, on a
  NumPy residual of the same equations.

Accuracy: the median over segments of each parameter's relative error against
the truth, for both.

Cold start: ``cold_total_s`` is what a user's first fit costs. The bench writes its
step responses to a trace file and times ``tentacle fit FILE --json`` in a fresh
process with an empty compilation cache, from the process start to its exit
(Python and JAX start-up, reading, compiling, fitting, the report), next to
``scipy_fit_s``, SciPy's loop alone.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import segment
import sims
from segment import sysid
from segment.internal import ParameterError, check_positive_int, check_seed

from .._rollout import check_memory

PARAMS = ("a1", "a2", "b", "delay_s")
#: Bytes per segment of 3 s at 1 kHz: its simulated records, the trace and series the fit
#: reads (float64), the fit's padded copies and the residuals' Jacobian (about 200 bytes a sample).
SEGMENT_BYTES = 3001 * 200
#: The bench's model options: symmetric gains, the dead time estimated (``fit_segments``' defaults).
VARIANT = sysid.Variant(asymmetric=False, delay=True)


def step_population(n: int, seed: int = 0, duration_s: float = 3.0, level: float = 30.0, at_s: float = 0.1):
    """Simulated 1 kHz step responses of ``n`` linear population actuators: ``(series, truth)``."""
    plants = sims.sample_population(n, seed=seed)
    ones = np.ones(n, np.float32)
    plants = plants._replace(bias_duty=0.0 * ones, drift_gain=ones, moment_limit=1000.0 * ones)
    trace = sims.rollout(segment.mrac(), segment.controller_params(gamma_paper=0.0), plants, sims.step(level, at_s),
                         duration_s, seed=seed, full_rate=True)
    truth = {
        "a1": np.asarray(plants.a1, np.float64),
        "a2": np.asarray(plants.a2, np.float64),
        "b": np.asarray(plants.b * plants.gain_pos, np.float64),
        "delay_s": np.round(np.asarray(plants.delay_s, np.float64) / 1e-3) * 1e-3,
    }
    return segment.split_series(trace.to_segment_trace()), truth


def _numpy_step_residual(z, t, x, step_time, step_size):
    """The step model's residual in NumPy: eq. 2-3 as :data:`segment.sysid.STEP` states them,
    on the same parameterization (:func:`segment.sysid.step_unpack` evaluated in NumPy)."""
    tau1, tau2, gain, _, delay, offsets = sysid.step_unpack(z, 1, VARIANT, xp=np)
    c0 = step_size * gain
    span = tau1 - tau2
    tp = np.maximum(t - step_time - delay, 0.0)
    model = c0 - c0 * tau1 / span * np.exp(-tp / tau1) + c0 * tau2 / span * np.exp(-tp / tau2)
    return offsets[0] + np.where(t - step_time - delay > 0.0, model, 0.0) - x


def _numpy_physical(z):
    tau1, tau2, gain, _, delay, _ = sysid.step_unpack(z, 1, VARIANT, xp=np)
    a1, a2, b = segment.params_from_time_constants(tau1, tau2, gain, 1.0)
    return {"a1": a1, "a2": a2, "b": b, "delay_s": delay}


@contextlib.contextmanager
def _collector_paused():
    """Collect garbage, then keep the cyclic collector off inside a timed region (as
    ``timeit`` does), for both sides alike."""
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


def _errors(estimates: dict, truth: dict) -> dict:
    return {k: float(np.median(np.abs(np.asarray(estimates[k]) / truth[k] - 1.0))) if k != "delay_s"
            else float(np.median(np.abs(np.asarray(estimates[k]) - truth[k]))) for k in PARAMS}


def cold_fit_seconds(series, n_expected: int) -> float:
    """Wall time of ``tentacle fit`` on ``series`` in a fresh process with an empty
    compilation cache [s]; ``RuntimeError`` if it fails or fits fewer segments."""
    with tempfile.TemporaryDirectory(prefix="tentacle-cold-fit-") as tmp:
        path = Path(tmp) / "steps.npz"
        segment.write_trace(path, segment.concat_traces(
            segment.make_trace(s.t, s.u, s.x, s.segment, s.experiment) for s in series))
        env = dict(os.environ, TENTACLE_JAX_CACHE=str(Path(tmp) / "empty-cache"))
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "tentacle", "fit", str(path), "--json"], capture_output=True,
                              text=True, env=env, timeout=600)
        seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"the cold-start fit failed: {proc.stderr.strip()[-500:]}")
    fitted = len(json.loads(proc.stdout)["segments"])
    if fitted != n_expected:
        raise RuntimeError(f"the cold-start fit reported {fitted} segments, expected {n_expected}")
    return seconds


def bench_fit(n: int = 1024, seed: int = 0, scipy_n: int | None = None, repeats: int = 3) -> dict:
    """Time and score the batched JAX fit and the SciPy loop on the same ``n`` step responses.

    ``scipy_n`` fits only the first ``scipy_n`` segments with SciPy (default: all) and
    scales its time per segment; the accuracy comparison then uses those segments
    for both fitters. ``cold_total_s``: see the module docstring.
    """
    from scipy.optimize import least_squares

    n, repeats = check_positive_int("n", n), check_positive_int("repeats", repeats)
    seed = check_seed(seed)
    scipy_n = n if scipy_n is None else scipy_n
    if isinstance(scipy_n, bool) or not isinstance(scipy_n, int | np.integer) or not 1 <= scipy_n <= n:
        raise ParameterError("scipy_n", f"scipy_n must be an integer in 1..{n}, got {scipy_n!r}")
    scipy_n = int(scipy_n)
    check_memory({"the step responses and their fit": float(SEGMENT_BYTES) * n}, f"bench fit of {n} segments",
                 "give a smaller --n")  # before the population is drawn
    series, truth = step_population(n, seed)

    # SciPy first, on the same initial points the JAX fit uses.
    z0, step_time, step_size = sysid.step_initial_point([[segment.step_features(s)] for s in series],
                                                        asymmetric=VARIANT.asymmetric)
    scipy_est = {k: [] for k in PARAMS}
    scipy_ok = 0
    with _collector_paused():
        t0 = time.perf_counter()
        for i in range(scipy_n):
            s = series[i]
            res = least_squares(_numpy_step_residual, z0[i],
                                args=(s.t - s.t[0], s.x, step_time[i, 0], step_size[i, 0]))
            scipy_ok += bool(res.success)
            for k, v in _numpy_physical(res.x).items():
                scipy_est[k].append(float(v))
        scipy_s = (time.perf_counter() - t0) * n / scipy_n

    cold_s = cold_fit_seconds(series, n)  # before this process compiles anything, alone on the machine
    t0 = time.perf_counter()
    segment.fit_segments(series, model="step", estimate_delay=VARIANT.delay)
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        with _collector_paused():
            t0 = time.perf_counter()
            fits = segment.fit_segments(series, model="step", estimate_delay=VARIANT.delay)
            times.append(time.perf_counter() - t0)
    jax_s = float(np.median(times))
    jax_est = {k: np.array([getattr(f, k) for f in fits]) for k in PARAMS}
    sub_truth = {k: v[:scipy_n] for k, v in truth.items()}
    jax_err = _errors({k: v[:scipy_n] for k, v in jax_est.items()}, sub_truth)
    scipy_err = _errors(scipy_est, sub_truth)
    return {
        "benchmark": "fit",
        "n_segments": int(n),
        "samples_per_segment": int(series[0].t.size),
        "sample_hz": float(1.0 / series[0].dt),
        "jax_fit_s": jax_s,
        "jax_fit_s_each": [float(t) for t in times],
        "jax_first_call_s": first_s,
        "compile_s": max(first_s - jax_s, 0.0),
        "scipy_fit_s": scipy_s,
        "cold_total_s": cold_s,
        "cold_over_scipy": cold_s / scipy_s,
        "scipy_segments_timed": scipy_n,
        "speedup": scipy_s / jax_s,
        "jax_converged": int(sum(f.converged for f in fits)),
        "scipy_converged": int(scipy_ok * n / scipy_n),
        "median_abs_error": {"jax": jax_err, "scipy": scipy_err},
        "error_ratio_jax_over_scipy": {k: jax_err[k] / scipy_err[k] if scipy_err[k] > 0 else float("nan")
                                       for k in PARAMS},
        "errors_note": "relative for a1, a2, b; seconds for delay_s; medians over the segments SciPy fitted",
        "repeats": int(repeats),
    }
