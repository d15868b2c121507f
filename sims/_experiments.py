"""The paper's experiments (Sec. VI), reproduced in simulation, each in one batched rollout.

Every function returns an :class:`ExperimentResult`: JSON-ready ``results`` rows,
the parameters used, and the traces that the figures are drawn from. Angles in the
rows are degrees (the paper's unit); everything inside is SI.

| function | paper | controller |
|---|---|---|
| :func:`sine_experiment` | Fig. 2, 3 | MRAC alone on u_c = 20 sin(2 pi f t) |
| :func:`theta_experiment` | Fig. 4 | MRAC, actuator 3, 0.5 Hz, gamma 0.02 |
| :func:`step_experiment` | Fig. 5, 6, 7 | inverse dynamics, open loop vs + MRAC |
| :func:`knob_experiment` | Fig. 8, 9 | inverse dynamics + MRAC on a knob signal |
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

import segment
from segment import RECORD_HZ_PAPER, deg_to_rad, rad_to_deg

from ._population import named_actuators, trial_variation
from ._references import knob, sine, step
from ._rollout import Trace, rollout

PAPER_ACTUATORS = ("1", "2", "3")
PAPER_FREQS_HZ = (0.5, 1.0, 2.0)
PAPER_GAMMAS = (0.0, 0.005, 0.01, 0.02)
PAPER_STEPS_DEG = (30.0, 20.0, 10.0, -10.0, -20.0, -30.0)
#: Settling band of the step metrics: 5 % of the step, at least 0.5 deg, judged on a
#: 10 ms moving average so that 0.3 deg sensor noise does not count as "unsettled".
SETTLING_FRACTION = 0.05
SETTLING_MIN_DEG = 0.5
SETTLING_SMOOTH_S = 0.01
#: The paper's steady-state window: the last 20 samples of its 40 Hz log (0.5 s).
STEADY_SAMPLES = 20
STEADY_WINDOW_S = STEADY_SAMPLES / RECORD_HZ_PAPER


class ExperimentResult(NamedTuple):
    """``name``; ``parameters`` (JSON-ready); ``results`` rows; ``traces`` for figures."""

    name: str
    parameters: dict
    results: list
    traces: dict

    def to_json(self) -> dict:
        return {"experiment": self.name, "parameters": self.parameters, "results": self.results}


def _actuator_names(actuators) -> tuple:
    names = tuple(str(a) for a in actuators)
    if not names:
        raise ValueError("no actuators given; the named actuators are 1, 2, 3")
    named_actuators(names)  # raises a clear error for an unknown name
    return names


def _check_duration(duration_s, at_least_s: float) -> float:
    if not duration_s >= at_least_s:  # also rejects NaN
        raise ValueError(f"duration_s must be at least {at_least_s:g} s for this experiment, got {duration_s!r}")
    return float(duration_s)


def sine_experiment(actuators=PAPER_ACTUATORS, freqs_hz=PAPER_FREQS_HZ, gammas_paper=PAPER_GAMMAS,
                    repeats: int = 3, duration_s: float = 30.0, bm: float = 80.0, amplitude: float = 20.0,
                    seed: int = 0, pwm: str = "averaged") -> ExperimentResult:
    """Fig. 2/3: MRAC alone on ``u_c = amplitude sin(2 pi f t)`` for the whole grid.

    All ``len(actuators) * len(freqs) * len(gammas) * repeats`` runs (108 for the
    paper's grid) go through one batched rollout. Each run is its own trial: the
    actuator's chamber gains and rest bias vary slightly (see
    :func:`sims.trial_variation`) and the sensor noise differs. Rows give
    RMS(x - x_m) in degrees, mean and std over the repeats.
    """
    names = _actuator_names(actuators)
    _check_duration(duration_s, 0.1)
    if int(repeats) < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats!r}")
    grid = list(itertools.product(names, freqs_hz, gammas_paper, range(int(repeats))))
    plants = trial_variation(named_actuators([g[0] for g in grid]), seed=seed + 1)
    ctrl = segment.controller_params(gamma_paper=np.array([g[2] for g in grid]), bm=bm)
    ref = sine(amplitude, np.array([g[1] for g in grid]))
    trace = rollout(segment.mrac(), ctrl, plants, ref, duration_s, seed=seed, pwm=pwm)
    rms = rad_to_deg(trace.rms_model_error).reshape(len(names), len(freqs_hz), len(gammas_paper), int(repeats))
    rows = []
    for (i, name), (j, f), (k, g) in itertools.product(enumerate(names), enumerate(freqs_hz), enumerate(gammas_paper)):
        runs = rms[i, j, k]
        rows.append(dict(actuator=name, freq_hz=float(f), gamma_paper=float(g),
                         rms_deg_mean=float(runs.mean()), rms_deg_std=float(runs.std(ddof=1) if runs.size > 1 else 0.0),
                         rms_deg_runs=[float(r) for r in runs]))
    params = dict(actuators=list(names), freqs_hz=list(map(float, freqs_hz)), gammas_paper=list(map(float, gammas_paper)),
                  repeats=int(repeats), duration_s=float(duration_s), bm=float(bm), amplitude=float(amplitude),
                  seed=int(seed), pwm=pwm, runs=len(grid))
    return ExperimentResult("sine", params, rows, {"trace": trace, "grid": grid})


def theta_experiment(actuator: str = "3", freq_hz: float = 0.5, gamma_paper: float = 0.02, duration_s: float = 30.0,
                     bm: float = 80.0, amplitude: float = 20.0, seed: int = 0, pwm: str = "averaged") -> ExperimentResult:
    """Fig. 4: the adaptive gain theta of one actuator under MRAC on a sine.

    The row reports theta's range and mean after the first two cycles, and its mean
    while the model angle rises versus falls (the paper: lagging on the rising part
    "drives the adaptive gain up").
    """
    (name,) = _actuator_names([actuator])
    _check_duration(duration_s, 1.0)
    ctrl = segment.controller_params(gamma_paper=np.array([gamma_paper]), bm=bm)
    trace = rollout(segment.mrac(), ctrl, named_actuators([name]), sine(np.array([amplitude]), freq_hz),
                    duration_s, seed=seed, full_rate=True, pwm=pwm)
    settled = trace.t >= min(2.0 / freq_hz, 0.5 * duration_s)
    theta = trace.theta[0, settled]
    rising = np.gradient(trace.x_m[0])[settled] > 0
    row = dict(actuator=name, freq_hz=float(freq_hz), gamma_paper=float(gamma_paper),
               theta_min=float(theta.min()), theta_max=float(theta.max()), theta_mean=float(theta.mean()),
               theta_mean_rising=float(theta[rising].mean()), theta_mean_falling=float(theta[~rising].mean()),
               rms_deg=float(rad_to_deg(trace.rms_model_error[0])))
    params = dict(actuator=name, freq_hz=float(freq_hz), gamma_paper=float(gamma_paper), duration_s=float(duration_s),
                  bm=float(bm), amplitude=float(amplitude), seed=int(seed), pwm=pwm)
    return ExperimentResult("theta", params, [row], {"trace": trace})


def step_metrics(t, x, x_target, theta, dt):
    """Step-response metrics for one run (arrays at the full 1 kHz rate, radians).

    Returns a dict: ``ss_error_deg`` and ``ss_theta`` (means of x - x_d and of theta
    over the last 20 samples of a 40 Hz log, as the paper took its steady-state
    theta), ``overshoot_pct`` (peak beyond the target, % of the step) and
    ``settling_time_s`` (when a 10 ms moving average enters the band
    ``max(5 % step, 0.5 deg)`` for good; NaN if it never does).
    """
    log_every = max(1, int(round(1.0 / (RECORD_HZ_PAPER * dt))))
    logged = slice(len(x) - 1 - (STEADY_SAMPLES - 1) * log_every, None, log_every)  # the last 20 log samples
    sign = np.sign(x_target) or 1.0
    error = x - x_target
    smooth_n = max(1, int(round(SETTLING_SMOOTH_S / dt)))
    smoothed = np.convolve(error, np.ones(smooth_n) / smooth_n, mode="same")
    band = max(SETTLING_FRACTION * abs(x_target), deg_to_rad(SETTLING_MIN_DEG))
    outside = np.nonzero(np.abs(smoothed[: len(smoothed) - smooth_n]) > band)[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] >= len(smoothed) - smooth_n - 1:
        settling = float("nan")
    else:
        settling = float(t[outside[-1] + 1])
    overshoot = float(max(0.0, float(np.max(sign * x) - abs(x_target))) / abs(x_target) * 100.0)
    return dict(ss_error_deg=float(rad_to_deg(error[logged].mean())), overshoot_pct=overshoot,
                settling_time_s=settling, ss_theta=float(theta[logged].mean()))


def step_experiment(actuators=PAPER_ACTUATORS, steps_deg=PAPER_STEPS_DEG, gamma_paper: float = 0.02,
                    bm: float = 100.0, horizon_ticks: int = segment.HORIZON_TICKS_PAPER, duration_s: float = 8.0,
                    seed: int = 0, pwm: str = "averaged") -> ExperimentResult:
    """Fig. 5/6/7: steps to each angle, inverse dynamics open loop vs + MRAC.

    Both controllers run in one batch: open loop is the same law with gamma = 0 and
    theta held at 1 (tests prove it equals :func:`segment.inverse_dynamics`).
    """
    names = _actuator_names(actuators)
    _check_duration(duration_s, 2 * STEADY_WINDOW_S)
    grid = list(itertools.product(names, steps_deg, ("open_loop", "mrac")))
    gammas = np.array([gamma_paper if g[2] == "mrac" else 0.0 for g in grid])
    ctrl = segment.controller_params(gamma_paper=gammas, bm=bm)
    targets = deg_to_rad(np.array([g[1] for g in grid]))
    trace = rollout(segment.inverse_dynamics_mrac(horizon_ticks), ctrl, named_actuators([g[0] for g in grid]),
                    step(targets), duration_s, seed=seed, full_rate=True, pwm=pwm)
    rows = []
    for i, (name, target, mode) in enumerate(grid):
        metrics = step_metrics(trace.t, trace.x[i], targets[i], trace.theta[i], trace.dt)
        rows.append(dict(actuator=name, step_deg=float(target), controller=mode,
                         gamma_paper=float(gammas[i]), **metrics))
    params = dict(actuators=list(names), steps_deg=list(map(float, steps_deg)), gamma_paper=float(gamma_paper),
                  bm=float(bm), horizon_ticks=int(horizon_ticks), duration_s=float(duration_s), seed=int(seed),
                  pwm=pwm, settling_band=f"max({SETTLING_FRACTION:.0%} of step, {SETTLING_MIN_DEG} deg)")
    return ExperimentResult("step", params, rows, {"trace": trace, "grid": grid})


def knob_experiment(actuator: str = "1", gammas_paper=(0.0, 0.005, 0.02), duration_s: float = 60.0,
                    limit_deg: float = 30.0, bm: float = 100.0, seed: int = 0, pwm: str = "averaged") -> ExperimentResult:
    """Fig. 8/9: inverse dynamics + MRAC following a knob turned by hand (simulated).

    The same knob signal (from ``seed``) drives each gamma; gamma = 0 is the open-loop
    baseline. Rows give RMS(x - x_m) and RMS(x - x_d) in degrees and theta's range.
    """
    (name,) = _actuator_names([actuator])
    _check_duration(duration_s, 0.1)
    gammas = np.asarray(gammas_paper, dtype=float)
    n = gammas.size
    ref = knob(seed, duration_s, deg_to_rad(limit_deg))
    ctrl = segment.controller_params(gamma_paper=gammas, bm=bm)
    trace = rollout(segment.inverse_dynamics_mrac(), ctrl, named_actuators([name] * n), ref, duration_s,
                    seed=seed, pwm=pwm)
    rows = [dict(actuator=name, gamma_paper=float(g), rms_model_deg=float(rad_to_deg(trace.rms_model_error[i])),
                 rms_reference_deg=float(rad_to_deg(trace.rms_reference_error[i])),
                 theta_min=float(trace.theta_range[i, 0]), theta_max=float(trace.theta_range[i, 1]))
            for i, g in enumerate(gammas)]
    params = dict(actuator=name, gammas_paper=gammas.tolist(), duration_s=float(duration_s),
                  limit_deg=float(limit_deg), bm=float(bm), seed=int(seed), pwm=pwm)
    return ExperimentResult("knob", params, rows, {"trace": trace})


EXPERIMENTS = {"sine": sine_experiment, "theta": theta_experiment, "step": step_experiment, "knob": knob_experiment}

__all__ = ["EXPERIMENTS", "ExperimentResult", "Trace", "knob_experiment", "sine_experiment", "step_experiment",
           "step_metrics", "theta_experiment"]
