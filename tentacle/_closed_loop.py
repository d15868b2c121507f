"""A differentiable closed loop of one coupled tentacle: one pure function of JAX pytrees.

:func:`tentacle_closed_loop` runs, per 1 kHz tick and for every segment, the tick of
:func:`tentacle.tentacle_rollout` itself (:func:`tentacle._rollout._tick`: MRAC on the
coordinator's held u_c, eq. 4-8; the plant chain of :mod:`sims`; the coupling of
:func:`tentacle._dynamics.tick_coupling`), with its carry (a tuple of S ``(ControllerState,
PlantState)``, one per segment)::

    u_c(n) = setpoints[n // setpoint_every];  y(n) = q(n) + noise
    m = sims.plant_actuate(...) + tick_coupling(geometry, q, q', ...)
    (q, q')(n + 1) = exact ZOH tick of q'' + a2 q' + a1 q = b m

As :func:`sims.closed_loop` (whose block scan it shares, :func:`sims._closed_loop.scan_ticks`):
every parameter traced, the plants discretized by the traced :func:`sims.discretize`, the
precision the parameters' (float32, or float64 under ``jax.enable_x64``), the ticks scanned in
``jax.checkpoint`` blocks so that reverse mode keeps its memory bounded. Where the plant chain
is not differentiable the gradient is what :mod:`sims._closed_loop` says (dead time 0, clamps
0 while saturated, the moment limit's knee C1, switched PWM piecewise linear); the coupling
is smooth in q, q', the masses and the lengths (the arc terms switch to their Taylor series
below 0.5 rad, where the two forms agree to rounding, value and slopes).

Shapes: per-segment leaves ``(S,)`` for one tentacle; ``(S,) + batch`` runs a batch of
tentacles batch-last, elementwise, as :func:`tentacle.tentacle_rollout` does (the form the
fast rollouts use); ``jax.vmap`` over single tentacles gives the same numbers.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

import segment
import sims
from sims.internal import CHECKPOINT_TICKS, as_dtype, batch_seeds, check_static, loop_dtype, positive_int, scan_ticks

from ._chain import Geometry
from ._dynamics import COUPLINGS, tip_positions
from ._rollout import _Fixed, _tick

#: The most tentacles x ticks a gradient runs as a plain scan under :func:`checkpointing`'s
#: ``"auto"`` (16 tentacles x 8 s at 1 kHz).
PLAIN_SCAN_TICKS = 16 * 8000
#: Ticks per rematerialized block beyond it.
AUTO_CHECKPOINT_TICKS = 250


def checkpointing(checkpoint_ticks, tentacles: int, n_ticks: int):
    """``checkpoint_ticks`` for :func:`tentacle_closed_loop`: ``"auto"`` is ``None`` (one plain
    scan: it compiles faster, measured 85 against 102 s for tune's gradient, and keeps every
    tick's residuals) while ``tentacles x n_ticks <= PLAIN_SCAN_TICKS``, else
    :data:`AUTO_CHECKPOINT_TICKS`; ``None`` or a positive int as given."""
    if checkpoint_ticks == "auto":
        return None if tentacles * n_ticks <= PLAIN_SCAN_TICKS else AUTO_CHECKPOINT_TICKS
    if checkpoint_ticks is None:
        return None
    return positive_int("checkpoint_ticks", checkpoint_ticks)


class TentacleClosedLoop(NamedTuple):
    """What :func:`tentacle_closed_loop` returns (JAX arrays, time first).

    Attributes:
        t: sample times [s], ``(R,)``, ``R = ceil(n_ticks / record_every)`` (the first tick
            of every ``record_every``).
        x, q, x_m, u_c, duty, theta: ``(R, S) + batch``: measured angle [rad], true angle
            [rad], reference-model angle [rad], u_c [duty units], duty [%], theta [-].
        tip: the tentacle's tip (the last segment's) in the base frame [m], ``(R, 3) + batch``,
            from the recorded true angles q (:func:`tentacle._dynamics.tip_positions`).
    """

    t: jnp.ndarray
    x: jnp.ndarray
    q: jnp.ndarray
    x_m: jnp.ndarray
    u_c: jnp.ndarray
    duty: jnp.ndarray
    theta: jnp.ndarray
    tip: jnp.ndarray


def _segment_model(model: sims.PlantModel, i: int) -> sims.PlantModel:
    """Segment ``i`` of plants discretized together (Phi and Gamma have their component axis first)."""
    take = lambda a: a[i] if jnp.ndim(a) else a
    return sims.PlantModel(jax.tree.map(take, model.params), model.phi[:, i], model.gam[:, i],
                           take(model.delay_ticks), take(model.drift_alpha), take(model.dt_s))


def tentacle_closed_loop(ctrl_params: segment.ControllerParams, plant_params, geometry: Geometry, setpoints,
                         setpoint_every: int, n_ticks: int, *, coupling: str = "full", record_every: int = 1,
                         seed=0, noise_seeds=None, pwm: str = "averaged",
                         checkpoint_ticks: int | None = CHECKPOINT_TICKS, feedforward=None,
                         controller: segment.SegmentController | None = None) -> TentacleClosedLoop:
    """Simulate a tentacle of S segments under MRAC on the coordinator's setpoints; pure and
    differentiable (``jax.jit``, ``jax.vmap``, ``jax.grad``).

    Args:
        ctrl_params: :class:`segment.ControllerParams`, leaves ``(S,)`` (``(S,) + batch`` for
            a batch of tentacles) or scalars: gamma [1/(rad^2 s)], ``model.bm`` b_m [rad/(s^2
            duty unit)], ...; the tick ``dt_s`` [s] is shared.
        plant_params: :class:`sims.PlantParams`, leaves ``(S,)`` (or ``(S,) + batch``):
            a1 [1/s^2], a2 [1/s], b [rad/(s^2 duty unit)], ... , discretized here by
            :func:`sims.discretize` (differentiable); or a :class:`sims.PlantModel` already
            discretized (Phi ``(4, S) + batch``), as :func:`tentacle.tentacle_rollout` uses.
        geometry: :class:`tentacle.Geometry`, leaves ``(S,)`` (or ``(S,) + batch``),
            gravity ``(3,)`` (or ``(3,) + batch``); build it from traced values with
            :func:`tentacle.geometry` (differentiable in the payload [kg], masses, ...).
        setpoints: u_c [duty units], ``(T_c, S)`` (or ``(T_c, S) + batch``), one row per
            coordinator update, held for ``setpoint_every`` ticks (the last row after the end).
        setpoint_every, n_ticks: ticks per setpoint row and ticks to simulate (static).
        coupling: ``full``, ``gravity`` or ``none`` (static).
        record_every: record the first tick of every ``record_every`` (static).
        seed: sensor-noise seed (traced): the seeds are ``sims.internal.noise_seeds(seed, S *
            B)`` in C order over ``(S,) + batch``, as :func:`tentacle.tentacle_rollout` draws.
        noise_seeds: uint32 seeds ``(S,) + batch`` instead (to ``vmap`` single tentacles
            with the seeds of a batched run).
        pwm: ``"averaged"`` or ``"switched"`` (static).
        checkpoint_ticks: ticks per rematerialized block in reverse mode (static; ``None``: one
            plain scan).
        feedforward: the second channel u_ff [duty units], shaped as ``setpoints`` (traced), or None.
        controller: the segments' u_c controller (static): :func:`segment.mrac` (the default) or
            :func:`segment.adaptive_mrac` (the law family of ``ctrl_params.gains``, and u_ff).

    Returns:
        A :class:`TentacleClosedLoop`, time first, in the parameters' precision (at
        least float32).
    """
    if coupling not in COUPLINGS:
        raise ValueError(f"unknown coupling {coupling!r}; choose one of {', '.join(COUPLINGS)}")
    n_ticks, record_every, checkpoint_ticks = check_static(n_ticks, record_every, pwm, checkpoint_ticks)
    setpoint_every = positive_int("setpoint_every", setpoint_every)
    controller = segment.mrac() if controller is None else controller
    if controller.reference_kind != "u_c":
        raise ValueError(f"the segments run a u_c controller on the coordinator's setpoints, got {controller.name!r}")
    return _tentacle_closed_loop(ctrl_params, plant_params, geometry, setpoints, seed, noise_seeds, feedforward,
                                 controller=controller, setpoint_every=setpoint_every, n_ticks=n_ticks, coupling=coupling,
                                 record_every=record_every, switched=pwm == "switched",
                                 checkpoint_ticks=checkpoint_ticks)


@functools.partial(jax.jit, static_argnames=("controller", "setpoint_every", "n_ticks", "coupling", "record_every",
                                             "switched", "checkpoint_ticks"))
def _tentacle_closed_loop(ctrl_params, plant, geometry, setpoints, seed, noise_seeds, feedforward, *, controller,
                          setpoint_every, n_ticks, coupling, record_every, switched, checkpoint_ticks):
    dtype = loop_dtype(ctrl_params, plant, geometry)
    ctrl_params, plant, geometry, setpoints = as_dtype((ctrl_params, plant, geometry, setpoints), dtype)
    params = plant.params if isinstance(plant, sims.PlantModel) else plant
    per_segment = jax.tree.leaves((ctrl_params, params, geometry._replace(gravity=None), setpoints[0]))
    rank = max(jnp.ndim(a) for a in per_segment)
    # segments lead: (S,) and (S, B) leaves align on S (a scalar is shared by every segment)
    lead = lambda a: jnp.reshape(a, jnp.shape(a) + (1,) * (rank - jnp.ndim(a))) if jnp.ndim(a) else a
    shape = jnp.broadcast_shapes(*(jnp.shape(lead(a)) for a in per_segment))  # (S,) + batch
    n_seg = shape[0]
    full = lambda tree: jax.tree.map(lambda a: jnp.broadcast_to(lead(a), shape), tree)
    setpoints = jnp.broadcast_to(jnp.reshape(setpoints, setpoints.shape + (1,) * (rank + 1 - setpoints.ndim)),
                                 setpoints.shape[:1] + shape)
    if feedforward is not None:
        feedforward = jnp.asarray(feedforward, dtype)
        feedforward = jnp.broadcast_to(jnp.reshape(feedforward, feedforward.shape + (1,) * (rank + 1 - feedforward.ndim)),
                                       setpoints.shape)
    ctrl_params = full(ctrl_params)
    geometry = full(geometry._replace(gravity=None))._replace(gravity=geometry.gravity)
    dt = jnp.ravel(ctrl_params.dt_s)[0]
    if isinstance(plant, sims.PlantModel):
        models = plant._replace(params=full(plant.params))
    else:
        models = sims.discretize(full(plant), dt)
    models = tuple(_segment_model(models, i) for i in range(n_seg))
    ctrls = tuple(jax.tree.map(lambda a, i=i: a[i], ctrl_params) for i in range(n_seg))
    seeds = batch_seeds(seed, noise_seeds, shape)
    carry = tuple((controller.init(ctrls[i]), sims.plant_init(models[i], seeds[i])) for i in range(n_seg))
    step = functools.partial(_tick, controller, coupling, switched, setpoint_every,
                             _Fixed(ctrls, models, geometry, setpoints, feedforward))

    def tick(c):
        return step(c, sims.sensor_noise(seeds, c[0][0].tick))  # this tick's noise, (S,) + batch

    _, records = scan_ticks(tick, carry, n_ticks, record_every, checkpoint_ticks, once=True)  # a large tick
    q = records[1]  # (R, S) + batch
    tip = tip_positions(geometry, [q[:, i] for i in range(n_seg)])[-1]  # (3, R) + batch
    t = jnp.arange(q.shape[0], dtype=dtype) * (record_every * dt)
    return TentacleClosedLoop(t, *records, jnp.moveaxis(tip, 0, 1))
