"""Levenberg-Marquardt least squares for one small problem, written to be ``vmap``-ed.

Minimizes ``0.5 ||r(z)||^2`` over an unconstrained parameter vector ``z`` (P,) for a
residual ``r(z)`` (M,). Each iteration linearizes once (forward mode: P tangents,
cheap for the handful of parameters a segment has; or a model's closed-form normal
equations, ``normal_equations=``), solves the damped normal
equations with Marquardt's diagonal scaling and accepts the step if the cost falls. The
damping follows Nielsen (1999): an accepted step divides it by up to 3, by how well the
linearization predicted the fall (``max(1/3, 1 - (2 rho - 1)^3)`` with ``rho`` the gain
ratio), a rejected one multiplies it by 4. It reaches the same optima in fewer iterations
than a fixed division (measured: ``docs/benchmarks.md``).
Under ``vmap`` every problem keeps its own damping and stops on its own criterion;
the batch loop runs until the slowest is done, the others frozen in place.

:func:`gauss_newton_covariance` gives the parameter covariance at the optimum from
the Fisher information ``J^T J / s^2`` (``s^2`` the residual variance).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax


class LMResult(NamedTuple):
    """Result of :func:`levenberg_marquardt` (batched like its input).

    Attributes:
        z: the parameters at the optimum, ``(P,)``.
        cost: ``0.5 ||r||^2`` there.
        damping: the final damping (pass it back as ``damping0`` to continue).
        iterations: iterations taken.
        converged: whether a convergence criterion was met.
        jtj: ``J^T J`` at ``z``, ``(P, P)`` (the Fisher information's, for the covariance).
    """

    z: jnp.ndarray
    cost: jnp.ndarray
    damping: jnp.ndarray
    iterations: jnp.ndarray
    converged: jnp.ndarray
    jtj: jnp.ndarray


def linearize_residual(residual: Callable, z):
    """``(r, J)`` at ``z``: the residual (M,) and its forward-mode Jacobian (M, P)."""
    r, jvp = jax.linearize(residual, z)
    jac = jax.vmap(jvp, out_axes=1)(jnp.eye(z.shape[0], dtype=z.dtype))
    return r, jac


def residual_normal_equations(residual: Callable, z):
    """``(J^T J, J^T r, cost)`` at ``z``, as sums of elementwise products (measured
    faster on CPU than a batched ``J.T @ J`` dot for these tall, narrow Jacobians)."""
    r, jac = linearize_residual(residual, z)
    jtj = jnp.sum(jac[:, :, None] * jac[:, None, :], axis=0)
    return jtj, jnp.sum(jac * r[:, None], axis=0), 0.5 * jnp.sum(r * r)


def levenberg_marquardt(residual: Callable | None, z0, *, max_iter: int = 100, ftol: float = 1e-8,
                        xtol: float = 1e-8, gtol: float = 1e-8, damping0=1e-3,
                        normal_equations: Callable | None = None) -> LMResult:
    """Minimize ``0.5 ||residual(z)||^2`` from ``z0`` (P,).

    ``normal_equations(z) -> (J^T J, J^T r, cost)``, if given, replaces the
    forward-mode linearization of ``residual`` (a model with a closed form for them).

    Converged (SciPy's ``least_squares`` criteria) when an accepted step lowers the
    cost by less than ``ftol`` relative, or a step (taken or, as the damping grows,
    refused) is shorter than ``xtol (xtol + ||z||)``, or when the scaled gradient ``|J^T r|_inf / cost``
    falls below ``gtol``. Gives up after ``max_iter`` iterations or once the
    damping exceeds 1e12 (no descent direction left), with ``converged`` false.
    """
    z0 = jnp.asarray(z0)
    if normal_equations is None:
        if residual is None:
            raise ValueError("give a residual or its normal equations")
        normal_equations = functools.partial(residual_normal_equations, residual)

    class _State(NamedTuple):
        z: jnp.ndarray
        jtj: jnp.ndarray
        grad: jnp.ndarray
        cost: jnp.ndarray
        damping: jnp.ndarray
        it: jnp.ndarray
        converged: jnp.ndarray
        stuck: jnp.ndarray

    def cond(s: _State):
        return (s.it < max_iter) & ~s.converged & ~s.stuck

    def body(s: _State):
        scale = jnp.diag(s.jtj) + 1e-12 * jnp.max(jnp.diag(s.jtj)) + 1e-30
        step = -jnp.linalg.solve(s.jtj + s.damping * jnp.diag(scale), s.grad)
        z_new = s.z + step
        jtj_new, grad_new, cost_new = normal_equations(z_new)
        accept = jnp.isfinite(cost_new) & (cost_new <= s.cost)
        # Nielsen's update: shrink the damping by how well the quadratic model predicted the
        # cost's fall (gain ratio rho), by at most 3x; grow it 4x on a rejected step.
        predicted = 0.5 * jnp.dot(step, s.damping * scale * step - s.grad)
        rho = jnp.clip((s.cost - cost_new) / jnp.maximum(predicted, jnp.finfo(z0.dtype).tiny), 0.0, 1.0)
        shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        small_f = (s.cost - cost_new) <= ftol * s.cost
        small_x = jnp.linalg.norm(step) <= xtol * (xtol + jnp.linalg.norm(s.z))
        small_g = jnp.max(jnp.abs(s.grad) / jnp.sqrt(scale)) <= gtol * jnp.sqrt(2.0 * s.cost)
        pick = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        return _State(pick(z_new, s.z), pick(jtj_new, s.jtj), pick(grad_new, s.grad), pick(cost_new, s.cost),
                      jnp.where(accept, s.damping * shrink, s.damping * 4.0), s.it + 1,
                      (accept & small_f) | small_x | small_g, s.damping > 1e12)

    jtj0, grad0, cost0 = normal_equations(z0)
    s = lax.while_loop(cond, body, _State(z0, jtj0, grad0, cost0, jnp.asarray(damping0, z0.dtype),
                                          jnp.asarray(0), jnp.asarray(False), jnp.asarray(False)))
    return LMResult(s.z, s.cost, s.damping, s.it, s.converged, s.jtj)


def gauss_newton_covariance(residual: Callable, z, n_effective):
    """Covariance of ``z`` at a least-squares optimum, ``s^2 (J^T J)^-1``, and ``s^2``.

    ``J`` by forward-mode linearization of ``residual``; see
    :func:`covariance_from_normal_equations`.
    """
    r, jac = linearize_residual(residual, z)
    return covariance_from_normal_equations(jac.T @ jac, jnp.sum(r * r), n_effective)


def covariance_from_normal_equations(jtj, rss, n_effective):
    """``s^2 (J^T J)^-1`` and ``s^2 = rss / (n_effective - P)`` from ``J^T J`` (P, P).

    ``J^T J`` is inverted on Jacobi-scaled columns through its eigen-decomposition,
    with eigenvalues floored at 1e-14 of the largest: a direction the data do not
    determine gets a huge (finite) variance instead of NaN, which is what the
    identifiability check needs to see.
    """
    n_params = jtj.shape[0]
    sigma2 = rss / jnp.maximum(n_effective - n_params, 1.0)
    col = jnp.sqrt(jnp.maximum(jnp.diag(jtj), 1e-300))
    scaled = jtj / (col[:, None] * col[None, :])
    evals, evecs = jnp.linalg.eigh(scaled)
    evals = jnp.maximum(evals, 1e-14 * jnp.max(evals))
    inv = (evecs / evals) @ evecs.T
    return sigma2 * inv / (col[:, None] * col[None, :]), sigma2
