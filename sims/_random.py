"""Random draws whose compiled programs do not depend on how many values are drawn.

``jax.random`` compiles one small program per shape: every population size, knob length
and batch would compile its own (in the test suite, hundreds of them).
With partitionable Threefry (JAX's default, ``jax_threefry_partitionable``) the value at a
flat position depends only on the key and that position, so a longer draw starts with the
shorter one: :func:`draw` draws a rounded-up flat length and keeps the leading values. The
results are the values ``sampler(key, shape)`` gives, bit for bit
(``tests/test_sims.py``). :func:`split_draws` draws from several subkeys of one key in one
program: a process that draws a population pays for one program, not seven.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from segment.internal import round_up_size

#: Flat lengths are rounded up to a power of two from this size ...
_SMALLEST = 256
#: ... and, beyond this one, to a multiple of it (at most this many values drawn in vain).
_STEP = 1 << 16


def flat_capacity(size: int) -> int:
    """The flat length drawn for ``size`` values: a power of two (at least 256) up to 65536,
    a multiple of 65536 beyond."""
    return round_up_size(size, _STEP, _SMALLEST)


def draw(sampler, key, shape, **kwargs) -> np.ndarray:
    """``sampler(key, shape, **kwargs)`` (``jax.random.normal``, ``uniform``, ``bits``) as a
    NumPy array, compiled for a rounded-up flat length (:func:`flat_capacity`)."""
    if not jax.config.jax_threefry_partitionable:
        return np.asarray(sampler(key, tuple(shape), **kwargs))  # prefixes differ: draw the shape itself
    size = math.prod(shape)
    flat = np.asarray(sampler(key, (flat_capacity(size),), **kwargs))
    return flat[:size].reshape(shape)


def split_draws(key, size: int, kinds) -> list[np.ndarray]:
    """``jax.random.split(key, len(kinds))`` and, from subkey ``i``, ``size`` values of
    ``kinds[i]``: ``"normal"`` (``jax.random.normal``) or ``(low, high)`` (``jax.random.uniform``
    between them), as NumPy arrays. The values :func:`draw` gives from the same subkeys, from
    one compiled program per list of kinds and flat length (:func:`flat_capacity`), the bounds
    traced."""
    names = tuple("normal" if kind == "normal" else "uniform" for kind in kinds)
    # float64 on the host: the default float inside (float32, or float64 under jax_enable_x64),
    # as a Python float bound of jax.random.uniform becomes
    bounds = np.array([(0.0, 1.0) if kind == "normal" else kind for kind in kinds], np.float64)
    capacity = flat_capacity(size) if jax.config.jax_threefry_partitionable else size
    return [row[:size] for row in np.asarray(_split_draws(key, bounds, names, capacity))]


@functools.partial(jax.jit, static_argnames=("names", "capacity"))
def _split_draws(key, bounds, names, capacity):
    keys = jax.random.split(key, len(names))
    samplers = {"normal": lambda k, b: jax.random.normal(k, (capacity,)),
                "uniform": lambda k, b: jax.random.uniform(k, (capacity,), minval=b[0], maxval=b[1])}
    rows = {}
    for name, sampler in samplers.items():  # each kind mapped over its subkeys: its code once in the program
        rows_of_kind = np.array([i for i, n in enumerate(names) if n == name], int)
        if rows_of_kind.size:
            rows.update(zip(rows_of_kind.tolist(), jax.vmap(sampler)(keys[rows_of_kind], bounds[rows_of_kind])))
    return jnp.stack([rows[i] for i in range(len(names))])
