"""Residual diagnostics: is the model capturing the data, and standard errors that stay honest when not.

Fisher standard errors (``s^2 (J^T J)^-1``) assume white residuals. When the plant is
nonlinear (a moment limit, drift, chamber asymmetry) and the model linear, the
residuals carry the model's error, correlated over about a time constant, and Fisher's
errors are too small by a large factor. So each fit's residuals get a Ljung-Box test;
where it rejects whiteness, the fit warns in plain words and its standard errors
become Newey-West's (heteroscedasticity and autocorrelation consistent, a Bartlett
kernel over lags up to where the residual autocorrelation fades), never smaller than
Fisher's.

Ljung-Box: ``Q = n (n + 2) sum_{k=1..m} rho_k^2 / (n - k)`` with ``rho_k`` the lag-k
autocorrelation of the residuals; ``Q ~ chi^2(m)`` for white residuals.
Newey-West: ``cov = B^-1 S B^-1``, ``B = J^T J``, ``S = G_0 + sum_{l=1..L} (1 - l/(L+1)) (G_l + G_l^T)``,
``G_l = sum_t g_t g_{t-l}^T``, ``g_t = J_t r_t`` (the per-sample score).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._xla import fit_jit
from ._interface import FitModel, Variant
from ._lm import linearize_residual

#: Lags the Ljung-Box statistic sums over.
LJUNG_BOX_LAGS = 20
#: Residuals whose Ljung-Box p-value falls below this are "correlated": one false alarm per 100
#: white fits, the price of catching the nonlinear plants whose bias shows only weakly in the
#: residuals (p ~ 0.005 for an actuator of `tentacle experiment ident --seed 1`).
LJUNG_BOX_ALPHA = 0.01
#: Residuals below this RMS [rad] are rounding, not tested for whiteness: a noise-free float32
#: simulation leaves ~1.3e-6 rad, while a 16-bit encoder over a full turn resolves 1e-4 rad.
ROUNDING_RMS_RAD = 1e-5
#: Eigenvalues of the scaled ``J^T J`` below this fraction of the largest are floored (as the Fisher covariance).
EIGEN_FLOOR = 1e-14


def ljung_box(r, mask, lags: int = LJUNG_BOX_LAGS):
    """Ljung-Box ``Q`` of residuals ``r`` (M,) over the samples with ``mask`` 1 (JAX).

    The power and the ``lags`` autocovariances ``sum_t c_t c_{t+k}`` are summed in one
    variadic reduction (one pass over the samples; a slice per lag would make XLA write a
    shifted copy of the residuals per lag).
    """
    n = jnp.maximum(jnp.sum(mask), lags + 2.0)
    centred = (r - jnp.sum(r * mask) / n) * mask
    shifted = jnp.concatenate([centred, jnp.zeros(lags, centred.dtype)])
    terms = tuple(centred * lax.dynamic_slice_in_dim(shifted, k, centred.shape[0]) for k in range(lags + 1))
    sums = lax.reduce(terms, tuple(jnp.zeros((), r.dtype) for _ in terms),
                      lambda a, b: tuple(u + w for u, w in zip(a, b, strict=True)), (0,))
    power = jnp.maximum(sums[0], jnp.finfo(r.dtype).tiny)
    rho = jnp.stack(sums[1:]) / power
    return n * (n + 2.0) * jnp.sum(rho**2 / (n - jnp.arange(1, lags + 1)))


def ljung_box_p(q, rms, lags: int = LJUNG_BOX_LAGS) -> np.ndarray:
    """The p-value of Ljung-Box statistics ``q`` (white residuals: ``chi^2(lags)``); 1 where the
    residual ``rms`` [rad] is mere rounding (an exact fit)."""
    # scipy.special here, not at the top: its import would lengthen every process's start (a
    # node never fits); chi2's survival function, without scipy.stats (a slower import still)
    from scipy.special import chdtrc

    return np.where(np.asarray(rms) < ROUNDING_RMS_RAD, 1.0, chdtrc(lags, np.asarray(q, np.float64)))


@fit_jit(static_argnames=("model", "variant"))
def scores(z, data, model: FitModel, variant: Variant):
    """Residuals ``(S, M)`` and their Jacobians ``(S, M, P)`` at ``z`` (forward mode, float64)."""
    def one(z, data):
        return linearize_residual(functools.partial(model.residual, data=data, variant=variant), z)

    return jax.vmap(one)(z, data)


def _bandwidth(r: np.ndarray, n: int) -> int:
    """Lags the Newey-West kernel spans: until the residual autocorrelation is insignificant
    (``|rho| < 2 / sqrt(n)``), at least Newey-West's rule ``4 (n/100)^(2/9)``, at most ``n / 4``."""
    spectrum = np.abs(np.fft.rfft(r, 2 * r.size)) ** 2
    acf = np.fft.irfft(spectrum)[: r.size]
    acf = acf / max(acf[0], np.finfo(float).tiny)
    quiet = np.flatnonzero(np.abs(acf[1:]) < 2.0 / np.sqrt(n))
    fade = int(quiet[0]) + 1 if quiet.size else r.size
    rule = int(4.0 * (n / 100.0) ** (2.0 / 9.0))
    return int(np.clip(fade, max(rule, 1), max(n // 4, 1)))


def newey_west_covariance(jac: np.ndarray, r: np.ndarray, n: int) -> np.ndarray:
    """Newey-West covariance ``(P, P)`` of the parameters from the Jacobian ``(M, P)`` and the
    (masked) residuals ``(M,)`` of ``n`` real samples."""
    n_params = jac.shape[1]
    g = jac * r[:, None]
    lags = _bandwidth(r, n)
    spectra = np.fft.rfft(g, 2 * g.shape[0], axis=0)
    # cross[l, p, q] = sum_t g_p[t + l] g_q[t]: every lag's G_l at once.
    cross = np.fft.irfft(spectra[:, :, None] * np.conj(spectra[:, None, :]), axis=0)[: lags + 1]
    weights = 1.0 - np.arange(1, lags + 1) / (lags + 1.0)
    meat = cross[0] + np.einsum("l,lpq->pq", weights, cross[1:] + np.swapaxes(cross[1:], 1, 2))
    meat *= n / max(n - n_params, 1)
    bread = jac.T @ jac
    # A parameter the data do not touch (a held dead time) has a zero column: leave it out.
    free = np.flatnonzero(np.diag(bread) > 0)
    sub = bread[np.ix_(free, free)]
    col = np.sqrt(np.diag(sub))
    evals, evecs = np.linalg.eigh(sub / np.outer(col, col))
    evals = np.maximum(evals, EIGEN_FLOOR * np.max(evals))
    inverse = np.zeros_like(bread)
    inverse[np.ix_(free, free)] = (evecs / evals) @ evecs.T / np.outer(col, col)
    return inverse @ meat @ inverse
