"""Outlier-robust fits: a Huber loss minimized with optax's L-BFGS, written to be ``vmap``-ed.

Curvature sensors glitch (a dropped bit, a loose connector): a few samples far off
the response pull a least-squares fit. The Huber loss is quadratic for residuals
within ``delta`` and linear beyond, so a glitch counts like a large but ordinary
residual instead of its square::

    rho(r) = r^2 / 2                    for |r| <= delta
             delta (|r| - delta / 2)    otherwise

``delta = HUBER_K * s`` with ``s`` a robust (median absolute deviation) residual
scale; ``HUBER_K = 1.345`` keeps 95 % of least squares' efficiency on Gaussian
noise (Huber 1981). The loss is not a sum of squares, so Levenberg-Marquardt does
not apply: :func:`minimize_huber` runs ``optax.lbfgs`` (zoom line search) from a
least-squares fit of the samples within ``TRIM_K`` robust standard deviations of the
first least-squares fit (glitches can pull that one into a degenerate optimum).

The covariance is Huber's asymptotic one for an M-estimator,
``(sum psi^2 / (n - P)) / mean(psi')^2 * (J^T J)^-1`` with ``psi`` the clipped
residual ``clip(r, -delta, delta)`` and ``psi'`` the indicator ``|r| <= delta``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from .._xla import fit_jit
from ._interface import FitModel, Variant
from ._solve import least_squares

#: Huber's tuning constant: 95 % asymptotic efficiency at Gaussian noise.
HUBER_K = 1.345
#: Samples beyond this many robust standard deviations are left out of the least-squares
#: fit the Huber refinement starts from.
TRIM_K = 3.0
#: Median absolute deviation to standard deviation, for Gaussian noise.
MAD_TO_STD = 1.4826
#: Smallest Huber threshold [rad] (a noise-free fit has a zero residual scale).
MIN_DELTA = 1e-12


def huber_loss(r, delta):
    """``sum rho(r)`` [rad^2] of residuals ``r`` (M,) for a threshold ``delta`` [rad]."""
    a = jnp.abs(r)
    return jnp.sum(jnp.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta)))


def robust_scale(r, mask):
    """``1.4826 median |r|`` over the samples with ``mask`` 1: a residual standard
    deviation that a few outliers do not inflate."""
    return MAD_TO_STD * jnp.nanmedian(jnp.where(mask > 0, jnp.abs(r), jnp.nan))


class HuberResult(NamedTuple):
    """Result of :func:`minimize_huber`: ``z``, the loss there, iterations, converged."""

    z: jnp.ndarray
    loss: jnp.ndarray
    iterations: jnp.ndarray
    converged: jnp.ndarray


def minimize_huber(residual: Callable, z0, delta, *, max_iter: int = 200, gtol: float = 1e-9,
                   xtol: float = 1e-10) -> HuberResult:
    """Minimize ``huber_loss(residual(z), delta)`` from ``z0`` (P,) with ``optax.lbfgs``.

    Converged when the gradient's largest component falls below ``gtol`` times the
    loss (plus a floor), or a step is shorter than ``xtol (xtol + ||z||)``.
    """
    z0 = jnp.asarray(z0)

    def loss(z):
        return huber_loss(residual(z), delta)

    solver = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    class _Carry(NamedTuple):
        z: jnp.ndarray
        state: optax.OptState
        it: jnp.ndarray
        done: jnp.ndarray

    def body(c: _Carry):
        value, grad = value_and_grad(c.z, state=c.state)
        updates, state = solver.update(grad, c.state, c.z, value=value, grad=grad, value_fn=loss)
        z = optax.apply_updates(c.z, updates)
        small_g = jnp.max(jnp.abs(grad)) <= gtol * (value + jnp.finfo(z.dtype).tiny)
        small_x = jnp.linalg.norm(updates) <= xtol * (xtol + jnp.linalg.norm(c.z))
        return _Carry(z, state, c.it + 1, small_g | small_x)

    c = lax.while_loop(lambda c: (c.it < max_iter) & ~c.done, body,
                       _Carry(z0, solver.init(z0), jnp.asarray(0), jnp.asarray(False)))
    return HuberResult(c.z, loss(c.z), c.it, c.done)


def huber_variance_factor(r, mask, delta, n_params: int):
    """Huber's ``(sum psi^2 / (n - P)) / mean(psi')^2``: the residual variance that
    scales ``(J^T J)^-1`` into the M-estimator's covariance (``n`` samples with mask 1)."""
    n = jnp.sum(mask)
    psi = jnp.clip(r, -delta, delta) * mask
    inliers = jnp.sum((jnp.abs(r) <= delta) * mask) / jnp.maximum(n, 1.0)
    return jnp.sum(psi * psi) / jnp.maximum(n - n_params, 1.0) / jnp.maximum(inliers, 1e-3) ** 2



# ------------------------------------------------------------------ the robust fit of a batch

@fit_jit(static_argnames=("model", "variant"))
def _refine(z, data, model: FitModel, variant: Variant):
    """From ``z`` (a least-squares fit), minimize the Huber loss with ``delta = HUBER_K``
    times the robust scale of the residuals at ``z``."""

    def one(z, data):
        residual = functools.partial(model.residual, data=data, variant=variant)
        delta = jnp.maximum(HUBER_K * robust_scale(residual(z), data.mask.ravel()), MIN_DELTA)
        res = minimize_huber(residual, z, delta)
        return res.z, res.iterations, res.converged, delta

    return jax.vmap(one)(z, data)


@fit_jit(static_argnames=("model", "variant"))
def _inliers(z, data, model: FitModel, variant: Variant):
    """The mask without the samples beyond ``TRIM_K`` robust standard deviations of the residual."""

    def one(z, data):
        mask = data.mask.ravel()
        r = model.residual(z, data, variant)
        return mask * (jnp.abs(r) <= TRIM_K * robust_scale(r, mask))

    return jax.vmap(one)(z, data)


def huber_fit(z_ls, z0, data, model: FitModel, variant: Variant, max_iter: int):
    """The robust fit of a batch: ``(z, iterations, converged, delta)``.

    Glitches can pull least squares into a degenerate optimum (a vanishing pole, or a
    wrong onset), so the Huber loss is minimized from a least-squares fit, from ``z0``,
    of only the samples within ``TRIM_K`` robust standard deviations of the first
    least-squares fit ``z_ls``; the Huber loss itself counts every sample.
    """
    keep = np.asarray(_inliers(jnp.asarray(z_ls, jnp.float64), data, model, variant))
    trimmed = data._replace(mask=keep.reshape(data.mask.shape))
    trimmed_fit = least_squares(z0, trimmed, model, variant, max_iter)
    z, huber_iters, converged, delta = jax.device_get(_refine(jnp.asarray(trimmed_fit.z, jnp.float64), data, model,
                                                              variant))
    return z, trimmed_fit.iterations + huber_iters, converged, delta
