"""Identify a tentacle's segments through its coupled model, from one run of the tentacle itself.

A segment's own fit (:func:`segment.fit_segments`, eq. 2-3 or the output error of eq. 1) sees
one actuator: on a tentacle, the gravity and the motion of the segments below reach each segment
as an input that model does not have, and a fit of the figure-eight's closed-loop trace returns
nonsense (a1 = 20-150 1/s^2 for segments of 3600-5600: ``docs/benchmarks.md``). Here the model
is the whole tentacle, the coordinator's lumped coupled model (:func:`tentacle.tentacle_closed_loop`
with the coupling ``full``), driven tick by tick by the duties the segments applied, and every
segment's plant parameters of every tentacle are fitted at once by gradient descent through it
(optax's Adam, on ``log a1, log a2, log b`` and the duty bias)::

    q_model = coupled lumped plant(duty(n) - 50; a1, a2, b, bias_duty, the description's rest)
    L = mean_{t, i} (q_model(t, i) - x(t, i))^2          per tentacle, recorded at 100 Hz

Each tentacle's loss is its own (a batch of tentacles is a batch of independent fits). The
stiffness stays as described, so each segment's inertia follows its fitted a1 (``J = k / a1``,
:func:`tentacle.geometry`). The dead time, the chambers' gains, the moment limit and the drift
stay as the description gives them (the dead time is a whole number of ticks, not a gradient's
variable). The run must start at rest (the model starts every segment at 0 rad, 0 rad/s), as a
run that blends in from rest does (``tentacle sim``, ``tentacle demo``: their first 2 s).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import segment
import sims
from segment.internal import ParameterError, check_positive, check_positive_int

from ._chain import geometry
from ._closed_loop import checkpointing, tentacle_closed_loop
from ._description import Tentacle
from ._feedforward import model_geometry, plan_channels
from ._payload import payload_adaptation
from ._plan import COORDINATOR_HZ
from ._rollout import segment_columns, tentacle_rollout

#: The plant fields :func:`fit_coupled` can fit, each with how it is optimized.
COUPLED_FIT_FIELDS = {"a1": "log", "a2": "log", "b": "log", "bias_duty": "linear"}
#: Ticks per recorded sample of the fit's loss (100 Hz at 1 kHz).
RECORD_EVERY = 10
#: The fewest ticks a fit accepts (0.5 s at 1 kHz: a few of the slow pole's time constants).
MIN_TICKS = 500
#: A run "at rest" at its start: the mean of its first :data:`REST_TICKS` readings within this
#: of 0 [rad] (one reading is not enough: 2048 of them, 256 tentacles x 8 segments, had one at
#: 4 sigma of the sensor noise, 1.7 deg).
REST_RAD = 0.02
REST_TICKS = 20


class CoupledFit(NamedTuple):
    """What :func:`fit_coupled` returns.

    Attributes:
        plants: :class:`sims.PlantParams`, leaves ``(S, B)``: the description's plants with the
            fitted fields replaced, one column per tentacle.
        tentacles: one :class:`tentacle.Tentacle` per tentacle, its plants the fitted ones.
        loss_rad2: ``(iterations,)`` the mean squared angle error [rad^2] over the batch at
            each iteration's parameters (before its step).
        rms_deg: ``(B,)`` RMS [deg] of the fitted model's angles less the measured ones.
        start_rms_deg: ``(B,)`` the same at the description's plants.
    """

    plants: sims.PlantParams
    tentacles: tuple
    loss_rad2: np.ndarray
    rms_deg: np.ndarray
    start_rms_deg: np.ndarray


def _check_run(duty, x, n_seg: int):
    duty = np.asarray(duty, np.float64)
    x = np.asarray(x, np.float64)
    if duty.ndim == 2:
        duty, x = duty[:, :, None], (x[:, :, None] if x.ndim == 2 else x)
    if duty.ndim != 3 or x.shape != duty.shape:
        raise ParameterError("x", f"duty and x must both be (ticks, segments) or (ticks, segments, tentacles), got "
                                  f"{np.shape(duty)} and {np.shape(x)}")
    if duty.shape[1] != n_seg:
        raise ParameterError("duty", f"the run has {duty.shape[1]} segments; the tentacle has {n_seg}")
    if duty.shape[0] < MIN_TICKS:
        raise ParameterError("duty", f"the run must have at least {MIN_TICKS} ticks, got {duty.shape[0]}")
    for name, arr in (("duty", duty), ("x", x)):
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise ParameterError(name, f"{name} is not finite at tick {bad[0]}, segment {bad[1]}")
    if np.any((duty < 0.0) | (duty > 100.0)):
        raise ParameterError("duty", "duty must be in [0, 100] %")
    start = np.abs(np.mean(x[:REST_TICKS], axis=0)).max()
    if start > REST_RAD:
        raise ParameterError("x", f"the run must start at rest: its first {REST_TICKS} readings average "
                                  f"{np.degrees(start):.2f} deg (at most {np.degrees(REST_RAD):.2f})")
    return duty, x


def _model_q(z, base: sims.PlantParams, columns, shape, setpoints, n_ticks: int, checkpoint_ticks):
    """The coupled lumped model's recorded angles ``(R, S, B)`` [rad] at the parameters ``z``."""
    fitted = {k: (jnp.exp(v) if COUPLED_FIT_FIELDS[k] == "log" else v) for k, v in z.items()}
    plants = base._replace(**fitted)
    geo = geometry(*(jnp.asarray(a, jnp.float32) for a in shape[:5]), plants.a1, jnp.asarray(shape[5], jnp.float32))
    out = tentacle_closed_loop(columns, plants, geo, setpoints, 1, n_ticks, coupling="full", record_every=RECORD_EVERY,
                               checkpoint_ticks=checkpoint_ticks, controller=segment.mrac())
    return out.q


def _per_tentacle(z, base, columns, shape, setpoints, measured, n_ticks: int, checkpoint_ticks):
    q = _model_q(z, base, columns, shape, setpoints, n_ticks, checkpoint_ticks)
    return jnp.mean((q - measured) ** 2, axis=(0, 1))  # (B,) [rad^2]


def _total(z, base, columns, shape, setpoints, measured, n_ticks: int, checkpoint_ticks):
    """The sum of the tentacles' losses [(0.01 rad)^2] (each tentacle's parameters get their own
    loss's gradient), and each tentacle's mean squared error ``(B,)`` [rad^2] beside it."""
    errors = _per_tentacle(z, base, columns, shape, setpoints, measured, n_ticks, checkpoint_ticks)
    return jnp.sum(errors) * 1e4, errors


_STATIC = ("n_ticks", "checkpoint_ticks")
_value_and_grad = jax.jit(jax.value_and_grad(_total, has_aux=True), static_argnames=_STATIC)


def fit_coupled(tentacle: Tentacle, duty, x, *, names=tuple(COUPLED_FIT_FIELDS), iterations: int = 60,
                learning_rate: float = 0.05, checkpoint_ticks="auto") -> CoupledFit:
    """Fit each segment's ``names`` (of :data:`COUPLED_FIT_FIELDS`) for B tentacles built as
    ``tentacle`` describes them, from one run of each (module docstring).

    Args:
        tentacle: the description: its geometry, stiffness and the plant fields not fitted, and
            the starting values of those fitted.
        duty: the duty [%] each segment applied at each tick, ``(n, S)`` or ``(n, S, B)``,
            from rest (the first tick's state 0); ``x``: its measured angle [rad], the same shape.
        iterations, learning_rate: Adam's steps and rate (on the logarithms: 0.05 is about 5 %
            a step).
        checkpoint_ticks: as :func:`tentacle.tune_problem`'s (``"auto"``: a plain scan while B
            tentacles x n ticks stay within 16 x 8000).

    Raises ``ValueError`` (a :class:`segment.ParameterError` naming ``duty``, ``x``, ``names``,
    ...) for a run that is not finite, not at rest at its start, of other shapes or too short.
    """
    import optax

    names = tuple(names)
    unknown = sorted(set(names) - set(COUPLED_FIT_FIELDS))
    if unknown or not names:
        raise ParameterError("names", f"names must be some of {', '.join(COUPLED_FIT_FIELDS)}, got {list(names)}")
    iterations = check_positive_int("iterations", iterations)
    learning_rate = float(check_positive("learning_rate", learning_rate))
    n_seg = len(tentacle.lengths_m)
    duty, x = _check_run(duty, x, n_seg)
    n_ticks, _, batch = duty.shape
    full = lambda a: np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float32).reshape(n_seg, -1),  # noqa: E731
                                                          (n_seg, batch)))
    base = jax.tree.map(full, tentacle.plants)._replace(noise_std_rad=np.zeros((n_seg, batch), np.float32))
    cols = segment_columns(tentacle.controllers)
    # gamma 0 and theta 1: the segment's duty is u_c + 50, the duty it applied
    columns = cols._replace(gamma=np.zeros_like(cols.gamma), theta_init=np.ones_like(cols.theta_init),
                            theta_min=np.minimum(cols.theta_min, 1.0), theta_max=np.maximum(cols.theta_max, 1.0))
    shape = (tentacle.lengths_m[:, None], tentacle.twists_rad[:, None], tentacle.masses_kg[:, None],
             np.float32(tentacle.tip_payload_kg), tentacle.stiffness_nm_per_rad[:, None], tentacle.gravity_m_s2)
    setpoints = jnp.asarray(duty - segment.DUTY_CENTER, jnp.float32)
    measured = jnp.asarray(x[::RECORD_EVERY][: -(-n_ticks // RECORD_EVERY)], jnp.float32)
    static = dict(n_ticks=int(n_ticks), checkpoint_ticks=checkpointing(checkpoint_ticks, batch, n_ticks))
    args = (base, columns, shape, setpoints, measured)
    value_and_grad = functools.partial(_value_and_grad, **static)
    z = {k: np.asarray(np.log(getattr(base, k)) if COUPLED_FIT_FIELDS[k] == "log" else getattr(base, k), np.float32)
         for k in names}
    if any(not np.all(np.isfinite(v)) for v in z.values()):
        raise ParameterError("tentacle", f"the description's plants must have finite, positive {', '.join(names)}")
    optimizer = optax.adam(learning_rate)
    state = optimizer.init(z)
    losses, start_errors = [], None
    for _ in range(iterations):
        (value, errors), grads = value_and_grad(z, *args)
        start_errors = np.asarray(errors) if start_errors is None else start_errors
        losses.append(float(value) / 1e4 / batch)
        updates, state = optimizer.update(grads, state, z)
        z = jax.tree.map(np.asarray, optax.apply_updates(z, updates))
    # the fitted parameters' errors: the same program once more (its gradient unused), not a second one to compile
    errors = np.asarray(value_and_grad(z, *args)[0][1])
    fitted = {k: np.asarray(np.exp(v) if COUPLED_FIT_FIELDS[k] == "log" else v, float) for k, v in z.items()}
    plants = base._replace(**fitted)
    tentacles = tuple(tentacle._replace(plants=jax.tree.map(lambda a, b=b: np.asarray(a, float)[:, b], plants))
                      for b in range(batch))
    return CoupledFit(plants, tentacles, np.asarray(losses), np.degrees(np.sqrt(errors)),
                      np.degrees(np.sqrt(start_errors)))


#: The first seconds of each tentacle's run that identify it, and the fit's Adam steps
#: (``tentacle experiment compare --identify``, ``examples/identify_coupled.py``).
IDENT_S = 5.0
IDENT_ITERATIONS = 60


def two_channel_run(tentacle: Tentacle, plants: sims.PlantParams, x_d, duration_s: float, *, coupling: str,
                    seed: int = 0, record_hz: float = segment.RECORD_HZ_PAPER, noise_seeds=None):
    """B tentacles built as ``tentacle`` describes them with the plants ``plants`` ``(S, B)``,
    run from rest for ``duration_s`` [s] along ``x_d`` ``(T, S)`` [rad] (100 Hz rows) on the
    description's two-channel plan (planned on its own lumped model) and its controllers
    (:func:`segment.adaptive_mrac`), on the plant ``coupling``: a :class:`tentacle.TentacleTrace`
    recorded at ``record_hz``. ``seed``, ``noise_seeds``: the sensor noise's. The coordinator's
    payload estimate runs where the description's ``payload_gain_per_s`` is above 0."""
    ctrl = tentacle.controllers
    dt = float(np.asarray(ctrl.dt_s).reshape(-1)[0])
    every = int(round(1.0 / (COORDINATOR_HZ * dt)))  # the coordinator's 100 Hz updates
    u_c, u_ff = plan_channels(ctrl.model, model_geometry(tentacle), tentacle.plants, x_d, every, dt,
                              feedforward="two-channel")
    payload = payload_adaptation(tentacle, x_d, every, dt) if tentacle.payload_gain_per_s > 0.0 else None
    geo = geometry(tentacle.lengths_m[:, None], tentacle.twists_rad[:, None], tentacle.masses_kg[:, None],
                   tentacle.tip_payload_kg, tentacle.stiffness_nm_per_rad[:, None], np.asarray(plants.a1),
                   tentacle.gravity_m_s2)
    return tentacle_rollout(segment_columns(ctrl), plants, geo, u_c, every, duration_s, coupling=coupling, seed=seed,
                            record_hz=record_hz, chunk_s=min(5.0, duration_s), feedforward=u_ff,
                            controller=segment.adaptive_mrac(), noise_seeds=noise_seeds, payload=payload)


def identify_tentacles(tentacle: Tentacle, plants: sims.PlantParams, x_d, *, ident_s: float = IDENT_S,
                       iterations: int = IDENT_ITERATIONS, coupling: str = "distributed", seed: int = 0,
                       noise_seeds=None) -> CoupledFit:
    """Identify B tentacles built as ``tentacle`` describes them with the plants ``plants``
    ``(S, B)``: each runs the first ``ident_s`` [s] of the path ``x_d`` ``(T, S)`` [rad] (100 Hz
    rows) from rest (:func:`two_channel_run`, on the plant ``coupling``, default the
    distributed-mass one), recorded at 1 kHz, and is fitted by :func:`fit_coupled`
    (``iterations`` steps). ``seed``, ``noise_seeds``: the sensor noise's."""
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    run = two_channel_run(tentacle, plants, x_d, float(check_positive("ident_s", ident_s)), coupling=coupling,
                          seed=seed, record_hz=1.0 / dt, noise_seeds=noise_seeds)
    return fit_coupled(tentacle, run.duty, run.x, iterations=iterations)
