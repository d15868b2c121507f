"""The paper's control laws for one segment and one tick, as pure JAX functions.

Each function is the single source of truth for its equation; the composed
controller (:mod:`segment._controller`), the NumPy baseline and the docs state
the same formulas. All angles are radians, all times seconds, inputs are the
paper's shifted duty units (``u = duty - 50``). Every function works on scalars
for one segment; batch with ``jax.vmap``.

The same functions run on NumPy arrays: given no JAX array (nor tracer) they compute
with NumPy (:func:`array_namespace`). The segment node's 1 kHz loop uses that, because
one JAX dispatch per tick costs more than the tick's whole arithmetic in NumPy; the
equations stay in one place.

Conventions that differ from the printed paper (see ``README.md``, "Errata"):

* ``a1`` is stiffness and ``a2`` damping: ``x'' + a2 x' + a1 x = b u``.
* The MIT rule is ``theta += gamma (x_m - x) x_m dt`` (the printed eq. 5 has the
  sign reversed, which is positive feedback).
* ``gamma`` is in SI, 1/(rad^2 s); see :func:`segment.gamma_from_paper`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._units import DUTY_CENTER, DUTY_MAX, DUTY_MIN


class ReferenceModelParams(NamedTuple):
    """Reference model ``x_m'' = -a1m x_m - a2m x_m' + b_m u_c`` (eq. 6).

    Attributes (scalars for one segment, ``(N,)`` when batched):
        a1m: the model's stiffness a1m [1/s^2]; the paper uses 4000 (:data:`segment.A1M_PAPER`).
        a2m: the model's damping a2m [1/s]; the paper uses 460 (:data:`segment.A2M_PAPER`).
        bm: the model's input gain b_m [rad/(s^2 duty unit)]; 80 (sine), 100 (steps).
        hold_s: start hold [s]; the acceleration is held at zero while
            ``t < hold_s`` to match the plant's dead time (Sec. VI; 0.05 s).
        uc_limit: bound on u_c [duty units]; 30 (Sec. IV).
    """

    a1m: jnp.ndarray
    a2m: jnp.ndarray
    bm: jnp.ndarray
    hold_s: jnp.ndarray
    uc_limit: jnp.ndarray


class ReferenceModelState(NamedTuple):
    """Reference model state: angle ``x_m`` [rad] and rate ``v_m`` [rad/s]."""

    x_m: jnp.ndarray
    v_m: jnp.ndarray


class _NumpyOps:
    """The NumPy side of :func:`array_namespace`: ``np.clip`` costs about 5 us on a small
    array, ``minimum(maximum())`` a third of that, with the same result (NaN stays NaN)."""

    where = staticmethod(np.where)
    isfinite = staticmethod(np.isfinite)
    abs = staticmethod(np.abs)
    sign = staticmethod(np.sign)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)

    @staticmethod
    def clip(a, low, high):
        return np.minimum(np.maximum(a, low), high)


#: Types that are never JAX arrays: checked first, since ``isinstance(v, jax.Array)`` (an ABC)
#: is the costlier test, and the embedded loop asks about NumPy values a few dozen times a tick.
_NUMPY_TYPES = frozenset({np.ndarray, np.float32, np.float64, np.int64, np.int32, np.uint32, np.bool_, float, int,
                          bool})


def array_namespace(*values):
    """``jax.numpy`` if any value is a JAX array or tracer, else NumPy (``where``, ``isfinite``,
    ``clip``, ``abs``, ``sign``, ``maximum``, ``minimum``)."""
    for v in values:
        if type(v) not in _NUMPY_TYPES and isinstance(v, jax.Array):
            return jnp
    return _NumpyOps


def saturate_uc(u_c, uc_limit):
    """``clip(u_c, -uc_limit, uc_limit)``; a non-finite u_c becomes 0 (safe output)."""
    xp = array_namespace(u_c, uc_limit)
    u_c = xp.where(xp.isfinite(u_c), u_c, 0.0)
    return xp.clip(u_c, -uc_limit, uc_limit)


def reference_model_step(params: ReferenceModelParams, state: ReferenceModelState, u_c, t, dt):
    """One tick of the constant-acceleration reference model, eq. (6)-(8).

    ``a = -a1m x_m - a2m v_m + b_m sat(u_c)`` (eq. 6), held at 0 while ``t < hold_s``;
    ``x_m += v_m dt + a dt^2 / 2`` (eq. 7); ``v_m += a dt`` (eq. 8).

    Args:
        u_c: nominal input [duty units], saturated here to ``+/- uc_limit``.
        t: time of this tick [s]; ``dt``: tick [s].
    Returns:
        The next :class:`ReferenceModelState`.
    """
    u_c = saturate_uc(u_c, params.uc_limit)
    accel = (
        -params.a1m * state.x_m - params.a2m * state.v_m + params.bm * u_c
    )
    accel = array_namespace(accel, t).where(t < params.hold_s, 0.0, accel)
    x_next = state.x_m + state.v_m * dt + 0.5 * accel * dt * dt
    v_next = state.v_m + accel * dt
    return ReferenceModelState(x_next, v_next)


def mit_rule_update(theta, x_measured, x_m, gamma, dt, theta_min, theta_max):
    """MIT-rule adaptive gain, eq. (5) with the errata's sign.

    ``theta(n) = clip(theta(n-1) + gamma (x_m(n) - x(n)) x_m(n) dt, theta_min, theta_max)``

    Args:
        theta: previous adaptive gain [-].
        x_measured: measured plant angle x(n) [rad].
        x_m: reference model angle x_m(n) [rad].
        gamma: SI adaptation gain [1/(rad^2 s)] (``>= 0``).
        dt: tick [s].
        theta_min, theta_max: guard bounds [-]. Together with the non-finite guard
            they keep theta finite whatever the sensor reports.
    Returns:
        The new theta. A non-finite measurement leaves theta unchanged.
    """
    increment = gamma * (x_m - x_measured) * x_m * dt
    xp = array_namespace(increment, theta)
    with np.errstate(invalid="ignore", over="ignore"):  # NumPy: a NaN reading is handled right here
        increment = xp.where(xp.isfinite(increment), increment, 0.0)
    return xp.clip(theta + increment, theta_min, theta_max)


def mrac_duty(u_c, theta, duty_center=DUTY_CENTER, duty_min=DUTY_MIN, duty_max=DUTY_MAX):
    """Duty command, eq. (4): ``u = clip(u_c theta + 50, 20, 80)`` [%].

    A non-finite product falls back to ``duty_center`` (both valves at 50 %).
    """
    duty = u_c * theta + duty_center
    xp = array_namespace(duty)
    duty = xp.where(xp.isfinite(duty), duty, duty_center)
    return xp.clip(duty, duty_min, duty_max)


def inverse_dynamics_uc(params: ReferenceModelParams, x_desired, x_m, v_m, x_m_past, horizon_s):
    """Inverse-dynamic feedforward, eq. (9)-(10) with a horizon of k ticks.

    ``a_R = (x_d - 2 x_m(n) + x_m(n-k)) / (k dt)^2`` (eq. 9, the paper uses k = 10,
    so ``k dt = 0.01 s``), then ``u_c = (a_R + a1m x_m + a2m v_m) / b_m`` (eq. 10),
    saturated to ``+/- uc_limit``.

    Args:
        x_desired: desired angle x_d [rad].
        x_m, v_m: reference model state at tick n [rad, rad/s].
        x_m_past: x_m(n-k) [rad].
        horizon_s: ``k dt`` [s].
    Returns:
        u_c [duty units].
    """
    accel_required = (x_desired - 2.0 * x_m + x_m_past) * (1.0 / (horizon_s * horizon_s))
    # A true division, not a reciprocal product: XLA's fusion then computes u_c once per
    # tick and shares it, instead of recomputing the whole law in each of its consumers.
    u_c = (accel_required + params.a1m * x_m + params.a2m * v_m) / params.bm
    return saturate_uc(u_c, params.uc_limit)
