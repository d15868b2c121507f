"""Reference signals, evaluated inside the scan so memory does not grow with time.

Each signal is a NamedTuple pytree with a ``value(t)`` method: shared time ``t`` [s],
a scalar or a vector of shape ``(B,)``, -> the reference of every actuator in the
batch, shape ``batch`` or ``(B,) + batch``. Tables are stored time-first,
``(K,) + batch``, and sample spacings are shared scalars, so a lookup reads whole
rows (no per-actuator gather). The unit is the controller's: u_c [duty units] for
MRAC alone, x_d [rad] for the inverse-dynamics controllers. Amplitudes,
frequencies and levels are traced: changing them does not recompile.

``per_tick`` (a class attribute) tells :func:`sims.rollout` where to evaluate a
signal: ``True`` for table lookups, read inside the 1 kHz tick at a shared scalar
index (contiguous rows); ``False`` for the sine, evaluated once per recording block
for all of its ticks (one vectorized pass instead of a transcendental per tick).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from segment.internal import as_float_array, check_nonnegative, check_positive, check_seed

from ._random import draw


class Sine(NamedTuple):
    """``offset + amplitude sin(2 pi freq_hz t + phase_rad)``; every field ``batch``-shaped."""

    amplitude: jnp.ndarray
    freq_hz: jnp.ndarray
    phase_rad: jnp.ndarray
    offset: jnp.ndarray

    per_tick = False

    def value(self, t):
        t = _expand(t, self.batch_shape)
        return self.offset + self.amplitude * jnp.sin(2.0 * jnp.pi * self.freq_hz * t + self.phase_rad)

    @property
    def batch_shape(self):
        return jnp.shape(self.amplitude)


class Steps(NamedTuple):
    """Piecewise constant: ``levels[i]`` from ``times_s[i]`` on, 0 before ``times_s[0]``.

    ``times_s`` and ``levels``: ``(K,) + batch``, times ascending along axis 0.
    """

    times_s: jnp.ndarray
    levels: jnp.ndarray

    per_tick = True

    def value(self, t):
        previous = jnp.concatenate([jnp.zeros_like(self.levels[:1]), self.levels[:-1]], axis=0)
        t = _expand(t, self.times_s.shape)
        return jnp.sum(jnp.where(t >= self.times_s, self.levels - previous, 0.0), axis=-1 - len(self.batch_shape))

    @property
    def batch_shape(self):
        return jnp.shape(self.levels)[1:]


class Knob(NamedTuple):
    """A person turning a knob: a Catmull-Rom spline through knots ``knot_dt_s`` apart
    (a shared scalar), clipped to ``+/- limit``. The signal holds the last knot after
    the end.

    ``knots``: ``(K + 3,) + batch``, the K knots with the spline's phantom end points
    (the first knot once more in front, the last twice more behind), so that the four
    control points of every interval are four consecutive rows (one slice, no clamps).
    """

    knots: jnp.ndarray
    knot_dt_s: jnp.ndarray
    limit: jnp.ndarray

    per_tick = True

    def value(self, t):
        count = self.knots.shape[0] - 3
        pos = jnp.asarray(t) / self.knot_dt_s
        i = jnp.floor(pos).astype(jnp.int32)
        past_end = i >= count - 1  # at or after the last knot: hold it
        # the last real interval at s = 1 is exactly the last knot
        s = _expand(jnp.where(past_end, 1.0, pos - i), self.batch_shape)
        i = jnp.clip(i, 0, count - 2)
        p0, p1, p2, p3 = (_rows(self.knots, i + j) for j in range(4))
        s2 = s * s
        s3 = s2 * s
        y = 0.5 * (2.0 * p1 + (p2 - p0) * s + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * s2
                   + (3.0 * p1 - p0 - 3.0 * p2 + p3) * s3)
        return jnp.clip(y, -self.limit, self.limit)

    @property
    def batch_shape(self):
        return jnp.shape(self.knots)[1:]


class Samples(NamedTuple):
    """Any recorded array, held between samples: ``values[floor(t / dt_s)]``.

    ``values``: ``(T,) + batch``; ``dt_s`` a shared scalar. The last sample is held."""

    values: jnp.ndarray
    dt_s: jnp.ndarray

    per_tick = True

    def value(self, t):
        i = jnp.floor(jnp.asarray(t) / self.dt_s + 1e-4).astype(jnp.int32)
        return _rows(self.values, jnp.clip(i, 0, self.values.shape[0] - 1))

    @property
    def batch_shape(self):
        return jnp.shape(self.values)[1:]


REFERENCE_TYPES = (Sine, Steps, Knob, Samples)


def _expand(t, shape):
    """Time ``()`` or ``(B,)`` -> broadcastable against ``shape`` (adds trailing axes)."""
    t = jnp.asarray(t)
    return jnp.reshape(t, jnp.shape(t) + (1,) * len(shape))


def _rows(table, index):
    """Rows of a time-first table at a scalar or ``(B,)`` index: whole-row reads."""
    if jnp.ndim(index) == 0:
        return lax.dynamic_index_in_dim(table, index, 0, keepdims=False)
    return jnp.asarray(table).at[index].get(mode="promise_in_bounds")  # callers clip the index


def sine(amplitude, freq_hz, phase_rad=0.0, offset=0.0) -> Sine:
    """A validated :class:`Sine`; arguments broadcast to one batch shape."""
    check_positive("freq_hz", freq_hz)
    arrays = np.broadcast_arrays(*(as_float_array(n, a) for n, a in
                                   (("amplitude", amplitude), ("freq_hz", freq_hz),
                                    ("phase_rad", phase_rad), ("offset", offset))))
    return Sine(*(jnp.asarray(a, jnp.float32) for a in arrays))


def steps(times_s, levels) -> Steps:
    """A validated :class:`Steps`: ``times_s`` and ``levels`` of shape ``(K,) + batch``."""
    times = check_nonnegative("times_s", times_s)
    levels = as_float_array("levels", levels)
    if times.ndim == 0 or levels.ndim == 0 or times.shape[0] != levels.shape[0]:
        raise ValueError(f"times_s and levels need the same leading length K, got {times.shape} and {levels.shape}")
    if np.any(np.diff(times, axis=0) < 0):
        raise ValueError("step times_s must be ascending")
    # Times (K,) with levels (K, N): the batch axes trail, so align them explicitly.
    times = times.reshape(times.shape + (1,) * max(0, levels.ndim - times.ndim))
    levels = levels.reshape(levels.shape + (1,) * max(0, times.ndim - levels.ndim))
    times, levels = np.broadcast_arrays(times, levels)
    return Steps(jnp.asarray(times, jnp.float32), jnp.asarray(levels, jnp.float32))


def step(level, at_s=0.0) -> Steps:
    """A single step to ``level`` at ``at_s``; ``level`` may be an array (one step each)."""
    level = as_float_array("level", level)
    at = np.broadcast_to(check_nonnegative("at_s", at_s), level.shape)
    return steps(at[None], level[None])


def knob(seed: int, duration_s: float, limit, knot_dt_s: float = 0.4, n: int | None = None) -> Knob:
    """A smooth random "knob" signal within ``+/- limit`` for ``duration_s``.

    The knots follow a reflected random walk (steps of 0.35 * limit per knot, and a
    one-in-four chance of holding still, as a hand on a knob does), drawn from
    ``seed``. With ``n`` it returns ``n`` independent signals (batch ``(n,)``).
    """
    limit_arr = check_positive("limit", limit)
    check_positive("duration_s", duration_s)
    check_positive("knot_dt_s", knot_dt_s)
    count = int(np.ceil(duration_s / knot_dt_s)) + 3
    batch = () if n is None else (int(n),)
    shape = (count,) + batch
    k_step, k_hold = jax.random.split(jax.random.key(check_seed(seed)), 2)
    increments = 0.35 * draw(jax.random.normal, k_step, shape)
    hold = draw(jax.random.uniform, k_hold, shape) < 0.25
    increments = np.where(hold, 0.0, increments)
    walk = np.cumsum(increments, axis=0)
    # Reflect into [-1, 1] (a triangle wave of period 4) so the walk never sticks at a bound.
    unit = np.abs(np.mod(walk + 1.0, 4.0) - 2.0) - 1.0
    limit_b = np.broadcast_to(limit_arr, batch)
    knots = 0.9 * unit * limit_b
    knots[:2] = 0.0  # start at rest
    knots = np.concatenate([knots[:1], knots, knots[-1:], knots[-1:]], axis=0)  # phantom end points
    # float32 on the host and device_put: jnp.asarray compiles a small program per shape
    return Knob(jax.device_put(knots.astype(np.float32)), jnp.float32(knot_dt_s),
                jax.device_put(np.asarray(limit_b, np.float32)))


def samples(values, dt_s: float) -> Samples:
    """A validated :class:`Samples` from an array ``(T,)`` or ``(T, N)``; NaN rejected."""
    values = as_float_array("reference values", values)
    if values.ndim == 0 or values.shape[0] == 0:
        raise ValueError("reference values must be a non-empty array of shape (T,) or (T, N)")
    dt = check_positive("dt_s", dt_s)
    return Samples(jnp.asarray(values, jnp.float32), jnp.float32(float(dt)))


def batch_reference(reference, n: int):
    """Broadcast an unbatched reference to batch ``(n,)``; a batched one is returned as is.
    On the host (NumPy views), as a rollout prepares its inputs."""
    if reference.batch_shape:
        return reference
    arrays = reference._replace(**{f: np.asarray(a) for f, a in zip(reference._fields, reference)})
    if isinstance(reference, Sine):
        return Sine(*(np.broadcast_to(a, (n,)) for a in arrays))
    if isinstance(reference, Steps):
        return Steps(*(np.broadcast_to(a[:, None], a.shape + (n,)) for a in arrays))
    if isinstance(reference, Knob):
        return arrays._replace(knots=np.broadcast_to(arrays.knots[:, None], arrays.knots.shape + (n,)),
                               limit=np.broadcast_to(arrays.limit, (n,)))
    return arrays._replace(values=np.broadcast_to(arrays.values[:, None], arrays.values.shape + (n,)))


def check_reference(reference) -> None:
    """Reject a reference of unknown type or with NaN/inf values (``ValueError``)."""
    if not isinstance(reference, REFERENCE_TYPES):
        raise ValueError(f"unknown reference type {type(reference).__name__}; use one of "
                         f"{[t.__name__ for t in REFERENCE_TYPES]}")
    for field, leaf in zip(reference._fields, reference):
        as_float_array(f"reference {field}", np.asarray(leaf))
