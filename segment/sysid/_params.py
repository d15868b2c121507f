"""The unconstrained parameterization shared by the models (and by NumPy reimplementations).

Positivity and ordering come from smooth maps of free parameters, never from
clipping, so Levenberg-Marquardt sees a smooth problem:

* time constants and gains: ``exp`` of a log;
* the pole ratio of the step model: ``tau2 / tau1 = MAX_POLE_RATIO sigmoid(z)`` (eq. 2
  needs ``tau1 != tau2``);
* the dead time: ``d = s softplus(z / s)`` with ``s = DELAY_SCALE``, which is ~``z``
  above a few ``s`` and keeps ``d > 0``.

Every map takes ``xp`` (``jax.numpy``, the default, or ``numpy``): the benchmark's
SciPy side evaluates the same maps in NumPy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

#: Largest pole ratio tau2 / tau1 the step model represents.
MAX_POLE_RATIO = 0.95
#: Dead-time softplus scale [s].
DELAY_SCALE = 0.004
#: Smallest dead time an initial point is mapped from [s] (the inverse softplus of 0 is -inf).
MIN_DELAY_START_S = 1e-4


def _sigmoid(z, xp):
    return jax.nn.sigmoid(z) if xp is jnp else 1.0 / (1.0 + np.exp(-z))


def fast_time_constant(tau1, z, xp=jnp):
    """``tau2 = tau1 MAX_POLE_RATIO sigmoid(z)`` [s] from tau1 [s] and the pole ratio's free parameter."""
    return tau1 * MAX_POLE_RATIO * _sigmoid(z, xp)


def pole_ratio_free(ratio):
    """The free parameter of a pole ratio ``0 < ratio < MAX_POLE_RATIO`` (NumPy)."""
    return np.log(ratio / (MAX_POLE_RATIO - ratio))


def pole_ratio_slope(z):
    """``d ratio / d z`` divided by the ratio: ``1 - sigmoid(z)`` (JAX)."""
    return 1.0 - jax.nn.sigmoid(z)


def delay_from_free(z, xp=jnp):
    """Dead time [s] from its free parameter: ``DELAY_SCALE softplus(z / DELAY_SCALE)``."""
    if xp is jnp:
        return DELAY_SCALE * jax.nn.softplus(z / DELAY_SCALE)
    return DELAY_SCALE * np.logaddexp(0.0, z / DELAY_SCALE)


def delay_slope(z):
    """``d delay / d z`` (JAX): ``sigmoid(z / DELAY_SCALE)``."""
    return jax.nn.sigmoid(z / DELAY_SCALE)


def delay_free(delay_s):
    """The free parameter of a dead time [s] (NumPy; at least :data:`MIN_DELAY_START_S`)."""
    d = np.maximum(np.asarray(delay_s, np.float64), MIN_DELAY_START_S)
    # softplus(y) = y to float64 precision beyond y = 40: no expm1 overflow for long delays.
    return np.where(d / DELAY_SCALE > 40.0, d, DELAY_SCALE * np.log(np.expm1(np.minimum(d / DELAY_SCALE, 40.0))))
