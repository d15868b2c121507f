"""Batched closed-loop rollouts: ``lax.scan`` over 1 kHz ticks, batched over actuators.

The loop per tick, for every actuator at once (the laws are elementwise, so the
single-segment step runs a whole batch; buffers are time-first)::

    r(n) = reference.value(n dt);  y(n) = plant.measure(...)
    output, ctrl_state = controller.step(ctrl_params, ctrl_state, SegmentObs(r, y))
    plant_state = plant.step(plant_model, plant_state, output.duty, n)

The tick counter ``n`` is shared by all actuators, so ring-buffer writes are row
updates in place. Repeats and parameter grids are flattened into the batch. Recording is decimated: one sample every
``round(1 / (record_hz dt))`` ticks (40 Hz by default, as the paper logged), so a
trace takes ``N * T / decimation`` memory. Long runs are cut into equal chunks that reuse one
compiled program (for a progress bar); the padding of the last chunk is masked out.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from segment import RECORD_HZ_PAPER, ControllerParams, ControllerState, SegmentController, SegmentObs
from segment._validate import as_float_array, check_positive, leading_size

from . import _plant
from ._plant import PWM_MODES, PlantParams
from ._references import batch_reference, check_reference

#: Fields a trace records, each ``(N, R)``.
TRACE_FIELDS = ("reference", "x", "x_m", "u_c", "duty", "theta")


class Trace(NamedTuple):
    """The result of :func:`rollout` (NumPy arrays).

    Attributes:
        t: sample times [s], ``(R,)``.
        reference, x, x_m, u_c, duty, theta: recorded signals, ``(N, R)``: the
            reference (u_c [duty units] or x_d [rad]), measured angle [rad], model
            angle [rad], nominal input [duty units], duty [%], adaptive gain [-].
        rms_model_error: RMS of ``y - x_m`` over the recorded samples [rad], ``(N,)``
            (the paper's metric, from its 40 Hz log).
        rms_reference_error: RMS of ``y - r`` over the recorded samples [rad],
            ``(N,)`` (meaningful for angle references).
        theta_range: min and max recorded theta, ``(N, 2)``.
        duty_saturated: fraction of recorded samples with the duty at a clamp, ``(N,)``.
        final_x: true plant angle at the end [rad], ``(N,)``.
        n_ticks: ticks simulated; ``dt``: tick [s]; ``record_every``: decimation.
    """

    t: np.ndarray
    reference: np.ndarray
    x: np.ndarray
    x_m: np.ndarray
    u_c: np.ndarray
    duty: np.ndarray
    theta: np.ndarray
    rms_model_error: np.ndarray
    rms_reference_error: np.ndarray
    theta_range: np.ndarray
    duty_saturated: np.ndarray
    final_x: np.ndarray
    n_ticks: int
    dt: float
    record_every: int


class _Carry(NamedTuple):
    ctrl: ControllerState
    plant: _plant.PlantState


def _tick(controller: SegmentController, switched: bool, ctrl_params, model, carry: _Carry, inputs):
    """One tick for the whole batch; ``inputs`` = (r, noise), this tick's reference and
    unit sensor noise (precomputed per block, see :func:`_run_chunk`)."""
    r, noise = inputs
    tick = carry.ctrl.tick
    y = carry.plant.x + model.params.noise_std_rad * noise  # == plant.measure(model, state, tick)
    out, ctrl = controller.step(ctrl_params, carry.ctrl, SegmentObs(r, y))
    plant = _plant.step(model, carry.plant, out.duty, tick, switched)
    return _Carry(ctrl, plant), (r, y, out.x_m, out.u_c, out.duty, out.theta)


def noise_seeds(seed, n: int):
    """The per-actuator sensor-noise seeds (uint32, ``(n,)``) a rollout with ``seed`` uses."""
    return jax.random.bits(jax.random.key(seed), (n,), jnp.uint32)


@functools.partial(jax.jit, static_argnames=("controller",))
def _prepare(controller: SegmentController, ctrl_params, plant_params, seed):
    models = _plant.discretize(plant_params, ctrl_params.dt_s)
    n = ctrl_params.dt_s.shape[0]
    return models, _Carry(controller.init(ctrl_params), _plant.init(models, noise_seeds(seed, n)))


@functools.partial(jax.jit, static_argnames=("controller", "switched", "every", "blocks"), donate_argnums=(6,))
def _run_chunk(controller, switched, every, blocks, ctrl_params, models, carry, reference, dt):
    """``blocks`` blocks of ``every`` ticks; the first tick of each block is recorded.

    Per block, the reference and the sensor noise of all its ticks are computed in
    one vectorized pass and fed to the tick scan as rows. XLA on CPU does not share
    a value between several consumers inside a loop body, it recomputes it in each:
    a sine or a hash left inside the tick was evaluated up to six times per tick.
    For the same reason nothing is accumulated per tick; metrics come from the
    recorded samples, as the paper computed them from its 40 Hz log.
    """
    tick_fn = functools.partial(_tick, controller, switched, ctrl_params, models)
    offsets = jnp.arange(every, dtype=jnp.int32)

    def block(c: _Carry, _):
        ticks = c.ctrl.tick + offsets
        r = reference.value(ticks.astype(jnp.float32) * dt)
        noise = _plant.sensor_noise(c.plant.noise_seed, ticks[:, None])
        c, signals = tick_fn(c, (r[0], noise[0]))
        if every > 1:
            c, _ = jax.lax.scan(lambda c, x: (tick_fn(c, x)[0], None), c, (r[1:], noise[1:]))
        return c, signals

    return jax.lax.scan(block, carry, None, length=blocks)  # records: tuple of (blocks, N)


def _check_inputs(controller, ctrl_params, plant_params, reference, duration_s, record_hz, pwm):
    if not isinstance(controller, SegmentController):
        raise ValueError(f"controller must be a segment.SegmentController, got {type(controller).__name__}")
    if pwm not in PWM_MODES:
        raise ValueError(f"pwm must be one of {PWM_MODES}, got {pwm!r}")
    check_positive("duration_s", duration_s)
    check_positive("record_hz", record_hz)
    check_reference(reference)
    for name, tree in (("ctrl_params", ctrl_params), ("plant_params", plant_params)):
        for field, leaf in zip(tree._fields, tree):
            if hasattr(leaf, "_fields"):
                for sub, sleaf in zip(leaf._fields, leaf):
                    as_float_array(f"{name}.{field}.{sub}", np.asarray(sleaf))
            else:
                as_float_array(f"{name}.{field}", np.asarray(leaf))
    dts = check_positive("dt", np.asarray(ctrl_params.dt_s))
    if np.any(np.asarray(ctrl_params.gamma) < 0):
        raise ValueError("gamma must be >= 0")
    if dts.size and np.ptp(dts) > 0:
        raise ValueError("all actuators in one rollout must share the tick dt")
    return float(dts.reshape(-1)[0])


def _rms(error):
    return np.sqrt(np.mean(np.square(error, dtype=np.float64), axis=1))


def rollout(
    controller: SegmentController,
    ctrl_params: ControllerParams,
    plant_params: PlantParams,
    reference,
    duration_s: float,
    *,
    seed: int = 0,
    record_hz: float = RECORD_HZ_PAPER,
    full_rate: bool = False,
    pwm: str = "averaged",
    chunk_s: float | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> Trace:
    """Simulate N actuators in closed loop for ``duration_s`` seconds.

    Args:
        controller: ``segment.mrac()``, ``segment.inverse_dynamics()`` or
            ``segment.inverse_dynamics_mrac()``.
        ctrl_params: :class:`segment.ControllerParams` with leading axis ``(N,)``.
        plant_params: :class:`sims.PlantParams` with leading axis ``(N,)``.
        reference: a reference from :mod:`sims` (``sine``, ``steps``, ``knob``,
            ``samples``), batched ``(N, ...)`` or unbatched (shared by all).
        duration_s: simulated time [s].
        seed: sensor-noise seed (same seed, same run).
        record_hz: recording rate [Hz]; ignored with ``full_rate=True`` (every tick).
        pwm: ``"averaged"`` or ``"switched"`` (60 Hz ripple).
        chunk_s: split the run into chunks of about this length (for ``progress``).
        progress: called as ``progress(simulated_s, duration_s)`` after each chunk.

    Returns:
        A :class:`Trace`.

    Raises:
        ValueError: NaN/inf anywhere, ``dt <= 0``, ``gamma < 0``, mismatched batch
            sizes, an unknown reference type or PWM mode.
    """
    dt = _check_inputs(controller, ctrl_params, plant_params, reference, duration_s, record_hz, pwm)
    n = leading_size(ctrl_params)
    n_plant = leading_size(plant_params)
    if n_plant != n:
        raise ValueError(f"mismatched batch sizes: ctrl_params has {n} actuators, plant_params has {n_plant}")
    reference = batch_reference(reference, n)
    if tuple(reference.batch_shape) != (n,):
        raise ValueError(f"mismatched batch sizes: {n} actuators but the reference has batch "
                         f"{tuple(reference.batch_shape)}")

    n_ticks = int(round(duration_s / dt))
    every = 1 if full_rate else max(1, int(round(1.0 / (record_hz * dt))))
    total_blocks = -(-n_ticks // every)
    if chunk_s is None:
        blocks = total_blocks
    else:
        blocks = max(1, min(total_blocks, int(round(check_positive("chunk_s", chunk_s) / (every * dt)))))
    n_chunks = -(-total_blocks // blocks)

    models, carry = _prepare(controller, ctrl_params, plant_params, jnp.uint32(seed))
    pieces = []
    for chunk in range(n_chunks):
        carry, records = _run_chunk(controller, pwm == "switched", every, blocks,
                                    ctrl_params, models, carry, reference, jnp.float32(dt))
        pieces.append(records)
        if progress is not None:
            progress(min((chunk + 1) * blocks * every, n_ticks) * dt, n_ticks * dt)
    pieces, final_x = jax.device_get((pieces, carry.plant.x))
    fields = [np.concatenate([p[i] for p in pieces], axis=0)[:total_blocks].T for i in range(len(TRACE_FIELDS))]
    signals = dict(zip(TRACE_FIELDS, fields))
    cp = jax.device_get(ctrl_params)
    at_clamp = (signals["duty"] <= cp.duty_min[:, None]) | (signals["duty"] >= cp.duty_max[:, None])
    return Trace(
        np.arange(total_blocks) * every * dt,
        *fields,
        rms_model_error=_rms(signals["x"] - signals["x_m"]),
        rms_reference_error=_rms(signals["x"] - signals["reference"]),
        theta_range=np.stack([signals["theta"].min(axis=1), signals["theta"].max(axis=1)], axis=-1),
        duty_saturated=at_clamp.mean(axis=1),
        final_x=final_x,
        n_ticks=n_ticks,
        dt=dt,
        record_every=every,
    )
