"""The segment's second-order model, eq. 1-3 with the errata's ordering (a1 stiffness).

    x'' + a2 x' + a1 x = b u                      (eq. 1, errata section 1)

with x [rad], u the shifted valve input [duty units], a1 [1/s^2], a2 [1/s],
b [rad/(s^2 duty unit)]. Its two real poles are ``-1/tau1`` and ``-1/tau2``:

    a1 = 1 / (tau1 tau2),   a2 = 1/tau1 + 1/tau2,   b = a1 C0 / u     (eq. 3)

and its response to a step of size ``u`` from rest is

    x(t) = C0 + C1 exp(-t/tau1) + C2 exp(-t/tau2)                      (eq. 2)
    C0 = b u / a1,  C1 = -C0 tau1 / (tau1 - tau2),  C2 = C0 tau2 / (tau1 - tau2)

(the last two from eq. 3's ``C0 + C1 + C2 = 0`` and ``C1/tau1 + C2/tau2 = 0``, i.e.
starting at rest). The plant simulation (:mod:`sims`) and system identification
both use these functions, so there is one copy of the equations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def zoh_matrices(a1, a2, b, dt):
    """Exact zero-order-hold discretization of eq. 1 at tick ``dt`` [s]; any batch shape.

    ``expm([[A, B], [0, 0]] dt)`` with ``A = [[0, 1], [-a1, -a2]]``, ``B = [0, b]``
    gives Phi and Gamma of ``[x, v](n+1) = Phi [x, v](n) + Gamma u(n)`` in one matrix
    exponential, differentiable in a1, a2, b (and valid for complex poles too).

    Returns:
        ``(phi, gam)``: Phi flattened as (xx, xv, vx, vv), shape ``(4,) + batch``, and
        Gamma as (x, v), shape ``(2,) + batch`` (component axis first).
    """
    a1, a2, b = jnp.broadcast_arrays(a1, a2, b)
    dt = jnp.asarray(dt, a1.dtype)
    zero = jnp.zeros_like(a1)
    one = zero + 1.0
    aug = jnp.stack([
        jnp.stack([zero, one, zero], -1),
        jnp.stack([-a1, -a2, b], -1),
        jnp.stack([zero, zero, zero], -1),
    ], -2)
    m = jax.scipy.linalg.expm(aug * jnp.reshape(dt, jnp.shape(dt) + (1, 1)))
    phi = jnp.stack([m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]])
    gam = jnp.stack([m[..., 0, 2], m[..., 1, 2]])
    return phi, gam


def params_from_time_constants(tau1_s, tau2_s, c0_rad, u_step):
    """Eq. 3: ``(a1, a2, b)`` from the time constants [s] and the final value C0 [rad] of a step ``u``."""
    a1 = 1.0 / (tau1_s * tau2_s)
    a2 = 1.0 / tau1_s + 1.0 / tau2_s
    return a1, a2, a1 * c0_rad / u_step


def time_constants(a1, a2):
    """The inverse of eq. 3: ``(tau1, tau2)`` [s], slow first, of two real poles (NaN if complex)."""
    disc = jnp.sqrt(a2**2 - 4.0 * a1)
    return 2.0 / (a2 - disc), 2.0 / (a2 + disc)


def step_coefficients(tau1_s, tau2_s, c0_rad):
    """Eq. 2's ``(C1, C2)`` for a response that starts at rest, given C0 (eq. 3's constraints)."""
    span = tau1_s - tau2_s
    return -c0_rad * tau1_s / span, c0_rad * tau2_s / span


@jax.custom_jvp
def step_response(t_s, tau1_s, tau2_s, c0_rad):
    """Eq. 2 from rest: ``x(t) = C0 + C1 e^(-t/tau1) + C2 e^(-t/tau2)`` for ``t >= 0``, 0 before.

    Needs ``tau1 != tau2`` (two distinct real poles). The response and its slope are
    zero at ``t = 0``, so it is smooth in a dead time subtracted from ``t``. Written
    as ``x = C0 (1 - g)``, ``g = (tau1 e1 - tau2 e2) / (tau1 - tau2)``, ``e_i = e^(-t/tau_i)``;
    its derivatives (below, a custom JVP) reuse ``e1`` and ``e2``, which makes a
    forward-mode Jacobian several times cheaper than differentiating the expression.
    """
    return _step_parts(t_s, tau1_s, tau2_s, c0_rad)[0]


def _step_parts(t_s, tau1_s, tau2_s, c0_rad):
    # Reciprocals of the (per-segment) constants once, so the per-sample work is
    # multiplications: XLA keeps a division by a broadcast scalar as a division.
    rate1, rate2 = 1.0 / tau1_s, 1.0 / tau2_s
    inv_span = 1.0 / (tau1_s - tau2_s)
    tp = jnp.maximum(t_s, 0.0)
    e1 = jnp.exp(-tp * rate1)
    e2 = jnp.exp(-tp * rate2)
    g = (tau1_s * e1 - tau2_s * e2) * inv_span
    live = t_s > 0.0
    return jnp.where(live, c0_rad * (1.0 - g), 0.0), (tp, e1, e2, rate1, rate2, inv_span, g, live)


@step_response.defjvp
def _step_response_jvp(primals, tangents):
    t_s, tau1_s, tau2_s, c0_rad = primals
    dt, dtau1, dtau2, dc0 = tangents
    x, (tp, e1, e2, rate1, rate2, inv_span, g, live) = _step_parts(t_s, tau1_s, tau2_s, c0_rad)
    dg_dt = (e2 - e1) * inv_span
    dg_dtau1 = (e1 * (1.0 + tp * rate1) - g) * inv_span
    dg_dtau2 = (g - e2 * (1.0 + tp * rate2)) * inv_span
    dx = (1.0 - g) * dc0 - c0_rad * (dg_dt * dt + dg_dtau1 * dtau1 + dg_dtau2 * dtau2)
    return x, jnp.where(live, dx, 0.0)
