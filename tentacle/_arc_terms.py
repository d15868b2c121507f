"""A PCC segment's own nonlinear terms, smooth through a straight segment, for the loop.

The arc's tip offset ratios ``v = (1 - cos q) / q`` and ``s = sin q / q`` and their first
and second derivatives (:func:`arc_terms`), and ``sin q``, ``cos q`` from polynomials
(:func:`sin_cos`), in JAX or NumPy. :mod:`tentacle._dynamics` builds its frames from them.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

#: Below this |q| [rad] the arc's ratios and their derivatives come from their series.
SERIES_BELOW_RAD = 0.5

_SERIES_TERMS = 6


def arc_terms(q):
    """The arc's tip offset ratios and their derivatives, smooth through ``q = 0``.

    ``p(q) = L (v(q), 0, s(q))`` in the segment's base frame, with ``v = (1 - cos q) / q``
    and ``s = sin q / q``. Returns ``(v, s, v', s', v'', s'')``. Below
    :data:`SERIES_BELOW_RAD` they come from their Taylor series (exact to float32 rounding
    there, with no 0/0); above, from closed forms.
    """
    return _arc_terms(q, jnp.sin(q), jnp.cos(q))


def _arc_terms(q, s, c, xp=jnp):
    """:func:`arc_terms` from ``sin q`` and ``cos q`` (computed once per segment and tick)."""
    small = xp.abs(q) < SERIES_BELOW_RAD
    safe = xp.where(small, 1.0, q)  # keeps the unused branch finite, values and gradients
    inv = 1.0 / safe
    inv2 = inv * inv
    inv3 = inv2 * inv
    closed = ((1.0 - c) * inv, s * inv,
              (safe * s - 1.0 + c) * inv2, (safe * c - s) * inv2,
              (safe * safe * c - 2.0 * safe * s + 2.0 - 2.0 * c) * inv3,
              (-safe * safe * s - 2.0 * safe * c + 2.0 * s) * inv3)
    q2 = q * q
    # v = sum_n (-1)^n q^(2n+1) / (2n+2)!,  s = sum_n (-1)^n q^(2n) / (2n+1)!  (n = 0..5)
    v_c = [(-1.0) ** n / _factorial(2 * n + 2) for n in range(_SERIES_TERMS)]
    s_c = [(-1.0) ** n / _factorial(2 * n + 1) for n in range(_SERIES_TERMS)]
    series = (
        q * _poly(v_c, q2),
        _poly(s_c, q2),
        _poly([c_ * (2 * n + 1) for n, c_ in enumerate(v_c)], q2),
        q * _poly([c_ * 2 * n for n, c_ in enumerate(s_c)][1:], q2),
        q * _poly([c_ * (2 * n + 1) * 2 * n for n, c_ in enumerate(v_c)][1:], q2),
        _poly([c_ * 2 * n * (2 * n - 1) for n, c_ in enumerate(s_c)][1:], q2),
    )
    return tuple(xp.where(small, a, b) for a, b in zip(series, closed))


def _factorial(n: int) -> float:
    out = 1.0
    for k in range(2, n + 1):
        out *= k
    return out


def _poly(coefficients, x):
    """``sum_k coefficients[k] x^k`` by Horner's rule."""
    out = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        out = out * x + c
    return out


#: ``2 pi`` split for the range reduction of :func:`sin_cos` (Cody-Waite): the high part has
#: few bits, so ``k * high`` is exact for the multiples ``k`` a bending angle reaches.
_TWO_PI_HIGH = np.float32(6.28125)
_TWO_PI_LOW = np.float32(2.0 * np.pi - 6.28125)
#: Taylor coefficients of ``sin(x) / x`` and ``cos(x)`` in ``x^2`` (degree 13 and 14 in ``x``).
_SIN_TAYLOR = [(-1.0) ** n / _factorial(2 * n + 1) for n in range(7)]
_COS_TAYLOR = [(-1.0) ** n / _factorial(2 * n) for n in range(8)]


def sin_cos(q, xp=jnp):
    """``(sin q, cos q)``; under JAX from polynomials, for the loop's speed.

    XLA's CPU sine and cosine reduce any float32 argument exactly (a slow path for huge
    ones) and cost more than the rest of the gravity moment (measured: ``docs/benchmarks.md``).
    Bending angles are a few radians: ``q`` is reduced by ``2 pi`` (Cody-Waite, two
    parts), halved into [-pi/2, pi/2], where Taylor polynomials of degree 13 and 14 are
    within 1e-9, and doubled back (``sin q = 2 s c``, ``cos q = 2 c^2 - 1``): within 3e-7 of
    the exact values for ``|q| <= 20 rad`` (``tests/test_dynamics.py``). NumPy's own, or
    XLA's in float64 (where the polynomials would be the less exact).
    """
    if xp is not jnp or jnp.result_type(q) == jnp.float64:
        return xp.sin(q), xp.cos(q)
    turns = jnp.round(q * np.float32(1.0 / (2.0 * np.pi)))
    half = 0.5 * ((q - turns * _TWO_PI_HIGH) - turns * _TWO_PI_LOW)
    half2 = half * half
    s = half * _poly(_SIN_TAYLOR, half2)
    c = _poly(_COS_TAYLOR, half2)
    return 2.0 * s * c, 2.0 * c * c - 1.0
