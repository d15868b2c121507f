"""``tentacle sim``: the main job: a tentacle's tip follows a path under inverse dynamics + MRAC.

The run: read the description (default: the shipped 8-segment tentacle), draw ``batch``
tentacles (the first as described, the others with fabrication variance per segment),
plan the path (IK, then the coordinator's u_c per 10 ms: eq. 9-10 of :mod:`tentacle._plan`, or the
whole tentacle's inverse dynamics, :func:`tentacle.plan_channels`, by the description's
``feedforward`` or the ``feedforward`` argument), and
simulate them on the coupled plant (:mod:`tentacle._rollout`) twice in one batch: with
MRAC (the description's gamma, or ``gamma_paper``) and without it (gamma = 0: the
inverse-dynamic feedforward alone, theta held at 1). The summary compares their tip
errors, as RMS over the run after the blend from rest; with the coordinator's tip-payload
estimate (two-channel, ``payload_gain``) it also gives the estimate at the end
(``payload_estimate_kg``, the MRAC half's median).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

import segment
import sims
from segment.internal import (
    ParameterError,
    check_float32,
    check_nonnegative,
    check_positive,
    check_positive_int,
    check_seed,
)

from . import _plan
from ._chain import Geometry, geometry
from ._description import Tentacle, batch_plants, read_tentacle, resize, with_law
from ._description_checks import check_feedforward
from ._dynamics import COUPLINGS
from ._feedforward import model_geometry, plan_channels
from ._payload import PayloadAdaptation, check_payload_gain, payload_adaptation
from ._plan import plan_path
from ._rollout import TentacleTrace, check_memory, check_ticks, rollout_memory, segment_columns, tentacle_rollout

#: Controllers ``tentacle sim --controller`` shows (the other always runs beside it).
SIM_CONTROLLERS = ("inverse_dynamics_mrac", "inverse_dynamics")


class TentacleSimPlan(NamedTuple):
    """A validated run, built before any output is opened."""

    tentacle: Tentacle
    plan: _plan.Plan
    setpoints: np.ndarray  # u_c (T_c, S)
    setpoint_every: int  # ticks per coordinator update
    plants: sims.PlantParams  # (S, 2B): the batch twice, with and without MRAC
    ctrl: segment.ControllerParams  # (S, 2B)
    geometry: Geometry
    parameters: dict
    u_ff: np.ndarray | None = None  # the second channel (T_c, S) with feedforward "two-channel", else None
    payload: PayloadAdaptation | None = None  # the coordinator's payload estimate, (T_c, S) rows, gain (2B,)


class TentacleSimResult(NamedTuple):
    """The trace, the tips [m] ``(R, 3, 2B)``, the goal ``(R, 3)``, the desired angles at the
    recorded times ``(R, S)`` [rad] and the summary."""

    trace: TentacleTrace
    tips: np.ndarray
    goal: np.ndarray
    x_d: np.ndarray
    summary: dict


#: Bytes per plan sample (100 Hz) and segment at the planner's peak: the path's angles and
#: their blend from rest (float64), their float32 copy, the targets, u_c and the mirrored x_m
#: (float32), and the angles resampled at the recorded times (float64).
PLAN_SAMPLE_BYTES = 3 * 8 + 4 * 4
#: Bytes per recorded sample and segment of the shown tentacle for the outputs: the backbone
#: points drawn (17 per segment, x, y, z in float32), twice (the array and the recording's copy).
DRAW_SAMPLE_BYTES = 2 * 17 * 3 * 4


def tentacle_sim_memory(n_seg: int, batch: int, duration_s: float, coupling: str, dt: float) -> dict:
    """The peak memory of a ``tentacle sim`` run by part [bytes]: the rollout's (records, state,
    compiling, for the ``2 batch`` tentacles), the plan and the setpoints every tentacle reads
    ``(T_c, S, 2B)``, and the outputs' drawing."""
    n_ticks = sims.tick_count(duration_s, dt)
    every = max(1, int(round(1.0 / (segment.RECORD_HZ_PAPER * dt))))
    records = -(-n_ticks // every)
    plan_samples = int(round(duration_s * _plan.COORDINATOR_HZ)) + 1
    parts = rollout_memory(n_seg, 2 * batch, records, coupling)
    parts["plan"] = float(PLAN_SAMPLE_BYTES) * plan_samples * n_seg + 4.0 * plan_samples * n_seg * 2 * batch
    parts["drawing"] = float(DRAW_SAMPLE_BYTES) * records * n_seg
    return parts


def plan_tentacle_sim(config=None, *, segments: int | None = None, batch: int = 1, coupling: str = "full",
                      trajectory: str = "figure-eight", duration_s: float = 20.0,
                      controller: str = "inverse_dynamics_mrac", gamma_paper: float | None = None,
                      bm: float | None = None, seed: int = 0, angles_csv=None, waypoints_csv=None,
                      pwm: str = sims.PWM_MODES[0], feedforward: str | None = None,
                      law: str | None = None, balance: str | None = None,
                      payload_gain: float | None = None) -> TentacleSimPlan:
    """Check every argument, read the description and plan the path; ``ValueError`` for bad ones.

    ``gamma_paper`` (1/(deg^2 s)) and ``bm`` (the reference model's gain b_m) replace every
    segment's own when given; ``pwm`` is the valves' PWM (:data:`sims.PWM_MODES`);
    ``feedforward`` (:data:`tentacle.FEEDFORWARDS`) replaces the description's, ``law``
    (:data:`segment.LAWS`) every segment's adaptive law, with the law's default gains
    (:func:`tentacle.with_law`); ``balance`` (:data:`tentacle.BALANCES`) how a tip path's poses
    are chosen (default: :func:`tentacle.default_balance` of the feedforward); ``payload_gain``
    [1/s] the description's ``payload_gain_per_s`` (the coordinator's payload estimate, which
    corrects the two-channel plan: :mod:`tentacle._payload`). Before
    anything large is allocated, the run's memory (:func:`tentacle_sim_memory`) is checked
    against what the machine has available.
    """
    batch = check_positive_int("batch", batch)
    duration_s = float(check_positive("duration_s", duration_s))
    if coupling not in COUPLINGS:
        raise ValueError(f"unknown coupling {coupling!r}; choose one of {', '.join(COUPLINGS)}")
    if controller not in SIM_CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose one of {', '.join(SIM_CONTROLLERS)}")
    if pwm not in sims.PWM_MODES:
        raise ValueError(f"unknown PWM mode {pwm!r}; choose from {', '.join(sims.PWM_MODES)}")
    if feedforward is not None:
        check_feedforward(feedforward)
    if law is not None and law not in segment.LAWS:
        raise ParameterError("law", f"law must be one of {', '.join(segment.LAWS)}, got {law!r}")
    seed = check_seed(seed)
    if duration_s <= _plan.RAMP_S:
        raise ParameterError("duration_s", f"duration_s must be longer than the {_plan.RAMP_S:g} s blend from rest, "
                                           f"got {duration_s:g}")
    gamma_si = None
    if gamma_paper is not None:
        # The loop adapts in float32: 1e39 overflowed to inf, and the run went on with MRAC doing
        # nothing (the same tip error with and without it).
        gamma_si = check_float32("gamma", segment.gamma_from_paper(check_nonnegative("gamma_paper", gamma_paper)),
                                 f"gamma_paper = {gamma_paper!r}")
    if bm is not None:
        bm = check_float32("bm", check_positive("bm", bm))
    tentacle = read_tentacle(config)
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    check_ticks("duration_s", duration_s, dt)  # the tick counter's limit, before the memory it would take
    n_seg = len(tentacle.lengths_m) if segments is None else check_positive_int("segments", segments)
    check_memory(tentacle_sim_memory(n_seg, batch, duration_s, coupling, dt), _what(n_seg, batch, duration_s))
    if segments is not None:
        tentacle = resize(tentacle, n_seg, seed)
    if law is not None:
        tentacle = with_law(tentacle, law)
    ctrl = tentacle.controllers
    if gamma_si is not None:
        ctrl = ctrl._replace(gamma=np.broadcast_to(gamma_si, np.shape(ctrl.gamma)).astype(np.float32))
    if bm is not None:
        ctrl = ctrl._replace(model=ctrl.model._replace(bm=np.broadcast_to(bm, np.shape(ctrl.model.bm))
                                                       .astype(np.float32)))
    every = int(round(1.0 / (_plan.COORDINATOR_HZ * dt)))
    feedforward = tentacle.feedforward if feedforward is None else feedforward
    tentacle = tentacle._replace(feedforward=feedforward)
    if payload_gain is not None:
        tentacle = tentacle._replace(payload_gain_per_s=check_payload_gain(payload_gain, feedforward))
    balance = _plan.check_balance(balance, feedforward)
    plan, trajectory, scale = plan_path(tentacle, trajectory, duration_s, seed, angles_csv, waypoints_csv,
                                        balance=balance)
    # The coordinator's model: the description's tentacle (lumped masses, its nominal plants),
    # whatever the simulated plant's coupling and the batch's fabrication variance.
    setpoints, u_ff = plan_channels(ctrl.model, model_geometry(tentacle), tentacle.plants, plan.x_d, every, dt,
                                    feedforward=feedforward)
    plants = batch_plants(tentacle, batch, seed)
    plants = jax.tree.map(lambda a: np.concatenate([a, a], axis=1), plants)
    with_mrac = np.concatenate([np.ones(batch), np.zeros(batch)])[None, :]
    ctrl = segment_columns(ctrl)
    # The open-loop half adapts nothing: every adaptation gain off (sigma then leaves theta at theta_init).
    gains = ctrl.gains._replace(gamma_bias=np.asarray(ctrl.gains.gamma_bias) * with_mrac,
                                gamma_lyapunov=np.asarray(ctrl.gains.gamma_lyapunov) * with_mrac)
    ctrl = ctrl._replace(gamma=np.asarray(ctrl.gamma) * with_mrac, gains=gains)
    a1 = np.asarray(plants.a1)
    geo = geometry(tentacle.lengths_m[:, None], tentacle.twists_rad[:, None], tentacle.masses_kg[:, None],
                   tentacle.tip_payload_kg, tentacle.stiffness_nm_per_rad[:, None], a1, tentacle.gravity_m_s2)
    parameters = dict(config=tentacle.source, segments=n_seg, batch=batch, coupling=coupling,
                      trajectory=trajectory, duration_s=duration_s, controller=controller, seed=int(seed),
                      gamma_paper=None if gamma_paper is None else float(gamma_paper),
                      bm=None if bm is None else float(bm), pwm=pwm, feedforward=feedforward,
                      coordinator_hz=_plan.COORDINATOR_HZ, unreachable_goals=plan.unreachable,
                      path_scale=scale if trajectory in ("figure-eight", "circle") else None,
                      balance=balance if angles_csv is None and trajectory != "knob" else None)
    laws = sorted(set(tentacle.laws)) if tentacle.laws else [segment.LAWS[0]]
    parameters["laws"] = laws
    payload = None
    if feedforward == "two-channel" and tentacle.payload_gain_per_s > 0.0:  # a feedback: the MRAC half only
        payload = payload_adaptation(tentacle, plan.x_d, every, dt)
        payload = payload._replace(gain=(payload.gain * with_mrac[0]).astype(np.float32))
    parameters["payload_gain_per_s"] = float(tentacle.payload_gain_per_s) if payload is not None else 0.0
    return TentacleSimPlan(tentacle, plan, setpoints, every, plants, ctrl, geo, parameters,
                           u_ff if feedforward == "two-channel" else None, payload)


def _what(n_seg: int, batch: int, duration_s: float) -> str:
    return (f"a tentacle run of {n_seg} segments x {2 * batch} tentacles (with and without MRAC) over "
            f"{duration_s:g} s")


def _distribution(values) -> dict:
    v = np.asarray(values, float)
    return dict(mean=float(v.mean()), std=float(v.std()), p10=float(np.percentile(v, 10)),
                p50=float(np.median(v)), p90=float(np.percentile(v, 90)), max=float(v.max()))


def run_tentacle_sim(plan: TentacleSimPlan, progress=None) -> TentacleSimResult:
    """Simulate the planned batch and summarize it (see the module docstring)."""
    p = plan.parameters
    batch = p["batch"]
    trace = tentacle_rollout(plan.ctrl, plan.plants, plan.geometry, plan.setpoints,
                             plan.setpoint_every, p["duration_s"],
                             coupling=p["coupling"], seed=p["seed"], pwm=p.get("pwm", sims.PWM_MODES[0]),
                             chunk_s=min(5.0, p["duration_s"]), progress=progress, feedforward=plan.u_ff,
                             controller=plan.tentacle.controller, payload=plan.payload)
    tentacle = plan.tentacle
    r, s, nb = trace.q.shape
    q_flat = np.moveaxis(trace.q, 2, 1).reshape(r * nb, s)
    tips = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, q_flat).reshape(r, nb, 3).transpose(0, 2, 1)
    x_d = _plan.resample(plan.plan.t, plan.plan.x_d, trace.t)
    if np.all(np.isfinite(plan.plan.tip_goal)):
        goal = _plan.resample(plan.plan.t, plan.plan.tip_goal, trace.t)
        goal = np.where((trace.t < _plan.RAMP_S)[:, None], np.nan, goal)
    else:
        goal = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, x_d)
    after = trace.t >= _plan.RAMP_S
    err = np.linalg.norm(tips[after] - goal[after][:, :, None], axis=1)  # (R', 2B)
    tip_rms_mm = 1e3 * np.sqrt(np.mean(err**2, axis=0))
    mrac, open_loop = tip_rms_mm[:batch], tip_rms_mm[batch:]
    shown = 0 if p["controller"] == "inverse_dynamics_mrac" else batch
    rows = []
    for i in range(s):
        x, x_m, theta = trace.x[after, i, shown], trace.x_m[after, i, shown], trace.theta[:, i, shown]
        duty = trace.duty[:, i, shown]
        rows.append(dict(segment=i, rms_deg=float(np.degrees(np.sqrt(np.mean((trace.q[after, i, shown]
                                                                               - x_d[after, i]) ** 2)))),
                         rms_model_deg=float(np.degrees(np.sqrt(np.mean((x - x_m) ** 2)))),
                         theta_min=float(theta.min()), theta_max=float(theta.max()),
                         duty_saturated=float(np.mean((duty <= segment.DUTY_MIN) | (duty >= segment.DUTY_MAX)))))
    summary = dict(parameters=p, tip_rms_mm=dict(mrac=float(np.median(mrac)), open_loop=float(np.median(open_loop))),
                   segments=rows)
    if trace.payload_kg is not None:  # the coordinator's tip-payload estimate at the end, the MRAC half's median
        summary["payload_estimate_kg"] = float(np.median(trace.payload_kg[:batch]))
    if batch > 1:
        summary["tip_rms_mm_distribution"] = dict(mrac=_distribution(mrac), open_loop=_distribution(open_loop),
                                                  mrac_better_fraction=float(np.mean(mrac < open_loop)))
    return TentacleSimResult(trace, tips, goal, x_d, summary)
