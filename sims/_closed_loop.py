"""A differentiable closed loop of independent segments: one pure function of JAX pytrees.

:func:`closed_loop` runs, per 1 kHz tick ``n`` and for every actuator of the batch, the tick
of :func:`sims.rollout` itself (:func:`sims._rollout._tick`: one source for every law and
every plant step)::

    r(n) = reference.value(n dt);  y(n) = x(n) + noise_std noise(seed, n)
    output, ctrl_state = controller.step(ctrl_params, ctrl_state, SegmentObs(r, y))   (eq. 4-10)
    plant_state = plant.step(model, plant_state, output.duty, n)

It differs from :func:`sims.rollout` in what it is for, not in what a tick computes: every
parameter is a traced input (changing gamma or a1 does not recompile), the plants are
discretized inside by the traced :func:`sims.discretize` (a matrix exponential,
differentiable in a1, a2, b), the precision follows the parameters (float32, or float64 under
``jax.enable_x64``), the result is JAX arrays, and reverse mode keeps its memory bounded:
the ticks are scanned in blocks of ``checkpoint_ticks``, each block under ``jax.checkpoint``,
so the gradient stores one carry per block and the residuals of one block at a time
(``O(n_ticks / checkpoint_ticks + checkpoint_ticks)`` instead of ``O(n_ticks)``).

Where the plant and the laws are not differentiable, ``jax.grad`` gives:

* dead time: ``delay_s`` is rounded to whole ticks, so d/d delay_s is exactly 0.
* clamps: the duty's (eq. 4's ``clip(., 20, 80)`` and the valves' own), u_c's ``+/- uc_limit``
  and theta's guard bounds give 0 while saturated (a clamped duty does not move with any
  parameter upstream); exactly at a bound ``jnp.clip`` gives half the unclamped slope (a
  subgradient). The loss is piecewise smooth, with kinks where a clamp engages.
* moment limit: a rational knee, C1 (:func:`sims.soft_limit`): above ``0.8 moment_limit`` the
  slope is ``1 / (1 + z)^2``, finite and nonzero, and d/d moment_limit is finite; no stand-in
  is needed. Two single points get JAX's tie rules instead of the slope 1: exactly at the knee
  0.75, and at ``u == 0`` 0 (``jnp.sign``), which happens only while the dead-time line still
  holds its initial 50 % duty (with zero bias), where nothing upstream depends on the parameters.
* chamber asymmetry ``where(u >= 0, gain_pos, gain_neg) u``: the one-sided slope of the side
  ``u`` is on (the loss is continuous and piecewise smooth across ``u = 0``).
* switched PWM: the tick's mean of the 60 Hz square wave is piecewise linear in the duty;
  its exact derivative is 0 on a tick where the valve stays open or closed throughout, and
  ``1 / (pwm_hz dt)`` (the whole duty change lands within the tick) on a tick that contains
  the falling edge: exact almost everywhere, its mean over a PWM period the averaged PWM's
  slope 1. No smoothing is applied.
* the start hold ``t < hold_s`` and the tick grid: d/d hold_s is 0.
* sensor noise: a fixed function of (seed, tick), so the gradient is exact for that draw.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from segment import SegmentController

from . import _plant, _rollout
from ._plant import PWM_MODES, PlantModel

#: Default ticks per checkpointed block: the gradient's memory is about ``n_ticks /
#: checkpoint_ticks`` carries plus the residuals of ``checkpoint_ticks`` ticks, so a block near
#: ``sqrt(n_ticks)`` (20 s at 1 kHz: 141) keeps both small.
CHECKPOINT_TICKS = 200


class ClosedLoopTrace(NamedTuple):
    """What :func:`closed_loop` returns (JAX arrays, time first, in the loop's precision).

    Attributes:
        t: sample times [s], ``(R,)`` with ``R = ceil(n_ticks / record_every)``: the first
            tick of every ``record_every`` is recorded, as :func:`sims.rollout` records.
        reference: the reference at those ticks (u_c [duty units] or x_d [rad]), ``(R,) + batch``.
        x: measured angle y = x + noise [rad]; ``x_m``: reference-model angle [rad];
            ``u_c``: nominal input [duty units]; ``duty``: duty [%]; ``theta``: adaptive gain
            [-]; each ``(R,) + batch``.
    """

    t: jnp.ndarray
    reference: jnp.ndarray
    x: jnp.ndarray
    x_m: jnp.ndarray
    u_c: jnp.ndarray
    duty: jnp.ndarray
    theta: jnp.ndarray


def loop_dtype(*trees):
    """The precision a loop runs in: the floating leaves' common type, at least float32."""
    leaves = [leaf for leaf in jax.tree.leaves(trees) if jnp.issubdtype(jnp.result_type(leaf), jnp.floating)]
    return jnp.result_type(jnp.float32, *leaves)


def as_dtype(tree, dtype):
    """Floating leaves of ``tree`` as ``dtype`` (integer leaves, such as the dead time in
    ticks, stay as they are)."""
    def cast(leaf):
        leaf = jnp.asarray(leaf)
        return leaf.astype(dtype) if jnp.issubdtype(leaf.dtype, jnp.floating) else leaf
    return jax.tree.map(cast, tree)


def _ticks(tick: Callable, carry, n: int, every: int, once: bool = False):
    """``n`` ticks (static) of ``tick: carry -> (carry, signals)``, the first of every
    ``every`` recorded: ``(carry, records)``, records ``(ceil(n / every),) + signal``.

    ``once``: ``tick`` is traced once, one scan over the ticks, each keeping its signals when it
    is the first of its period (a select); otherwise the first tick of a period runs apart from
    a scan of the others, two copies of the tick in the program and six in the gradient's
    rematerialized blocks. For a large tick (the tentacle's) once compiles in about 60 % of the
    time (its gradient: 19.0 -> 11.1 s at 2 segments, 121.5 -> 86.6 s at 8) and runs no slower
    (docs/benchmarks.md, 2026-12-24). A single actuator's small tick keeps the two copies, as
    :func:`tentacle.tentacle_rollout` keeps them for its small ticks, whose selects cost 30 %.
    """
    if not once:
        def quiet(c, length):
            return lax.scan(lambda c, _: (tick(c)[0], None), c, None, length=length)[0] if length else c

        def first_then_quiet(c, length):
            c, signals = tick(c)
            return quiet(c, length - 1), signals

        period = first_then_quiet
    else:
        signal_shapes = jax.eval_shape(lambda c: tick(c)[1], carry)
        none_yet = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), signal_shapes)

        def one(state, first):
            c, kept = state
            c, signals = tick(c)
            return (c, jax.tree.map(lambda s, k: jnp.where(first, s, k), signals, kept)), None

        def period(c, length):
            (c, kept), _ = lax.scan(one, (c, none_yet), jnp.arange(length) == 0)
            return c, kept

    full, part = divmod(n, every)
    carry, records = lax.scan(lambda c, _: period(c, every), carry, None, length=full)
    if part:
        carry, last = period(carry, part)
        records = jax.tree.map(lambda r, s: jnp.concatenate([r, s[None]]), records, last)
    return carry, records


def scan_ticks(tick: Callable, carry, n_ticks: int, record_every: int, checkpoint_ticks: int | None,
               once: bool = False):
    """``n_ticks`` of ``tick`` (see :func:`_ticks`) in blocks of about ``checkpoint_ticks``
    (rounded up to whole recording periods), each block rematerialized in reverse mode
    (``jax.checkpoint``); ``None``: one plain scan (reverse mode then stores every tick's
    residuals). Returns ``(carry, records)``, records ``(R,) + signal``, the same values
    either way. ``once``: trace ``tick`` once (see :func:`_ticks`)."""
    if checkpoint_ticks is None:
        return _ticks(tick, carry, n_ticks, record_every, once)
    block = record_every * max(1, -(-checkpoint_ticks // record_every))
    n_blocks, tail = divmod(n_ticks, block)
    # prevent_cse=False: the recomputation runs in the backward scan, apart from the forward, so XLA
    # cannot merge the two (no barrier needed, as JAX advises for checkpoints under a scan)
    run_block = jax.checkpoint(lambda c: _ticks(tick, c, block, record_every, once), prevent_cse=False)
    carry, records = lax.scan(lambda c, _: run_block(c), carry, None, length=n_blocks)
    records = jax.tree.map(lambda r: r.reshape((-1,) + r.shape[2:]), records)
    if tail:
        carry, rest = jax.checkpoint(lambda c: _ticks(tick, c, tail, record_every, once), prevent_cse=False)(carry)
        records = jax.tree.map(lambda r, s: jnp.concatenate([r, s]), records, rest)
    return carry, records


def _batch_shape(ctrl_params, plant):
    plant_shapes = [jnp.shape(leaf) for leaf in jax.tree.leaves(plant.params if isinstance(plant, PlantModel)
                                                                 else plant)]
    if isinstance(plant, PlantModel):
        plant_shapes.append(jnp.shape(plant.phi)[1:])
    return jnp.broadcast_shapes(*plant_shapes, *(jnp.shape(leaf) for leaf in jax.tree.leaves(ctrl_params)))


def positive_int(name: str, value) -> int:
    """``value`` as a Python int (NumPy integers too); ``ValueError`` unless it is one and >= 1."""
    try:
        number = operator.index(value)  # Python and NumPy integers (static: they shape the program)
    except TypeError:
        number = 0
    if number < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return number


def check_static(n_ticks, record_every, pwm, checkpoint_ticks) -> tuple:
    """A loop's static arguments as Python ints, ``(n_ticks, record_every, checkpoint_ticks)``;
    ``ValueError`` for one out of range or an unknown PWM mode."""
    if pwm not in PWM_MODES:
        raise ValueError(f"pwm must be one of {PWM_MODES}, got {pwm!r}")
    return (positive_int("n_ticks", n_ticks), positive_int("record_every", record_every),
            None if checkpoint_ticks is None else positive_int("checkpoint_ticks", checkpoint_ticks))


def closed_loop(controller: SegmentController, ctrl_params, plant_params, reference, n_ticks: int, *,
                record_every: int = 1, seed=0, noise_seeds=None, pwm: str = "averaged",
                checkpoint_ticks: int | None = CHECKPOINT_TICKS) -> ClosedLoopTrace:
    """Simulate a batch of independent segments in closed loop for ``n_ticks`` ticks; pure and
    differentiable (``jax.jit``, ``jax.vmap``, ``jax.grad``).

    Args:
        controller: ``segment.mrac()``, ``segment.inverse_dynamics()`` or
            ``segment.inverse_dynamics_mrac()`` (static).
        ctrl_params: :class:`segment.ControllerParams`; each leaf a scalar (shared) or
            ``batch``-shaped: gamma [1/(rad^2 s)], theta bounds [-], the reference model's
            a1m [1/s^2], a2m [1/s], b_m (``model.bm``) [rad/(s^2 duty unit)], ... The tick
            ``dt_s`` [s] is shared (a scalar, or all equal: the first is used).
        plant_params: :class:`sims.PlantParams` (a1 [1/s^2], a2 [1/s], b [rad/(s^2 duty
            unit)], delay_s [s], ...; leaves scalar or ``batch``), discretized here by
            :func:`sims.discretize` (differentiable); or a :class:`sims.PlantModel` already
            discretized (by :func:`sims.discretize_on_host`, as :func:`sims.rollout` does:
            then the loop is the rollout's tick for tick, and a1, a2, b enter only through
            Phi and Gamma).
        reference: a :mod:`sims` reference (``Sine``, ``Steps``, ``Knob``, ``Samples``),
            batched or shared; its values are traced.
        n_ticks: ticks to simulate (static).
        record_every: record the first tick of every ``record_every`` (static).
        seed: sensor-noise seed (traced); the per-actuator seeds are
            ``sims.internal.noise_seeds(seed, N)`` in C order, as :func:`sims.rollout` draws.
        noise_seeds: uint32 seeds of the batch's shape, instead of ``seed`` (to ``vmap`` single
            segments with the seeds of a batched run).
        pwm: ``"averaged"`` or ``"switched"`` (static).
        checkpoint_ticks: ticks per rematerialized block in reverse mode (static); ``None``
            for one plain scan. The values are the same either way.

    Returns:
        A :class:`ClosedLoopTrace`, time first: ``(R,) + batch``. Its precision is the
        parameters' (at least float32): float32 inputs give :func:`sims.rollout`'s numbers,
        float64 inputs (under ``jax.enable_x64``) run the whole loop in float64 (the sensor
        noise is still a float32 draw).

    Example: the gradient of a tracking loss with respect to gamma, for two actuators.

    >>> import jax, jax.numpy as jnp, segment, sims
    >>> ctrl = segment.controller_params(gamma_paper=0.01, bm=segment.BM_STEP_PAPER)
    >>> plants = sims.sample_population(2, seed=0)
    >>> def loss(gamma):
    ...     out = sims.closed_loop(segment.inverse_dynamics_mrac(), ctrl._replace(gamma=gamma), plants,
    ...                            sims.step(0.2), 500)
    ...     return jnp.mean((out.x - out.x_m) ** 2)
    >>> g = jax.grad(loss)(ctrl.gamma)
    >>> g.shape, bool(jnp.isfinite(g))
    ((), True)
    """
    if not isinstance(controller, SegmentController):
        raise ValueError(f"controller must be a segment.SegmentController, got {type(controller).__name__}")
    n_ticks, record_every, checkpoint_ticks = check_static(n_ticks, record_every, pwm, checkpoint_ticks)
    return _closed_loop(controller, ctrl_params, plant_params, reference, seed, noise_seeds, n_ticks=n_ticks,
                        record_every=record_every, switched=pwm == "switched", checkpoint_ticks=checkpoint_ticks)


def batch_seeds(seed, noise_seeds, shape):
    """The uint32 noise seeds of a batch ``shape``: ``noise_seeds`` broadcast, or drawn from
    ``seed`` in C order as the rollouts draw them."""
    if noise_seeds is not None:
        return jnp.broadcast_to(jnp.asarray(noise_seeds, jnp.uint32), shape)
    return _rollout.noise_seeds(seed, math.prod(shape)).reshape(shape)


@functools.partial(jax.jit, static_argnames=("controller", "n_ticks", "record_every", "switched", "checkpoint_ticks"))
def _closed_loop(controller, ctrl_params, plant, reference, seed, noise_seeds, *, n_ticks, record_every, switched,
                 checkpoint_ticks):
    dtype = loop_dtype(ctrl_params, plant, reference)
    ctrl_params, plant, reference = as_dtype((ctrl_params, plant, reference), dtype)
    shape = _batch_shape(ctrl_params, plant)
    dt = jnp.ravel(ctrl_params.dt_s)[0]
    if isinstance(plant, PlantModel):
        models = plant._replace(params=jax.tree.map(lambda a: jnp.broadcast_to(a, shape), plant.params))
    else:
        models = _plant.discretize(jax.tree.map(lambda a: jnp.broadcast_to(a, shape), plant), dt)
    batched = ctrl_params._replace(theta_init=jnp.broadcast_to(ctrl_params.theta_init, shape))
    carry = _rollout._Carry(controller.init(batched), _plant.init(models, batch_seeds(seed, noise_seeds, shape)))
    step = functools.partial(_rollout._tick, controller, switched, ctrl_params, models, reference, dt)

    def tick(c):
        # the reference is evaluated in the tick (None), the noise of this tick only: the values
        # of the rollout's per-block passes, one tick at a time
        c, signals = step(c, (None, _plant.sensor_noise(c.plant.noise_seed, c.ctrl.tick)))
        return c, tuple(jnp.broadcast_to(s, shape) for s in signals)

    _, records = scan_ticks(tick, carry, n_ticks, record_every, checkpoint_ticks)
    t = jnp.arange(records[0].shape[0], dtype=dtype) * (record_every * dt)
    return ClosedLoopTrace(t, *records)
