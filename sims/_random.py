"""Random draws whose compiled programs do not depend on how many values are drawn.

``jax.random`` compiles one small program per shape: every population size, knob length
and batch used to compile its own (about 200 compiles, 51 s of CPU, in the test suite).
With partitionable Threefry (JAX's default, ``jax_threefry_partitionable``) the value at a
flat position depends only on the key and that position, so a longer draw starts with the
shorter one: :func:`draw` draws a rounded-up flat length and keeps the leading values. The
results are the values ``sampler(key, shape)`` gives, bit for bit
(``tests/test_sims.py``).
"""

from __future__ import annotations

import math

import jax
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
