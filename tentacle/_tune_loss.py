"""The loss of ``tentacle tune`` (:func:`tune_problem`): what is tuned, and the closed loop it is taken through.

What is tuned, per segment ``i`` (``(S,)`` each, one value shared by every tentacle): the MIT
gain ``gamma`` [1/(rad^2 s)], the reference model's gain ``b_m`` [rad/(s^2 duty unit)] and the
gains the law uses (:data:`TUNED_GAINS`: ``gamma_bias``, ``normalization``, ``sigma``,
``gamma_lyapunov``); ``split`` stays as the law sets it, and ``bias_limit`` (a bound, whose
gradient is 0 unless the bias is clipped) and the theta bounds stay as described. Each gain is
optimized as ``z = log(value)`` (positive by construction) with optax's Adam, and projected after
every step onto ``[lower, upper]``: the node's configuration bounds
(:data:`segment.CONFIG_BOUNDS`), ``[start / 1000, start * 1000]``, and for ``b_m`` the least gain
whose reference model still reaches the segment's range at the u_c limit (``b_m u_max / a1m``,
:func:`tentacle.static_reach_rad`), so that the tuned description reads back.

The loss [mm^2], over the training batch (``train`` tentacles of :func:`tentacle.batch_plants`,
the first the nominal one), recorded every :data:`RECORD_EVERY` ticks of the first
``duration_s`` seconds of the path that ``tentacle sim`` plans for ``path_duration_s``::

    L = mean_{t >= 2 s, b} |p_tip(t, b) - p_goal(t)|^2 [mm^2]
        + THETA_WEIGHT * mean_{t, i, b} (theta - theta_init)^2                   [mm^2 per 1^2]
        + DUTY_WEIGHT * mean_{t, i, b} max(|duty - 50| - DUTY_MARGIN, 0)^2       [mm^2 per duty unit^2]

``p_tip`` from :class:`tentacle.TentacleClosedLoop` (``tip``, the true angles), the plant the
lumped coupling by default (``plant``; the held-out score runs on the distributed-mass one), the
segments :func:`segment.adaptive_mrac` on the coordinator's two channels. The coordinator plans
on the description's nominal lumped model, as ``tentacle sim`` does; ``b_m`` enters its plan
(eq. 9-10), so the plan is made inside the loss, differentiably: ``u_c`` by the coordinator's
mirror of the reference model (:func:`tentacle.plan_setpoints`' own scan, with the traced
``b_m``) and ``u_ff = sat(m*) - u_c``,
the inverse dynamics ``m*`` not depending on ``b_m`` (planned once, NumPy). The batch is taken in
equal parts, one thread per CPU core, all on one single-device program (:func:`part_count`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import segment
import sims
from segment.internal import ParameterError, check_positive, check_positive_int, check_seed

from . import _plan
from ._chain import geometry
from ._closed_loop import checkpointing, tentacle_closed_loop
from ._compare import HELD_OUT_SEED
from ._description import Tentacle, batch_plants, read_tentacle, with_law
from ._description_checks import check_feedforward
from ._dynamics import COUPLINGS
from ._feedforward import model_geometry, plan_channels
from ._plan import _mirror, plan_path
from ._rollout import segment_columns

#: The gains each law tunes beyond ``gamma`` and ``b_m`` (``lyapunov`` replaces the MIT gain).
TUNED_GAINS = {"mit": ("gamma", "bm"), "mit-bias": ("gamma", "bm", "gamma_bias"),
               "normalized": ("gamma", "bm", "normalization"), "lyapunov": ("bm", "gamma_lyapunov"),
               "sigma": ("gamma", "bm", "sigma"), "split": ("gamma", "bm"),
               "combined": ("gamma", "bm", "gamma_bias", "normalization", "sigma")}
THETA_WEIGHT = 1.0  #: [mm^2] per unit of theta - theta_init, squared
DUTY_WEIGHT = 10.0  #: [mm^2] per duty unit, squared, of |duty - 50| beyond DUTY_MARGIN
DUTY_MARGIN = 29.0  #: [duty units]: one short of the valves' 30 either side of 50 %
RECORD_EVERY = 10  #: ticks per recorded sample of the loss (100 Hz at 1 kHz)
SPAN = 1000.0  #: a gain moves at most this factor either way from its start
VALIDATION_SEED_OFFSET = 2_000_003  #: validation fabrication seed = seed + this (mod 2^32)


def start_tentacle(config=None, law: str = "combined", feedforward: str = "two-channel") -> Tentacle:
    """The description to tune from: ``config`` with ``feedforward``, and every segment on
    ``law`` (its gains kept where the description already runs ``law`` everywhere, else the
    law's defaults, :func:`tentacle.with_law`)."""
    if law not in segment.LAWS:
        raise ParameterError("law", f"law must be one of {', '.join(segment.LAWS)}, got {law!r}")
    check_feedforward(feedforward)
    tentacle = read_tentacle(config)
    if not (tentacle.laws and all(x == law for x in tentacle.laws)):
        tentacle = with_law(tentacle, law)
    return tentacle._replace(feedforward=feedforward)


def gain_values(tentacle: Tentacle, names) -> dict:
    """``{name: (S,) float64}``: the description's ``gamma``, ``bm`` or law gains."""
    ctrl, s = tentacle.controllers, len(tentacle.lengths_m)
    get = {"gamma": ctrl.gamma, "bm": ctrl.model.bm}
    return {n: np.broadcast_to(np.asarray(get[n] if n in get else getattr(ctrl.gains, n), float), (s,)).copy()
            for n in names}


def with_gains(tentacle: Tentacle, gains: dict) -> Tentacle:
    """``tentacle`` with the gains ``{name: (S,)}`` (``gamma``, ``bm``, law gains) replaced."""
    ctrl = tentacle.controllers
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    if "gamma" in gains:
        ctrl = ctrl._replace(gamma=f32(gains["gamma"]))
    if "bm" in gains:
        ctrl = ctrl._replace(model=ctrl.model._replace(bm=f32(gains["bm"])))
    extra = {k: f32(v) for k, v in gains.items() if k in segment.AdaptiveGains._fields}
    return tentacle._replace(controllers=ctrl._replace(gains=ctrl.gains._replace(**extra)))


def gain_bounds(tentacle: Tentacle, start: dict) -> dict:
    """``{name: (lower, upper)}``, each ``(S,)``: where each gain may go (module docstring)."""
    out = {}
    for name, value in start.items():
        high = segment.CONFIG_BOUNDS[name][1]
        lower, upper = value / SPAN, np.minimum(value * SPAN, high)
        if name == "bm":
            ctrl = tentacle.controllers
            reach = np.max(np.abs(tentacle.ranges_rad), axis=1)  # the model must reach this at u_max
            floor = 1.001 * reach * np.asarray(ctrl.model.a1m, float) / segment.UC_LIMIT
            lower = np.maximum(lower, floor)
        out[name] = (np.minimum(lower, value), np.maximum(upper, value))
    return out


class _Batch(NamedTuple):
    """One batch of tentacles as the loss reads it (JAX float32; per tentacle on the last axis)."""

    plants: sims.PlantParams  # (S, B)
    geometry: object  # Geometry, (S, B), gravity (3,)
    noise_seeds: jnp.ndarray  # (S, B) uint32


def _batch(tentacle: Tentacle, plants, noise_seed: int) -> _Batch:
    a1 = np.asarray(plants.a1, float)
    s, b = a1.shape
    geo = geometry(tentacle.lengths_m[:, None], tentacle.twists_rad[:, None], tentacle.masses_kg[:, None],
                   tentacle.tip_payload_kg, tentacle.stiffness_nm_per_rad[:, None], a1, tentacle.gravity_m_s2)
    full = lambda tree: jax.tree.map(lambda a: jnp.asarray(np.broadcast_to(a, (s, b)), jnp.float32), tree)  # noqa: E731
    geo = full(geo._replace(gravity=np.zeros(())))._replace(gravity=jnp.asarray(geo.gravity, jnp.float32))
    seeds = sims.internal.noise_seeds(noise_seed, s * b).reshape(s, b)
    return _Batch(full(plants), geo, seeds)


class _Fixed(NamedTuple):
    """What the loss reads besides the gains and the batch (JAX float32): the controllers as
    columns ``(S, 1)``, the reference models ``(S,)``, eq. 9-10's targets and the inverse ``m*``
    ``(T_c, S)``, the goal ``(R, 3, 1)`` and the weights of the samples ``(R, 1)``, the tick [s]."""

    columns: segment.ControllerParams
    ctrl_model: segment.ReferenceModelParams
    targets: jnp.ndarray
    m_star: jnp.ndarray
    goal: jnp.ndarray
    weight: jnp.ndarray
    dt: jnp.ndarray


def _channels(z, fixed: _Fixed, every: int):
    """``(u_c, u_ff)`` ``(T_c, S)`` [duty units]: eq. 9-10 on the coordinator's mirror with the traced
    b_m (:func:`tentacle.plan_setpoints`' scan), and the inverse's remainder ``m* - u_c``."""
    model = fixed.ctrl_model._replace(bm=jnp.exp(z["bm"])) if "bm" in z else fixed.ctrl_model
    u_c, _ = _mirror(model, fixed.targets, every, fixed.dt)
    return u_c, fixed.m_star - u_c


def _part_loss(z, batch: _Batch, fixed: _Fixed, *, every, n_ticks, plant, checkpoint_ticks):
    """``(loss, tracking)`` [mm^2] of one part of the batch (the module docstring's loss)."""
    columns = fixed.columns
    value = {k: jnp.exp(v) for k, v in z.items()}
    model = columns.model._replace(bm=value["bm"][:, None]) if "bm" in value else columns.model
    u_c, u_ff = _channels(z, fixed, every)
    gains = columns.gains._replace(**{k: v[:, None] for k, v in value.items() if k in segment.AdaptiveGains._fields})
    c = columns._replace(model=model, gains=gains)
    if "gamma" in value:
        c = c._replace(gamma=value["gamma"][:, None])
    out = tentacle_closed_loop(c, batch.plants, batch.geometry, u_c, every, n_ticks, coupling=plant,
                               record_every=RECORD_EVERY, noise_seeds=batch.noise_seeds,
                               checkpoint_ticks=checkpoint_ticks, feedforward=u_ff, controller=segment.adaptive_mrac())
    tracking = 1e6 * jnp.mean(jnp.sum(fixed.weight * jnp.sum((out.tip - fixed.goal) ** 2, axis=1), axis=0))
    theta = jnp.mean((out.theta - columns.theta_init[None]) ** 2)
    excess = jnp.maximum(jnp.abs(out.duty - segment.DUTY_CENTER) - DUTY_MARGIN, 0.0)
    total = tracking + THETA_WEIGHT * theta + DUTY_WEIGHT * jnp.mean(excess**2)
    return total, tracking


_STATIC = ("every", "n_ticks", "plant", "checkpoint_ticks")
# Module-level programs, every array an argument: a second problem of the same shapes (a test, a
# second tune in one process) reuses the traced and compiled programs.
_part_value = jax.jit(_part_loss, static_argnames=_STATIC)
_part_value_and_grad = jax.jit(jax.value_and_grad(_part_loss, has_aux=True), static_argnames=_STATIC)


def part_count(n: int) -> int:
    """How many equal parts a batch of ``n`` tentacles is taken in, each in its own thread: the
    most CPU devices (one per core, :func:`sims.configure_host_devices`) that divide ``n``; 1 where
    parts do not run in threads (:func:`sims.internal.threaded_parts`: an accelerator)."""
    cores = len(jax.local_devices()) if sims.internal.threaded_parts() else 1
    return max(d for d in range(1, cores + 1) if n % d == 0)


def _in_parts(program, z, batch: _Batch, fixed: _Fixed, **static):
    """``program`` (a loss, or its value and gradient) of the whole batch: the mean over
    :func:`part_count` equal parts along the tentacles, each in its own thread on one
    single-device program (:func:`sims.internal.run_parts`; the gravity vector ``(3,)`` shared),
    as NumPy. Measured on this 2-core machine: 88 s against 167 s to trace and compile the
    16-tentacle gradient split by ``shard_map`` over two CPU devices, and a step in 4.3 s
    against 6.3 s."""
    parts = part_count(batch.noise_seeds.shape[1])
    results = sims.internal.run_parts(lambda piece: program(z, piece, fixed, **static),
                                      [(sims.internal.batch_part(batch, k, parts, min_ndim=2),) for k in range(parts)])
    return jax.tree.map(lambda *xs: np.mean(np.stack([np.asarray(x) for x in xs]), axis=0), *results)


_channels_jit = jax.jit(_channels, static_argnames=("every",))


class TuneProblem(NamedTuple):
    """The loss of :func:`tune` and what it is taken at.

    ``value_and_grad(z, batch) -> ((loss, tracking), dz)`` and ``loss(z, batch) -> (loss,
    tracking)`` [mm^2] are jitted; ``z`` is ``{name: (S,)}`` log gains; ``channels(z) -> (u_c,
    u_ff)`` ``(T_c, S)`` is the coordinator's plan the loss runs on (b_m traced); ``train`` and
    ``validation`` are batches (``train.plants``: ``(S, B)``); ``start``, ``bounds``: SI gains and
    their bounds per name; ``n_ticks``: the training horizon in ticks.
    """

    tentacle: Tentacle
    names: tuple
    start: dict
    bounds: dict
    value_and_grad: object
    loss: object
    channels: object
    train: _Batch
    validation: _Batch | None
    n_ticks: int
    plan: _plan.Plan
    setpoint_every: int


def tune_problem(config=None, *, law: str = "combined", train: int = 64, validate: int = 0,
                 duration_s: float = 8.0, path_duration_s: float = 20.0, trajectory: str = "figure-eight",
                 plant: str = "full", feedforward: str = "two-channel", seed: int = 0,
                 checkpoint_ticks: int | str | None = "auto", step_tentacles: int | None = None,
                 segments: int | None = None) -> TuneProblem:
    """Build :func:`tune`'s loss (module docstring); ``ParameterError`` naming a bad argument.

    ``checkpoint_ticks``: ticks per rematerialized block of the gradient, ``None`` for one plain
    scan, ``"auto"`` (the default) for a plain scan while ``step_tentacles`` (the tentacles one
    gradient takes, default ``train``) times the horizon's ticks is at most
    :data:`tentacle.PLAIN_SCAN_TICKS`, else blocks of 250 ticks (a plain scan keeps every
    tick's residuals, but compiles faster: measured, 85 against 102 s, the step as fast)."""
    train = check_positive_int("train", train)
    validate = int(validate)
    if validate < 0:
        raise ParameterError("validate", f"validate must be >= 0, got {validate!r}")
    duration_s = float(check_positive("duration_s", duration_s))
    path_duration_s = float(check_positive("path_duration_s", path_duration_s))
    if not _plan.RAMP_S < duration_s <= path_duration_s:
        raise ParameterError("duration_s", f"duration_s must be longer than the {_plan.RAMP_S:g} s blend from rest "
                                           f"and at most the path's {path_duration_s:g} s, got {duration_s:g}")
    if plant not in COUPLINGS:
        raise ParameterError("plant", f"plant must be one of {', '.join(COUPLINGS)}, got {plant!r}")
    if feedforward != "two-channel":
        raise ParameterError("feedforward", f"tuning plans the two-channel feedforward, got {feedforward!r}")
    if law not in TUNED_GAINS:
        raise ParameterError("law", f"law must be one of {', '.join(segment.LAWS)}, got {law!r}")
    seed = check_seed(seed)
    if seed == HELD_OUT_SEED or (seed + VALIDATION_SEED_OFFSET) % 2**32 == HELD_OUT_SEED:
        raise ParameterError("seed", f"seed {seed} draws the held-out tentacles (tentacle.HELD_OUT_SEED); give another")
    tentacle = start_tentacle(config, law, feedforward)
    if segments is not None:
        from ._description import resize

        tentacle = resize(tentacle, check_positive_int("segments", segments), seed)
    names = tuple(n for n in TUNED_GAINS[law] if np.all(gain_values(tentacle, (n,))[n] > 0.0))
    start = gain_values(tentacle, names)
    bounds = gain_bounds(tentacle, start)

    ctrl = tentacle.controllers
    dt = float(np.asarray(ctrl.dt_s).reshape(-1)[0])
    every = int(round(1.0 / (_plan.COORDINATOR_HZ * dt)))
    plan, _, _ = plan_path(tentacle, trajectory, path_duration_s, seed)
    n_ticks = int(round(duration_s / dt))
    rows = -(-n_ticks // every) + 1
    # the coordinator's plan (tentacle sim's: the nominal lumped model): m* = u_c + u_ff, fixed
    u_c0, u_ff0 = plan_channels(ctrl.model, model_geometry(tentacle), tentacle.plants, plan.x_d, every, dt,
                                feedforward="two-channel")
    m_star = jnp.asarray((u_c0.astype(float) + u_ff0)[:rows], jnp.float32)
    x_d = np.asarray(plan.x_d, float)  # eq. 9-10 aims each row at the next one (two_channel_setpoints' u_c)
    targets = jnp.asarray(np.concatenate([x_d[1:], x_d[-1:]])[:rows], jnp.float32)
    t_rec = np.arange(-(-n_ticks // RECORD_EVERY)) * RECORD_EVERY * dt
    if np.all(np.isfinite(plan.tip_goal)):
        goal = _plan.resample(plan.t, plan.tip_goal, t_rec)
    else:
        goal = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, _plan.resample(plan.t, plan.x_d, t_rec))
    after = t_rec >= _plan.RAMP_S
    goal = jnp.asarray(np.where(after[:, None], goal, 0.0), jnp.float32)[:, :, None]  # (R, 3, 1)
    weight = jnp.asarray(after / after.sum(), jnp.float32)[:, None]  # (R, 1): the mean over t >= 2 s

    fixed = _Fixed(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), segment_columns(ctrl)),  # (S, 1)
                   jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), ctrl.model), targets, m_star, goal, weight,
                   jnp.float32(dt))
    static = dict(every=every, n_ticks=n_ticks, plant=plant,
                  checkpoint_ticks=checkpointing(checkpoint_ticks, step_tentacles or train, n_ticks))
    value_and_grad = functools.partial(_in_parts, _part_value_and_grad, fixed=fixed, **static)
    loss = functools.partial(_in_parts, _part_value, fixed=fixed, **static)
    channels = functools.partial(_channels_jit, fixed=fixed, every=every)
    train_batch = _batch(tentacle, batch_plants(tentacle, train, seed), seed)
    validation = None
    if validate:
        v_seed = (seed + VALIDATION_SEED_OFFSET) % 2**32
        plants = jax.tree.map(lambda a: np.asarray(a)[:, 1:], batch_plants(tentacle, validate + 1, v_seed))
        validation = _batch(tentacle, plants, v_seed)
    return TuneProblem(tentacle, names, start, bounds, value_and_grad, loss, channels, train_batch, validation,
                       n_ticks, plan, every)
