"""The independent-actuator half of ``tentacle experiment compare`` and the measures it shares.

Per adaptive law (:data:`segment.LAWS`), on the paper's actuators (:func:`sims.named_actuators`,
no coupling, so no coupled feedforward to compare):

* **sine** (Fig. 2-3): MRAC alone on ``u_c = 20 sin(2 pi f t)`` [duty units], ``b_m = 80``, over
  the paper's grid (actuators 1-3 x 0.5, 1, 2 Hz x gamma 0.005, 0.01, 0.02 x 3 trials,
  :func:`sims.trial_variation`), 30 s. The error is ``x - x_m`` (the paper's metric).
* **steps** (Fig. 6-7): steps from rest to +30 and -30 deg on actuator 3, ``b_m = 100``,
  gamma 0.02, 8 s. The u_c is eq. 9-10 planned at 100 Hz on a mirror of the reference model
  (:func:`tentacle.plan_setpoints`, horizon 10 ms: the paper's k = 10 at 1 kHz), held per
  update, so that every law (:func:`segment.adaptive_mrac`) runs on the same u_c; the error
  is ``x - x_d``. A step that does not settle gets a reason (:func:`step_limit_reason`).

Each law runs with its default gains (:func:`segment.law_gains`); ``lyapunov`` replaces the
MIT gain (gamma 0 there, whatever the grid's gamma).

Measures (shared with :mod:`tentacle._compare`): :func:`recovery_time` (a moving RMS back within
a factor of its level before a change) and :func:`step_limit_reason` (why a step stays short).
"""

from __future__ import annotations

import itertools
import math

import jax
import numpy as np

import segment
import sims
from segment.internal import check_positive

from ._plan import COORDINATOR_HZ, plan_setpoints

#: The sine grid's adaptation gains [1/(deg^2 s)]: the paper's, without 0 (no adaptation,
#: where every law is the same).
SINE_GAMMAS_PAPER = (0.005, 0.01, 0.02)
SINE_BM = segment.BM_SINE_PAPER
SINE_AMPLITUDE = 20.0
SINE_DURATION_S = 30.0
SINE_REPEATS = 3
STEPS_ACTUATOR = "3"
STEPS_DEG = (30.0, -30.0)
STEPS_GAMMA_PAPER = 0.02
STEPS_BM = segment.BM_STEP_PAPER
STEPS_DURATION_S = 8.0
#: A plant's moment counts as "at the limit" from this fraction of ``moment_limit`` on (the
#: soft knee approaches the limit only asymptotically: 30 duty units into a limit of 15 give 0.97).
MOMENT_AT_LIMIT = 0.95
#: The duty counts as saturated when it sits at a clamp this fraction of the steady window.
DUTY_SATURATED_FRACTION = 0.5
#: The window of :func:`recovery_time`'s moving RMS [s] and the factor it must come back within.
RECOVERY_WINDOW_S = 1.0
RECOVERY_FACTOR = 2.0
#: The steady window: the paper's last 20 samples of a 40 Hz log [s].
STEADY_WINDOW_S = 20 / segment.RECORD_HZ_PAPER


def actuator_ctrl(law: str, gamma_paper, bm: float) -> segment.ControllerParams:
    """Controller parameters of ``law`` with its default gains, gamma ``gamma_paper``
    [1/(deg^2 s)] (scalar or ``(N,)``), unless the law sets its own (``lyapunov``: 0)."""
    gains = segment.law_gains(law)
    if "gamma" in gains:
        gamma = np.broadcast_to(np.float32(gains.pop("gamma")), np.shape(gamma_paper))
        return segment.controller_params(gamma_si=gamma, bm=bm, law=law)
    return segment.controller_params(gamma_paper=gamma_paper, bm=bm, law=law)


def _saturated(duty) -> np.ndarray:
    duty = np.asarray(duty)
    return (duty <= segment.DUTY_MIN) | (duty >= segment.DUTY_MAX)


def _quantiles(values) -> tuple:
    v = np.asarray(values, float)
    return float(np.median(v)), float(np.percentile(v, 95))


def compare_sine(laws=segment.LAWS, *, actuators=sims.PAPER_ACTUATORS, freqs_hz=sims.PAPER_FREQS_HZ,
                 gammas_paper=SINE_GAMMAS_PAPER, repeats: int = SINE_REPEATS, duration_s: float = SINE_DURATION_S,
                 seed: int = 0, pwm: str = sims.PWM_MODES[0]) -> list:
    """One row per law: the sine grid (module docstring) in one batched rollout, every law on
    the same trials. Row: ``segment_rms_deg`` (p50, p95 over the grid's runs of RMS(x - x_m)
    [deg], the 40 Hz log), ``ss_error_deg`` (median over the runs of |mean(x - x_m)|, the
    bias), ``theta_min``/``theta_max``, ``duty_saturated`` (fraction of samples at a clamp)."""
    grid = list(itertools.product(actuators, freqs_hz, gammas_paper, range(int(repeats))))
    n = len(grid)
    plants = sims.trial_variation(sims.named_actuators([g[0] for g in grid]), seed=seed + 1)
    plants = sims.PlantParams(*(np.tile(np.asarray(a), len(laws)) for a in plants))
    ctrls = [actuator_ctrl(law, np.array([g[2] for g in grid]), SINE_BM) for law in laws]
    ctrl = _concat(ctrls, n)
    ref = sims.sine(SINE_AMPLITUDE, np.tile(np.array([g[1] for g in grid], float), len(laws)))
    trace = sims.rollout(segment.adaptive_mrac(), ctrl, plants, ref, duration_s, seed=seed, pwm=pwm)
    rows = []
    for k, law in enumerate(laws):
        cols = slice(k * n, (k + 1) * n)
        err = np.degrees(trace.x[cols] - trace.x_m[cols])
        rms = np.degrees(trace.rms_model_error[cols])
        rows.append(dict(scenario="sine", law=law, feedforward="none (u_c given: MRAC alone, Fig. 2-3)",
                         runs=n, tip_rms_mm=None, segment_rms_deg=_quantiles(rms),
                         ss_error_deg=float(np.median(np.abs(err.mean(axis=1)))),
                         theta_min=float(trace.theta[cols].min()), theta_max=float(trace.theta[cols].max()),
                         duty_saturated=float(_saturated(trace.duty[cols]).mean())))
    return rows


def _concat(ctrls: list, n: int) -> segment.ControllerParams:
    """Per-law controller parameters ``(n,)`` (or scalars) joined along the batch, ``(len * n,)``."""
    return jax.tree.map(lambda *a: np.concatenate([np.broadcast_to(np.asarray(x), (n,)) for x in a]), *ctrls)


def step_setpoints(model: segment.ReferenceModelParams, targets_rad, duration_s: float, dt: float):
    """u_c [duty units] ``(T_c, N)`` at :data:`tentacle.COORDINATOR_HZ` toward steps from rest to
    ``targets_rad`` ``(N,)`` at t = 0: eq. 9-10 on a mirror of the reference model
    (:func:`tentacle.plan_setpoints`), the row held for a coordinator period. Returns
    ``(u_c, every)``, ``every`` the ticks per row."""
    every = int(round(1.0 / (COORDINATOR_HZ * dt)))
    rows = int(math.ceil(duration_s * COORDINATOR_HZ)) + 1
    x_d = np.broadcast_to(np.asarray(targets_rad, float)[None, :], (rows, np.size(targets_rad)))
    return plan_setpoints(model, x_d, every, dt)[0], every


def compare_steps(laws=segment.LAWS, *, actuator: str = STEPS_ACTUATOR, plant: sims.PlantParams | None = None,
                  steps_deg=STEPS_DEG, duration_s: float = STEPS_DURATION_S, seed: int = 0,
                  pwm: str = sims.PWM_MODES[0]) -> list:
    """One row per law and step (module docstring) on ``actuator`` (or ``plant``, one actuator's
    :class:`sims.PlantParams`, scalars or ``(1,)``). Row: ``step_deg``, ``reached`` (the step
    settled into the paper's band, :func:`sims.step_metrics`), ``reason`` (None when reached,
    else :func:`step_limit_reason`), ``ss_error_deg``, ``segment_rms_deg`` (RMS(x - x_d) over the
    run [deg], as p50 = p95 of one run), ``settling_time_s``, ``overshoot_pct``, ``final_deg``,
    ``theta_min``/``theta_max``, ``duty_saturated``."""
    label = str(actuator) if plant is None else "given"
    plant = sims.named_actuators([actuator]) if plant is None else plant
    plant = sims.plant_params(**{k: np.reshape(np.asarray(v, float), (-1,))[:1] for k, v in plant._asdict().items()})
    steps = np.asarray(steps_deg, float)
    n = len(laws) * steps.size
    plants = sims.PlantParams(*(np.repeat(np.asarray(a), n) for a in plant))
    ctrls = [actuator_ctrl(law, np.full(steps.size, STEPS_GAMMA_PAPER), STEPS_BM) for law in laws]
    ctrl = _concat(ctrls, steps.size)
    dt = float(np.asarray(ctrl.dt_s).reshape(-1)[0])
    targets = np.radians(np.tile(steps, len(laws)))
    u_c, every = step_setpoints(ctrls[0].model, targets, duration_s, dt)
    ref = sims.samples(u_c, every * dt)
    trace = sims.rollout(segment.adaptive_mrac(), ctrl, plants, ref, duration_s, seed=seed, full_rate=True, pwm=pwm)
    rows = []
    for i, (law, step_deg) in enumerate(itertools.product(laws, steps)):
        m = sims.step_metrics(trace.t, trace.x[i], targets[i], trace.theta[i], trace.dt)
        reached = math.isfinite(m["settling_time_s"])
        reason = None if reached else step_limit_reason(trace.x[i], targets[i], trace.duty[i], plant, trace.dt)
        err = np.degrees(trace.x[i] - targets[i])
        rms = float(np.sqrt(np.mean(err**2)))
        rows.append(dict(scenario="steps", law=law, feedforward="eq9-10", step_deg=float(step_deg),
                         actuator=label, runs=1, tip_rms_mm=None,
                         segment_rms_deg=(rms, rms), ss_error_deg=m["ss_error_deg"], reached=reached, reason=reason,
                         settling_time_s=m["settling_time_s"], overshoot_pct=m["overshoot_pct"],
                         final_deg=float(np.degrees(np.mean(trace.x[i][-int(STEADY_WINDOW_S / trace.dt):]))),
                         theta_min=float(trace.theta[i].min()), theta_max=float(trace.theta[i].max()),
                         duty_saturated=float(_saturated(trace.duty[i]).mean())))
    return rows


def chamber_moment(duty, plant: sims.PlantParams):
    """``(u, m)`` [duty units]: the valves' input ``gain (duty - 50) + bias`` and the moment
    ``soft_limit(u, moment_limit)`` the chambers make of a duty [%] (the plant chain of
    :mod:`sims._plant` without the dead time and the drift); ``plant``'s leaves broadcast against ``duty``."""
    u = np.clip(np.asarray(duty, float), segment.DUTY_MIN, segment.DUTY_MAX) - segment.DUTY_CENTER
    u = np.where(u >= 0.0, np.asarray(plant.gain_pos), np.asarray(plant.gain_neg)) * u + np.asarray(plant.bias_duty)
    return u, sims.soft_limit(u, np.asarray(plant.moment_limit, float))


def step_limit_reason(x, x_target: float, duty, plant: sims.PlantParams, dt: float) -> str:
    """Why a step to ``x_target`` [rad] stays short, from its last :data:`STEADY_WINDOW_S` at
    tick ``dt`` [s] (``x`` [rad] and ``duty`` [%], ``(T,)``) and the actuator's ``plant``.

    The moment the chambers produce, ``soft_limit(gain (duty - 50) + bias, moment_limit)`` (the
    plant chain of :mod:`sims._plant`, the dead time and drift left out: the window is steady),
    is compared with ``moment_limit``: ``"moment limit"`` when its mean magnitude is at least
    :data:`MOMENT_AT_LIMIT` of it while the error stays; else ``"duty limit"`` when the duty
    sits at a clamp (20 or 80 %) :data:`DUTY_SATURATED_FRACTION` of the window or more; else
    ``"not settled"`` (the law itself).
    """
    n = max(1, int(round(STEADY_WINDOW_S / check_positive("dt", dt))))
    duty = np.asarray(duty, float)[-n:]
    p = sims.PlantParams(*(float(np.reshape(np.asarray(v, float), (-1,))[0]) for v in plant))
    u, moment = chamber_moment(duty, p)
    toward = np.sign(x_target - np.mean(np.asarray(x, float)[-n:])) * np.sign(np.mean(u)) >= 0
    if toward and np.mean(np.abs(moment)) >= MOMENT_AT_LIMIT * p.moment_limit:
        return "moment limit"
    if np.mean(_saturated(duty)) >= DUTY_SATURATED_FRACTION:
        return "duty limit"
    return "not settled"


def moving_rms(t, error, window_s: float = RECOVERY_WINDOW_S) -> np.ndarray:
    """The trailing moving RMS of ``error`` ``(R,)`` or ``(R, B)`` at sample times ``t``
    ``(R,)`` [s], evenly spaced: the RMS over the last ``window_s`` (fewer samples at the start)."""
    t = np.asarray(t, float)
    e2 = np.asarray(error, float) ** 2
    e2 = e2.reshape(e2.shape[0], -1)
    n = max(1, int(round(check_positive("window_s", window_s) / (t[1] - t[0]))))
    csum = np.concatenate([np.zeros((1, e2.shape[1])), np.cumsum(e2, axis=0)])
    idx = np.arange(1, e2.shape[0] + 1)
    lo = np.maximum(idx - n, 0)
    out = np.sqrt(np.maximum(csum[idx] - csum[lo], 0.0) / (idx - lo)[:, None])
    return out.reshape(np.shape(error))


def recovery_time(t, error, t_change: float, *, window_s: float = RECOVERY_WINDOW_S,
                  factor: float = RECOVERY_FACTOR, since_s: float = 0.0) -> np.ndarray:
    """The time [s] after ``t_change`` until the moving RMS of ``error`` (:func:`moving_rms`,
    trailing ``window_s``) is back within ``factor`` times the RMS of ``error`` over ``[since_s,
    t_change)``, and stays there to the end: 0 when it never leaves, ``inf`` when it is not
    back by the end. ``error``: ``(R,)`` or ``(R, B)`` at times ``t`` ``(R,)``; the result is
    ``()`` or ``(B,)``.

    A 1 s burst at 10 s; back once fewer than 3 of the 0.5 s window's 20 samples lie in it (3 lift
    the moving RMS above twice the level before):

    >>> import numpy as np, tentacle
    >>> t = np.arange(0.0, 20.0, 0.025)
    >>> e = np.where((t >= 10.0) & (t < 11.0), 5.0, 1.0)
    >>> round(float(tentacle.recovery_time(t, e, 10.0, window_s=0.5)), 3)
    1.425
    """
    t = np.asarray(t, float)
    error = np.asarray(error, float)
    before = (t >= since_s) & (t < t_change)
    if not before.any() or not np.any(t >= t_change):
        raise ValueError(f"t_change = {t_change:g} s must have samples before it (from since_s = {since_s:g} s) "
                         "and after it")
    pre = np.sqrt(np.mean(error[before] ** 2, axis=0))
    over = moving_rms(t, error, window_s) > factor * pre
    after = t >= t_change
    over = over[after].reshape(int(after.sum()), -1)
    times = t[after]
    out = np.zeros(over.shape[1])
    for j in range(over.shape[1]):
        late = np.nonzero(over[:, j])[0]
        if late.size == 0:
            continue
        last = late[-1]
        out[j] = math.inf if last == len(times) - 1 else times[last + 1] - t_change
    return out.reshape(np.shape(pre))
