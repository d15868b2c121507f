"""``tentacle experiment compare``: every adaptive law x scenario x feedforward, in one comparison.

Rows (one per law, scenario and feedforward that can run; the independent actuators have no
coupled feedforward, and their rows say so in ``not_run`` rather than repeat themselves):

=================  ==============================================  ================================
scenario           what runs                                       feedforward
=================  ==============================================  ================================
``sine``           the paper's sine grid, MRAC alone               u_c given (Fig. 2-3)
``steps``          steps to +/-30 deg on the paper's actuator 3    eq9-10 (planned, 100 Hz)
``knob``           the tentacle on knob angles                     eq9-10, two-channel
``figure-eight``   the tentacle's tip on a figure-eight            eq9-10, two-channel
``payload``        the figure-eight, the tip payload doubling at   eq9-10, two-channel
                   ``payload_switch_s`` (10 s)
=================  ==============================================  ================================

With ``identify=True`` the tentacle scenarios also have the rows :data:`IDENTIFIED`
(``"two-channel, identified"``): each held-out tentacle identified from its first seconds
(:func:`tentacle.identify_tentacles`), its two-channel plan made on its own fit: the tip path's
poses balanced on its own duty demand (:func:`tentacle.rebalance_plan`) and its inputs planned on
its own lumped model, as ``tentacle sim`` plans a fitted description.

The actuator scenarios are :mod:`tentacle._compare_actuators`. The tentacle scenarios run on
**held-out tentacles** only: ``batch`` draws of fabrication variance
(:func:`tentacle.batch_plants`) from the fabrication seed ``held_out_seed``, default
:data:`HELD_OUT_SEED` = 9001, the nominal tentacle (the draw's first) left out. ``tentacle tune``
trains on other seeds: a seed it trains on is not held out. The plant is the distributed-mass
model (``coupling="distributed"``), the coordinator plans on the lumped model
(:func:`tentacle.model_geometry`) with the description's nominal plants, as ``tentacle sim``
does; every law x feedforward x scenario x tentacle runs in one batched rollout
(:func:`tentacle.tentacle_rollout`, the segments on :func:`segment.adaptive_mrac`: a batch mixes
laws, and the MIT rows compute what :func:`segment.mrac` computes, bit for bit), each held-out
tentacle with the same sensor noise in every row (``noise_seeds``). In the payload
scenario the simulated tip payload doubles at ``payload_switch_s`` (``geometry_after``) while the
coordinator keeps planning with the described one.

Metrics per row (``None`` where a scenario has none): ``tip_rms_mm`` ``[p50, p95]`` over the
held-out batch of each tentacle's tip RMS after the :data:`tentacle.RAMP_S` blend [mm];
``segment_rms_deg`` ``[p50, p95]`` of the RMS over segments and time of ``q - x_d`` [deg];
``ss_error_deg``: the median over the batch of the largest |mean(q - x_d)| over the segments
(the bias; on steps, the paper's steady-state error); ``theta_min``, ``theta_max`` over
everything; ``duty_saturated``: the fraction of samples at a duty clamp (20 or 80 %: +/-30 duty
units of authority), ``duty_saturated_by_segment`` the same per segment, base to tip;
``moment_at_limit``: the fraction of segment samples whose chambers' moment is at
:data:`MOMENT_AT_LIMIT` of the plant's ``moment_limit`` or beyond
(:func:`tentacle._compare_actuators.chamber_moment`); ``tentacles_saturated``: the fraction of
tentacles with a segment at a duty clamp or the moment limit 10 % of the run or more (a path
beyond what a fabricated segment can hold); ``recovery_s`` ``[p50, p95]`` (payload):
:func:`tentacle.recovery_time` of the tip error, 1 s moving RMS back within 2x its level before
the change; the figure-eight rows carry the same measure with no change at the same time as
``control_recovery_s`` (what the path alone does to it); ``payload_estimate_kg`` ``[p50, p95]``
(the coupled rows with ``payload_gain`` above 0): the coordinator's tip-payload estimate at the
end, beyond the described payload.

``targets``: figure-eight tip RMS p50 <= 4 mm and p95 <= 8 mm with the best law (the lowest p50)
and the coupled (two-channel) feedforward; the steps to +30 deg on actuator 3 reached by the
best law, or its reason ``"moment limit"``; the payload recovery p50 <= 2 s with that best law.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

import segment
import sims
import sims.internal
from segment.internal import ParameterError, check_positive, check_positive_int, check_seed

from . import _plan
from ._chain import geometry
from ._compare_actuators import (
    MOMENT_AT_LIMIT,
    RECOVERY_FACTOR,
    RECOVERY_WINDOW_S,
    SINE_DURATION_S,
    STEADY_WINDOW_S,
    STEPS_DURATION_S,
    chamber_moment,
    compare_sine,
    compare_steps,
    recovery_time,
)
from ._coupled_fit import IDENT_ITERATIONS, IDENT_S, identify_tentacles
from ._description import batch_plants, read_tentacle, resize, with_law
from ._feedforward import model_geometry, plan_channels
from ._payload import PAYLOAD_GAIN_DEFAULT, PayloadAdaptation, check_payload_gain, payload_adaptation
from ._plan import default_balance, plan_path, rebalance_plan
from ._rollout import segment_columns, tentacle_rollout

#: The fabrication seed of the held-out tentacles (:func:`tentacle.batch_plants`); ``tentacle
#: tune`` must train on other seeds.
HELD_OUT_SEED = 9001
#: Held-out tentacles per law, feedforward and tentacle scenario by default: the whole default
#: comparison takes a few minutes on 2 CPU cores (``--batch 256`` for the p95 of record).
DEFAULT_BATCH = 8
ACTUATOR_SCENARIOS = ("sine", "steps")
TENTACLE_SCENARIOS = ("knob", "figure-eight", "payload")
SCENARIOS = ACTUATOR_SCENARIOS + TENTACLE_SCENARIOS
#: The tentacle scenarios' feedforwards: eq. 9-10 per segment, and the coupled two-channel one.
COMPARE_FEEDFORWARDS = ("eq9-10", "two-channel")
#: The two-channel feedforward planned on each held-out tentacle's own identified segments
#: (``identify=True``: :func:`tentacle.fit_coupled` of its first seconds).
IDENTIFIED = "two-channel, identified"
PLANT_COUPLING = "distributed"
PAYLOAD_SWITCH_S = 10.0
PAYLOAD_FACTOR = 2.0
#: The row name of the laws and gains of a tuned description (``tuned=``).
TUNED = "tuned"
TARGETS = dict(figure_eight_tip_rms_mm=4.0, figure_eight_p95_mm=8.0, steps_deg=30.0, payload_recovery_s=2.0)


class Comparison(NamedTuple):
    """What :func:`compare` returns (JSON-ready): ``rows`` (dicts, module docstring),
    ``targets`` (dicts: ``name``, ``target``, ``measured``, ``passed``, ``row``), ``not_run``
    (dicts: ``scenario``, ``feedforward``, ``reason``) and ``parameters``."""

    rows: list
    targets: list
    not_run: list
    parameters: dict

    def to_json(self) -> dict:
        return {"experiment": "compare", "parameters": self.parameters, "rows": self.rows,
                "targets": self.targets, "not_run": self.not_run}


def _names(parameter: str, given, known) -> tuple:
    given = tuple(given)
    for name in given:
        if name not in known:
            raise ParameterError(parameter, f"{parameter}: unknown {name!r}; choose from {', '.join(known)}")
    if not given or len(set(given)) != len(given):
        raise ParameterError(parameter, f"{parameter} must name at least one entry, none twice, got {list(given)}")
    return given


def held_out_plants(tentacle, batch: int, seed: int = HELD_OUT_SEED) -> sims.PlantParams:
    """``(S, batch)`` plants of held-out tentacles: :func:`tentacle.batch_plants` of ``batch + 1``
    from the fabrication seed ``seed``, the first (the nominal tentacle) left out."""
    plants = batch_plants(tentacle, check_positive_int("batch", batch) + 1, check_seed(seed, "seed"))
    return jax.tree.map(lambda a: np.asarray(a)[:, 1:], plants)


def compare(config=None, *, laws=segment.LAWS, scenarios=SCENARIOS, batch: int = DEFAULT_BATCH,
            duration_s: float = 20.0, tuned=None, held_out_seed: int = HELD_OUT_SEED, seed: int = 0,
            segments: int | None = None, payload_switch_s: float | None = None,
            sine_duration_s: float = SINE_DURATION_S, steps_duration_s: float = STEPS_DURATION_S,
            pwm: str = sims.PWM_MODES[0], identify: bool = False, ident_s: float = IDENT_S,
            ident_iterations: int = IDENT_ITERATIONS, payload_gain: float = PAYLOAD_GAIN_DEFAULT,
            progress=None) -> Comparison:
    """Run the comparison (module docstring); ``ValueError`` (a :class:`segment.ParameterError`
    naming the parameter) for a bad argument, before anything runs.

    Args:
        config: the tentacle description (default: the shipped one); ``segments``: resize it.
        laws: :data:`segment.LAWS` names; ``tuned``: a description (``tentacle tune
            --write-config``) whose per-segment laws and gains add rows ``"tuned"`` to the tentacle
            scenarios (the rest of the tentacle is ``config``'s, so every row runs on the same
            held-out tentacles).
        scenarios: :data:`SCENARIOS` names; ``batch``: held-out tentacles per row;
            ``duration_s``: the tentacle scenarios' run [s]; ``payload_switch_s``: when the payload
            doubles [s] (default :data:`PAYLOAD_SWITCH_S`, or halfway from the blend to the end of a run
            shorter than 20 s); ``sine_duration_s``, ``steps_duration_s``: the actuator scenarios' runs.
        held_out_seed: the fabrication seed of the held-out tentacles; ``seed``: the path's
            (knob) and the sensor noise's seed; ``pwm``: :data:`sims.PWM_MODES`.
        identify: also the rows :data:`IDENTIFIED`: each held-out tentacle identified first
            (:func:`tentacle.identify_tentacles`: the first ``ident_s`` [s] of its figure-eight,
            ``ident_iterations`` Adam steps, another sensor noise than the scored runs'), its
            two-channel plan (poses and inputs) made on its own fit; the targets count them as the coupled
            feedforward they are.
        payload_gain: the coordinator's payload estimate in the coupled rows (two-channel and
            identified), ``gamma_p`` [1/s] (:mod:`tentacle._payload`; 0: off).
        progress: ``progress(done_s, total_s)`` of the tentacle rollout.
    """
    laws = _names("laws", laws, segment.LAWS)
    payload_gain = check_payload_gain(payload_gain)
    scenarios = _names("scenarios", scenarios, SCENARIOS)
    batch = check_positive_int("batch", batch)
    duration_s = float(check_positive("duration_s", duration_s))
    seed, held_out_seed = check_seed(seed), check_seed(held_out_seed, "held_out_seed")
    if pwm not in sims.PWM_MODES:
        raise ParameterError("pwm", f"pwm must be one of {', '.join(sims.PWM_MODES)}, got {pwm!r}")
    tentacle_scenarios = [s for s in TENTACLE_SCENARIOS if s in scenarios]
    if tentacle_scenarios and duration_s <= _plan.RAMP_S + 1.0:
        raise ParameterError("duration_s", f"duration_s must be longer than the {_plan.RAMP_S:g} s blend from rest "
                                           f"plus 1 s, got {duration_s:g}")
    if payload_switch_s is None:
        payload_switch_s = PAYLOAD_SWITCH_S if duration_s >= 2 * PAYLOAD_SWITCH_S else 0.5 * (_plan.RAMP_S + duration_s)
    payload_switch_s = float(check_positive("payload_switch_s", payload_switch_s))
    if "payload" in scenarios and not _plan.RAMP_S < payload_switch_s < duration_s:
        raise ParameterError("payload_switch_s", f"payload_switch_s must lie between the {_plan.RAMP_S:g} s blend and "
                                                 f"the end of the run ({duration_s:g} s), got {payload_switch_s:g}")
    sine_duration_s = float(check_positive("sine_duration_s", sine_duration_s))
    steps_duration_s = float(check_positive("steps_duration_s", steps_duration_s))
    if "steps" in scenarios and steps_duration_s < 2 * STEADY_WINDOW_S:
        raise ParameterError("steps_duration_s", f"steps_duration_s must be at least {2 * STEADY_WINDOW_S:g} s (twice "
                                                 f"the steady-state window), got {steps_duration_s:g}")
    tentacle = read_tentacle(config)
    if segments is not None:
        tentacle = resize(tentacle, check_positive_int("segments", segments), seed)
    configs = [(law, with_law(tentacle, law)) for law in laws]
    if tuned is not None:
        configs.append((TUNED, _tuned(tentacle, tuned)))
    parameters = dict(config=tentacle.source, segments=len(tentacle.lengths_m), laws=list(laws),
                      tuned=None if tuned is None else str(tuned), scenarios=list(scenarios), batch=batch,
                      duration_s=duration_s, held_out_seed=int(held_out_seed), seed=int(seed), pwm=pwm,
                      plant_coupling=PLANT_COUPLING, coordinator_model="lumped (full)",
                      payload_switch_s=payload_switch_s, payload_factor=PAYLOAD_FACTOR,
                      recovery=dict(window_s=RECOVERY_WINDOW_S, factor=RECOVERY_FACTOR),
                      sine_duration_s=float(sine_duration_s), steps_duration_s=float(steps_duration_s),
                      identify=bool(identify), payload_gain_per_s=payload_gain)
    if identify:
        parameters.update(ident_s=min(float(check_positive("ident_s", ident_s)), duration_s),
                          ident_iterations=check_positive_int("ident_iterations", ident_iterations))
    rows, not_run = [], []
    if "sine" in scenarios:
        rows += compare_sine(laws, duration_s=sine_duration_s, seed=seed, pwm=pwm)
    if "steps" in scenarios:
        rows += compare_steps(laws, duration_s=steps_duration_s, seed=seed, pwm=pwm)
    for scenario in (s for s in ACTUATOR_SCENARIOS if s in scenarios):
        not_run.append(dict(scenario=scenario, feedforward="two-channel",
                            reason="independent actuators: no coupling between segments to feed forward"))
    ran = [s for s in ACTUATOR_SCENARIOS if s in scenarios]
    if tuned is not None and ran:
        not_run.append(dict(scenario=", ".join(ran), feedforward="all", law=TUNED,
                            reason="tuned gains are per segment of a tentacle, not of the paper's actuators"))
    if tentacle_scenarios:
        rows += _tentacle_rows(tentacle, configs, tentacle_scenarios, batch, duration_s, held_out_seed, seed,
                               payload_switch_s, pwm, progress,
                               (parameters["ident_s"], parameters["ident_iterations"]) if identify else None,
                               payload_gain)
    return Comparison(rows, targets(rows, payload_switch_s), not_run, parameters)


def _tuned(tentacle, path):
    """``tentacle`` with the per-segment laws and controller gains of the description ``path``."""
    try:
        tuned = read_tentacle(path)
    except ValueError as exc:  # a DescriptionError names the file, the line and the key
        raise ParameterError("tuned", f"tuned: {exc}") from None
    if len(tuned.lengths_m) != len(tentacle.lengths_m):
        raise ParameterError("tuned", f"tuned: {path} describes {len(tuned.lengths_m)} segments, the compared "
                                      f"tentacle {len(tentacle.lengths_m)}")
    laws = tuned.laws or (segment.LAWS[0],) * len(tuned.lengths_m)
    return tentacle._replace(controllers=tuned.controllers, laws=tuple(laws))


def _tentacle_rows(tentacle, configs, scenarios, batch, duration_s, held_out_seed, seed, switch_s, pwm, progress,
                   identify=None, payload_gain: float = 0.0):
    """Every (scenario, config, feedforward) x ``batch`` held-out tentacles in one rollout, scored;
    ``identify``: ``(ident_s, iterations)`` for the :data:`IDENTIFIED` rows, or None."""
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    every = int(round(1.0 / (_plan.COORDINATOR_HZ * dt)))
    # one plan per path and feedforward (each feedforward's own balancing of the IK poses): the
    # payload scenario runs the figure-eight's
    path_of = {s: "knob" if s == "knob" else "figure-eight" for s in scenarios}
    paths = {}
    for s in scenarios:
        for ff in COMPARE_FEEDFORWARDS:
            if (path_of[s], ff) not in paths:
                paths[path_of[s], ff] = plan_path(tentacle, path_of[s], duration_s, seed, balance=default_balance(ff))[0]
    plans = {(s, ff): paths[path_of[s], ff] for s in scenarios for ff in COMPARE_FEEDFORWARDS}
    feedforwards, fitted = COMPARE_FEEDFORWARDS, None
    if identify:
        feedforwards += (IDENTIFIED,)
        first = paths.get(("figure-eight", "two-channel")) or plan_path(
            tentacle, "figure-eight", duration_s, seed, balance=default_balance("two-channel"))[0]
        other_noise = sims.internal.noise_seeds(np.uint32((seed + 1) % 2**32), len(tentacle.lengths_m) * batch)
        fitted = identify_tentacles(tentacle, held_out_plants(tentacle, batch, held_out_seed), first.x_d,
                                    ident_s=identify[0], iterations=identify[1], seed=seed,
                                    noise_seeds=np.asarray(other_noise).reshape(len(tentacle.lengths_m), batch))
        # each tentacle's poses balanced on its own fit, as tentacle sim on its fitted description plans them
        for path in sorted(set(path_of.values())):
            shared = paths[path, "two-channel"]
            own = [rebalance_plan(shared, f) for f in fitted.tentacles]
            paths[path, IDENTIFIED] = shared._replace(x_d=np.stack([p.x_d for p in own], axis=-1),
                                                      unreachable=sum(p.unreachable for p in own))
        plans.update({(s, IDENTIFIED): paths[path_of[s], IDENTIFIED] for s in scenarios})
    runs = [(scenario, name, ff, t) for scenario in scenarios for name, t in configs for ff in feedforwards]
    ctrl, plants, geo, after, setpoints, feedforward, estimate = _inputs(tentacle, runs, plans, batch, held_out_seed,
                                                                         every, dt, fitted, payload_gain)
    n_seg = len(tentacle.lengths_m)
    # Every run of a held-out tentacle reads the same sensor noise (common random numbers).
    noise = np.asarray(sims.internal.noise_seeds(np.uint32(seed), n_seg * batch)).reshape(n_seg, batch)
    trace = tentacle_rollout(ctrl, plants, geo, setpoints, every, duration_s, coupling=PLANT_COUPLING, seed=seed,
                             pwm=pwm, chunk_s=min(5.0, duration_s), progress=progress, feedforward=feedforward,
                             controller=segment.adaptive_mrac(), geometry_after=after,
                             switch_s=None if after is None else switch_s, noise_seeds=np.tile(noise, (1, len(runs))),
                             payload=estimate)
    r, s, nb = trace.q.shape
    tips = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, np.moveaxis(trace.q, 2, 1).reshape(r * nb, s))
    tips = tips.reshape(r, nb, 3).transpose(0, 2, 1)
    rows = []
    for k, (scenario, name, ff, t) in enumerate(runs):
        c = slice(k * batch, (k + 1) * batch)
        row = dict(scenario=scenario, law=name, feedforward=ff, runs=batch,
                   laws=sorted(set(t.laws)) if name == TUNED else [name])
        if ff == IDENTIFIED:
            row["identified"] = dict(ident_s=identify[0], iterations=identify[1],
                                     model_rms_deg=_q(fitted.rms_deg), start_model_rms_deg=_q(fitted.start_rms_deg))
        if trace.payload_kg is not None and ff != "eq9-10":
            row["payload_estimate_kg"] = _q(trace.payload_kg[c])
        rows.append(_score(row, tentacle, plans[scenario, ff], trace, tips, c, plants,
                           switch_s if "payload" in scenarios else None))
    return rows


def _inputs(tentacle, runs, plans, batch, held_out_seed, every, dt, fitted=None, payload_gain: float = 0.0):
    """The rollout's inputs, the runs side by side, ``batch`` columns each: controller
    parameters, plants and geometry ``(S, runs * B)``, the geometry after the payload change (or
    None), u_c and u_ff ``(T_c, S, runs * B)`` (an :data:`IDENTIFIED` run's planned per tentacle
    on ``fitted.tentacles``)."""
    n_seg, n_runs = len(tentacle.lengths_m), len(runs)
    model = model_geometry(tentacle)
    u_c, u_ff, ctrls, own, estimate = [], [], [], {}, []
    columns = lambda a: np.repeat(np.asarray(a)[..., None], batch, axis=-1)  # noqa: E731
    for scenario, _, ff, t in runs:
        if ff == IDENTIFIED:
            key = (scenario, tuple(np.asarray(a).tobytes() for a in t.controllers.model))
            if key not in own:  # one plan per tentacle, shared by the laws of one reference model
                x_d = plans[scenario, ff].x_d  # (T_c, S, B): each tentacle's own poses
                pairs = [plan_channels(t.controllers.model, model_geometry(f), f.plants, x_d[..., j], every, dt,
                                       feedforward="two-channel") for j, f in enumerate(fitted.tentacles)]
                own[key] = tuple(np.stack([p[k] for p in pairs], axis=-1) for k in (0, 1))
                if payload_gain > 0.0:
                    fits = [payload_adaptation(f, x_d[..., j], every, dt, payload_gain)
                            for j, f in enumerate(fitted.tentacles)]
                    own[key] += (PayloadAdaptation(*(np.stack([getattr(a, k) for a in fits], axis=-1)
                                                     for k in PayloadAdaptation._fields)),)
            c, f = own[key][:2]
            estimate.append(own[key][2] if payload_gain > 0.0 else None)
        else:
            c, f = (columns(a) for a in plan_channels(t.controllers.model, model, tentacle.plants,
                                                      plans[scenario, ff].x_d, every, dt, feedforward=ff))
            estimate.append(None if ff != "two-channel" or payload_gain == 0.0 else jax.tree.map(
                lambda a: columns(a) if np.ndim(a) else np.full(batch, a, np.float32),
                payload_adaptation(t, plans[scenario, ff].x_d, every, dt, payload_gain)))
        u_c.append(c)
        u_ff.append(f)
        ctrls.append(jax.tree.map(lambda a: np.broadcast_to(np.asarray(a, np.float32), (n_seg, batch)),
                                  segment_columns(t.controllers)))
    ctrl = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *ctrls)
    plants = jax.tree.map(lambda a: np.tile(np.asarray(a), (1, n_runs)), held_out_plants(tentacle, batch, held_out_seed))
    payload = np.full(n_runs * batch, tentacle.tip_payload_kg, np.float32)
    geo_args = (tentacle.lengths_m[:, None], tentacle.twists_rad[:, None],
                np.broadcast_to(tentacle.masses_kg[:, None], (n_seg, n_runs * batch)))
    rest = (tentacle.stiffness_nm_per_rad[:, None], np.asarray(plants.a1), tentacle.gravity_m_s2)
    after = None
    if any(r[0] == "payload" for r in runs):
        changed = np.repeat([r[0] == "payload" for r in runs], batch)
        after = geometry(*geo_args, np.where(changed, PAYLOAD_FACTOR, 1.0) * payload, *rest)
    return (ctrl, plants, geometry(*geo_args, payload, *rest), after, np.concatenate(u_c, axis=-1),
            np.concatenate(u_ff, axis=-1), _estimates(estimate, u_c[0].shape[:2], batch))


def _estimates(estimate: list, rows_shape, batch: int):
    """The runs' payload estimates side by side (:class:`tentacle.PayloadAdaptation`, rows
    ``(T_c, S, runs * B)``; a run without one: gain 0), or None when no run has one."""
    if all(e is None for e in estimate):
        return None
    off = PayloadAdaptation(np.zeros(rows_shape + (batch,), np.float32), np.zeros(rows_shape + (batch,), np.float32),
                            *(np.zeros(batch, np.float32) for _ in range(3)))
    return jax.tree.map(lambda *a: np.concatenate(a, axis=-1), *(off if e is None else e for e in estimate))


def _score(row: dict, tentacle, plan, trace, tips, c: slice, plants, switch_s) -> dict:
    """``row`` with the metrics (module docstring) of the columns ``c`` of ``trace`` (tips
    ``(R, 3, N)`` [m]); ``switch_s``: the payload change's time where the payload scenario ran."""
    ramp = trace.t >= _plan.RAMP_S
    per_tentacle = np.ndim(plan.x_d) == 3  # (T_c, S, B): each tentacle's own poses (the IDENTIFIED rows)
    x_d = np.stack([_plan.resample(plan.t, plan.x_d[..., j], trace.t) for j in range(plan.x_d.shape[-1])], -1) \
        if per_tentacle else _plan.resample(plan.t, plan.x_d, trace.t)[:, :, None]
    if np.all(np.isfinite(plan.tip_goal)):
        goal = _plan.resample(plan.t, plan.tip_goal, trace.t)[:, :, None]
    else:  # an angle plan is the same for every tentacle
        goal = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, x_d[:, :, 0])[:, :, None]
    err = 1e3 * np.linalg.norm(tips[:, :, c] - goal, axis=1)  # (R, B) [mm]
    dq = np.degrees(trace.q[ramp][:, :, c] - x_d[ramp])  # (R', S, B)
    duty = trace.duty[ramp][:, :, c]
    theta = trace.theta[:, :, c]
    moment = chamber_moment(duty, sims.PlantParams(*(np.asarray(a)[:, c] for a in plants)))[1]
    at_limit = np.abs(moment) >= MOMENT_AT_LIMIT * np.asarray(plants.moment_limit)[:, c]
    clamped = (duty <= segment.DUTY_MIN) | (duty >= segment.DUTY_MAX)
    row.update(tip_rms_mm=_q(np.sqrt(np.mean(err[ramp] ** 2, axis=0))),
               segment_rms_deg=_q(np.sqrt(np.mean(dq**2, axis=(0, 1)))),
               ss_error_deg=float(np.median(np.max(np.abs(dq.mean(axis=0)), axis=0))),
               theta_min=float(theta.min()), theta_max=float(theta.max()),
               duty_saturated=float(np.mean(clamped)), moment_at_limit=float(np.mean(at_limit)),
               duty_saturated_by_segment=[float(v) for v in np.mean(clamped, axis=(0, 2))],
               tentacles_saturated=float(np.mean(np.mean(clamped | at_limit, axis=0).max(axis=0) >= 0.1)))
    if switch_s is not None and row["scenario"] in ("payload", "figure-eight"):
        rec = _q(recovery_time(trace.t, err, switch_s, since_s=_plan.RAMP_S))
        row["recovery_s" if row["scenario"] == "payload" else "control_recovery_s"] = rec
        if row["scenario"] == "payload":
            row["tip_rms_after_change_mm"] = _q(np.sqrt(np.mean(err[trace.t >= switch_s] ** 2, axis=0)))
    return row


def _q(values) -> list:
    """``[p50, p95]`` of ``values`` (inf stays inf: a run that never recovered)."""
    v = np.asarray(values, float)
    q = [float(np.median(v)), float(np.percentile(v, 95))]
    return [np.inf if np.isnan(x) and np.isinf(v).any() else x for x in q]  # inf - inf in the interpolation


def _best(rows, scenario, feedforwards=("two-channel", IDENTIFIED), key="tip_rms_mm"):
    candidates = [r for r in rows if r["scenario"] == scenario and r["feedforward"] in feedforwards]
    return min(candidates, key=lambda r: r[key][0]) if candidates else None


def targets(rows: list, payload_switch_s: float = PAYLOAD_SWITCH_S) -> list:
    """The comparison's targets (:data:`TARGETS`, module docstring) against ``rows``: each a
    dict with ``name``, ``target``, ``measured``, ``passed`` (None: its scenario did not run)
    and ``row`` (the law and feedforward measured)."""
    out = []

    def add(name, target, measured, passed, row):
        where = None if row is None else dict(scenario=row["scenario"], law=row["law"], feedforward=row["feedforward"])
        out.append(dict(name=name, target=target, measured=measured, passed=passed, row=where))

    best = _best(rows, "figure-eight")
    p50 = None if best is None else best["tip_rms_mm"][0]
    p95 = None if best is None else best["tip_rms_mm"][1]
    limit = TARGETS["figure_eight_tip_rms_mm"]
    add("figure-eight tip RMS, best law, two-channel feedforward (p50 over the held-out batch)", f"<= {limit:g} mm",
        p50, None if best is None else p50 <= limit, best)
    limit = TARGETS["figure_eight_p95_mm"]
    add(f"figure-eight tip RMS, best law, p95 over the held-out batch ({None if best is None else best['runs']} "
        "tentacles)", f"<= {limit:g} mm", p95, None if best is None else p95 <= limit, best)
    steps = [r for r in rows if r["scenario"] == "steps" and r["step_deg"] == TARGETS["steps_deg"]]
    step = None
    if steps:
        step = min(steps, key=lambda r: (not r["reached"], abs(r["ss_error_deg"])))
    measured = passed = None
    if step is not None:
        measured = ("reached" if step["reached"] else step["reason"]) + f" (final {step['final_deg']:.2f} deg)"
        passed = bool(step["reached"] or step["reason"] == "moment limit")
    add(f"steps to +{TARGETS['steps_deg']:g} deg on actuator 3: reached by the best law, or \"moment limit\"",
        "reached or moment limit", measured, passed, step)
    payload = None
    if best is not None:
        payload = next((r for r in rows if r["scenario"] == "payload" and r["law"] == best["law"]
                        and r["feedforward"] == best["feedforward"]), None)
    if payload is None:
        payload = _best(rows, "payload")
    limit = TARGETS["payload_recovery_s"]
    value = None if payload is None else payload["recovery_s"][0]
    add(f"payload doubling at t = {payload_switch_s:g} s: recovery of the tip error (p50), the figure-eight's best "
        "law", f"<= {limit:g} s",
        value, None if payload is None else value <= limit, payload)
    return out


def compare_table(comparison: Comparison) -> str:
    """The rows as a Markdown table (tip RMS [mm], segment RMS [deg] as p50 / p95)."""
    head = ("| scenario | law | feedforward | tip RMS p50 / p95 [mm] | segment RMS p50 / p95 [deg] | ss error [deg] "
            "| theta min / max | duty sat. | moment at limit | tentacles saturated | recovery p50 / p95 [s] | reached |")
    out = [head, "|" + "---|" * 12]

    def pair(v, fmt="{:.1f}"):
        return "-" if v is None else " / ".join(fmt.format(x) for x in v)

    for r in comparison.rows:
        recovery = r.get("recovery_s") or r.get("control_recovery_s")
        rec = "-" if recovery is None else pair(recovery, "{:.2f}") + (" (control)" if "control_recovery_s" in r else "")
        limited = "- | -" if "moment_at_limit" not in r else f"{r['moment_at_limit']:.1%} | {r['tentacles_saturated']:.0%}"
        reached = "-"
        if r["scenario"] == "steps":
            reached = f"{r['step_deg']:+g} deg: " + ("yes" if r["reached"] else f"no ({r['reason']})")
        out.append(f"| {r['scenario']} | {r['law']} | {r['feedforward']} | {pair(r['tip_rms_mm'])} | "
                   f"{pair(r['segment_rms_deg'], '{:.2f}')} | {r['ss_error_deg']:+.2f} | "
                   f"{r['theta_min']:.2f} / {r['theta_max']:.2f} | {r['duty_saturated']:.1%} | {limited} | {rec} "
                   f"| {reached} |")
    return "\n".join(out)


def targets_table(comparison: Comparison) -> str:
    """The targets as a Markdown table."""
    out = ["| target | wanted | measured | passed |", "|---|---|---|---|"]
    for t in comparison.targets:
        m = t["measured"]
        m = "-" if m is None else (f"{m:.2f}" if isinstance(m, float) else str(m))
        passed = "not run" if t["passed"] is None else ("pass" if t["passed"] else "FAIL")
        law = "" if t["row"] is None else f" ({t['row']['law']}, {t['row']['feedforward']})"
        out.append(f"| {t['name']} | {t['target']} | {m}{law} | {passed} |")
    return "\n".join(out)
