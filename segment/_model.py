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


#: Below this ``|d dt^2|`` (``d = a2^2/4 - a1``, the discriminant over 4) the closed form uses
#: the even series of cosh and sinh/x (five terms: error below 1e-16 relative).
_SERIES_BELOW = 1e-2


def zoh_matrices_closed_form(a1, a2, b, dt, xp=jnp):
    """:func:`zoh_matrices` in closed form (no matrix exponential): the same Phi and Gamma.

    With ``s = -a2/2`` and ``d = s^2 - a1`` (real poles ``s +- sqrt(d)`` for ``d > 0``,
    complex for ``d < 0``), Putzer's formula for eq. 1's companion matrix gives

        Phi = e^{s dt} [C I + S (A - s I)],   C = cosh(sqrt(d) dt),   S = sinh(sqrt(d) dt) / sqrt(d)
        Gamma = A^{-1} (Phi - I) B = [b (1 - Phi_xx) / a1,  b Phi_xv]

    (cos and sin for ``d < 0``; their even series near ``d = 0``, the repeated pole; on
    real poles the exponentials ``e^{(s +- sqrt(d)) dt}`` are formed directly, so a very
    fast pole underflows to 0 instead of making ``inf * 0``). ``1 - Phi_xx`` is about
    ``a1 dt^2 / 2``: computed in float64, as system identification does, it keeps about
    13 digits at the identified plant's 1 kHz (``tests/test_segment.py`` checks it
    against the matrix exponential). It compiles in less time than the
    exponential (Pade approximants, scaling and squaring, their derivatives;
    ``docs/benchmarks.md`` has the figures), which is why the output-error fit uses it;
    the rollouts discretize their plants with it on the host (``xp=numpy``, float64, then
    float32: :func:`sims.discretize_on_host`), where no program is compiled at all.

    ``xp`` is the array namespace: ``jax.numpy`` (traced, differentiable) or ``numpy``.

    Returns:
        ``(phi, gam)`` as :func:`zoh_matrices`: ``(4,) + batch`` and ``(2,) + batch``.
    """
    a1, a2, b, dt = xp.broadcast_arrays(a1, a2, b, xp.asarray(dt, xp.result_type(a1, float)))
    s = -0.5 * a2
    y = (s * s - a1) * dt * dt  # d dt^2
    series = xp.abs(y) < _SERIES_BELOW
    real, cplx = y >= _SERIES_BELOW, y <= -_SERIES_BELOW
    # Every branch is evaluated: each gets an argument where it is well defined (finite derivatives too).
    ys = xp.where(series, y, 0.0)
    even = 1.0 + ys * (1 / 2 + ys * (1 / 24 + ys * (1 / 720 + ys / 40320)))  # cosh(sqrt y)
    odd = 1.0 + ys * (1 / 6 + ys * (1 / 120 + ys * (1 / 5040 + ys / 362880)))  # sinh(sqrt y) / sqrt y
    root_real = xp.sqrt(xp.where(real, y, 1.0))
    root_cplx = xp.sqrt(xp.where(cplx, -y, 1.0))
    sdt = s * dt
    fast, slow = xp.exp(xp.where(real, sdt - root_real, 0.0)), xp.exp(xp.where(real, sdt + root_real, 0.0))
    es = xp.exp(sdt)
    es_c = xp.where(real, 0.5 * (slow + fast), xp.where(cplx, es * xp.cos(root_cplx), es * even))
    es_s = dt * xp.where(real, 0.5 * (slow - fast) / root_real,
                         xp.where(cplx, es * xp.sin(root_cplx) / root_cplx, es * odd))
    phi_xx, phi_xv = es_c - s * es_s, es_s
    phi = xp.stack([phi_xx, phi_xv, -a1 * es_s, es_c + s * es_s])
    gam = xp.stack([b * (1.0 - phi_xx) / a1, b * phi_xv])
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
