"""The step model: the paper's method (Sec. III), eq. 2 fitted to step responses.

Per experiment ``x(t) = o + c0 (1 - A e1 + B e2)`` after the (delayed) step, ``o``
before it, with ``e_i = exp(-t'/tau_i)``, ``A = tau1 / (tau1 - tau2)``,
``B = tau2 / (tau1 - tau2)`` (eq. 2 with eq. 3's start at rest) and
``c0 = K u_step`` (``K = b / a1``, the DC gain; ``K_neg`` for negative steps with
``asymmetric``). Mapped through eq. 3 (errata ordering) to a1, a2, b. Exact at any
sampling rate, because eq. 2 is evaluated at the sample times.

Free parameters ``z``: ``log tau1``, the pole ratio's logit, ``log K`` (and
``log K_neg``), the dead time's softplus parameter, one angle offset per experiment.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax

from .._model import params_from_time_constants, step_coefficients, step_response
from ._features import StepFeatures, features_by_segment
from ._interface import LANES, FitModel, PaddedSeries, Start, Variant
from ._params import (
    delay_free,
    delay_from_free,
    delay_slope,
    fast_time_constant,
    pole_ratio_free,
    pole_ratio_slope,
)

#: The pole ratio tau2 / tau1 the fit starts from (the identified actuator has ~0.02).
START_POLE_RATIO = 0.05
#: Smallest DC gain an initial point takes [rad/duty unit].
MIN_START_GAIN = 1e-6


class StepData(NamedTuple):
    """Step-model data, S segments x E experiments x T samples.

    Attributes:
        t: time from the experiment's start [s], ``(S, E, T)``.
        x: measured angle [rad], ``(S, E, T)``.
        mask: 1 for a real sample, ``(S, E, T)``.
        step_time: when each experiment's input steps [s], ``(S, E)``.
        step_size: its input change [duty units], ``(S, E)``.
    """

    t: np.ndarray
    x: np.ndarray
    mask: np.ndarray
    step_time: np.ndarray
    step_size: np.ndarray


def unpack(z, n_exp: int, variant: Variant, xp=jnp):
    """``(tau1, tau2, K_pos, K_neg, delay, offsets)`` from ``z``; ``xp``: jax.numpy or numpy."""
    tau1 = xp.exp(z[0])
    tau2 = fast_time_constant(tau1, z[1], xp)
    k_pos = xp.exp(z[2])
    k_neg = xp.exp(z[3]) if variant.asymmetric else k_pos
    i = 4 if variant.asymmetric else 3
    delay = delay_from_free(z[i], xp) if variant.delay else 0.0 * z[i]
    offsets = z[i + 1:i + 1 + n_exp]
    return tau1, tau2, k_pos, k_neg, delay, offsets


def physical(z, n_exp: int, variant: Variant):
    tau1, tau2, k_pos, k_neg, delay, _ = unpack(z, n_exp, variant)
    a1, a2, b = params_from_time_constants(tau1, tau2, k_pos, 1.0)
    return jnp.stack([a1, a2, b, a1 * k_neg, delay, tau1, tau2, k_pos, k_neg])


def residual(z, data: StepData, variant: Variant):
    tau1, tau2, k_pos, k_neg, delay, offsets = unpack(z, data.x.shape[0], variant)
    c0 = data.step_size * jnp.where(data.step_size >= 0.0, k_pos, k_neg)
    model = offsets[:, None] + step_response(data.t - data.step_time[:, None] - delay, tau1, tau2, c0[:, None])
    return ((model - data.x) * data.mask).ravel()


def normal_equations(z, data: StepData, variant: Variant):
    """``(J^T J, J^T r, cost)`` of :func:`residual` in closed form, without forming J.

    Per experiment, the model ``o + c0 on (1 - A e1 + B e2)`` and every derivative of
    it lie in the span of six basis signals ``phi = [1, on, e1, e2, t' e1, t' e2]``
    (masked). So ``J = Phi C`` with a (6, P) coefficient matrix ``C`` per experiment and

        ``J^T J = sum_e C_e^T (Phi_e^T Phi_e) C_e``,  ``J^T r = sum_e C_e^T (Phi_e^T r_e)``.

    Per sample that is two exponentials and 23 running sums in one pass, instead of
    a forward-mode Jacobian of five or more columns (``docs/benchmarks.md`` has the
    measured gain). The residual and the cost are still summed sample by sample (no
    cancellation in float32). ``tests/test_sysid.py`` checks it against the
    forward-mode Jacobian.
    """
    t, x, mask, step_time, step_size = data
    n_exp = x.shape[0]
    tau1, tau2, k_pos, k_neg, delay, offsets = unpack(z, n_exp, variant)
    rate1, rate2 = 1.0 / tau1, 1.0 / tau2
    inv_span = 1.0 / (tau1 - tau2)
    big_a, big_b = tau1 * inv_span, tau2 * inv_span
    since = t - step_time[:, None] - delay
    on = jnp.where(since > 0.0, mask, 0.0)
    tp = jnp.maximum(since, 0.0)
    e1 = jnp.exp(-tp * rate1) * on
    e2 = jnp.exp(-tp * rate2) * on
    phi = (mask, on, e1, e2, tp * e1, tp * e2)  # each (E, T)
    positive = step_size >= 0.0
    c0 = step_size * jnp.where(positive, k_pos, k_neg)  # (E,)
    r = (offsets[:, None] * mask + c0[:, None] * (on - big_a * e1 + big_b * e2)) - x * mask

    zero = jnp.zeros_like(c0)
    one = jnp.ones_like(c0)

    def coef(*entries):  # (E, 6) basis coefficients of one derivative
        return jnp.stack([jnp.broadcast_to(e, c0.shape) for e in entries], axis=1)

    d_c0 = coef(zero, one, -big_a * one, big_b * one, zero, zero)
    d_tau1 = -(c0 * inv_span)[:, None] * coef(zero, zero, -big_b * one, big_b * one, rate1 * one, zero)
    d_tau2 = -(c0 * inv_span)[:, None] * coef(zero, zero, big_a * one, -big_a * one, zero, -rate2 * one)
    columns = [tau1 * d_tau1 + tau2 * d_tau2,  # d/d log tau1 (tau2 = ratio tau1 follows)
               tau2 * pole_ratio_slope(z[1]) * d_tau2,  # d/d logit ratio
               (jnp.where(positive, c0, 0.0) if variant.asymmetric else c0)[:, None] * d_c0]  # d/d log K(_pos)
    i = 3
    if variant.asymmetric:
        columns.append(jnp.where(positive, 0.0, c0)[:, None] * d_c0)
        i = 4
    d_delay = (c0 * inv_span)[:, None] * coef(zero, zero, -one, one, zero, zero)
    slope = delay_slope(z[i]) if variant.delay else 0.0
    columns.append(slope * d_delay)
    offset_basis = coef(one, zero, zero, zero, zero, zero)
    eye = jnp.eye(n_exp, dtype=z.dtype)
    coefs = jnp.concatenate([jnp.stack(columns, axis=2),
                             offset_basis[:, :, None] * eye[:, None, :]], axis=2)  # (E, 6, P)
    # Every basis signal but the first carries ``on`` (and ``on * mask = on``), so the Gram
    # matrix needs only 16 sums: sum(mask), sum(on), the four plain sums of the
    # exponential signals and their ten pairwise products; then the six projections of
    # r and r.r. All 23 in one pass over the samples: a variadic reduction, which XLA
    # emits as one loop with the exponentials computed once, over rows of LANES
    # samples so that the running sums vectorize.
    decaying = phi[2:]
    pairs = [(k, m) for k in range(4) for m in range(k, 4)]
    terms = [mask, on, *decaying, *(decaying[k] * decaying[m] for k, m in pairs), *(p * r for p in phi), r * r]
    terms = tuple(a.reshape(n_exp, -1, LANES) for a in terms)
    sums = lax.reduce(terms, tuple(jnp.zeros((), r.dtype) for _ in terms),
                      lambda a, b: tuple(u + w for u, w in zip(a, b)), (1,))
    sums = [a.sum(axis=-1) for a in sums]  # each (E,)
    n_mask, n_on, plain, products = sums[0], sums[1], sums[2:6], sums[6:16]
    inner = jnp.zeros((4, 4, n_exp), r.dtype).at[tuple(zip(*pairs))].set(jnp.stack(products))
    inner = inner + jnp.swapaxes(inner, 0, 1) * (1.0 - jnp.eye(4, dtype=r.dtype))[:, :, None]
    edge = jnp.stack([n_on, n_on, *plain])  # (6, E): row/column 1, and row/column 0 but its corner
    gram = jnp.zeros((6, 6, n_exp), r.dtype).at[2:, 2:].set(inner)
    gram = gram.at[1, :].set(edge).at[:, 1].set(edge).at[0, 1:].set(edge[1:]).at[1:, 0].set(edge[1:])
    gram = jnp.moveaxis(gram.at[0, 0].set(n_mask), 2, 0)  # (E, 6, 6)
    phi_r = jnp.stack(sums[16:22], axis=1)
    jtj = jnp.einsum("ekp,ekl,elq->pq", coefs, gram, coefs)
    grad = jnp.einsum("ekp,ek->p", coefs, phi_r)
    return jtj, grad, 0.5 * jnp.sum(sums[22])


def initial_point(features: list[list[StepFeatures]], asymmetric: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(z0 (S, P), step_time (S, E), step_size (S, E))`` from each segment's step features.

    The gains start from each sign's mean ``|c0 / step|`` (the largest step's where a
    sign has no step), tau1 and the dead time from the largest step's features.
    Experiments a segment does not have repeat its own (masked by the padding).
    """
    n_exp = max(len(g) for g in features)
    z0, step_time, step_size = [], np.zeros((len(features), n_exp)), np.zeros((len(features), n_exp))
    for i, feats in enumerate(features):
        for j in range(n_exp):
            f = feats[j % len(feats)]
            step_time[i, j], step_size[i, j] = f.step_time, f.step_size
        big = max(feats, key=lambda f: abs(f.step_size))
        k_all = max(abs(big.c0 / big.step_size), MIN_START_GAIN)
        k_pos, k_neg = (
            max(float(np.mean(ks)), MIN_START_GAIN) if ks else k_all
            for ks in ([abs(f.c0 / f.step_size) for f in feats if np.sign(f.step_size) == sign] for sign in (1.0, -1.0)))
        z = [np.log(big.tau1), pole_ratio_free(START_POLE_RATIO), np.log(k_pos)]
        if asymmetric:
            z.append(np.log(k_neg))
        z.append(delay_free(big.delay))
        z.extend(feats[j].x_before if j < len(feats) else 0.0 for j in range(n_exp))
        z0.append(z)
    return np.asarray(z0), step_time, step_size


def prepare(groups, padded: PaddedSeries, variant: Variant) -> Start:
    features = features_by_segment(groups)
    z0, step_time, step_size = initial_point(features, variant.asymmetric)
    return Start(z0, StepData(padded.t, padded.x, padded.mask, step_time, step_size), features)


def robust_start(groups, padded: PaddedSeries, variant: Variant, start: Start) -> np.ndarray:
    """The robust fit reads the responses through a running median (glitches cannot fake the onset)."""
    del padded, start
    return initial_point(features_by_segment(groups, despike=True), variant.asymmetric)[0]


def coefficients(values: dict, features: list[list[StepFeatures]], i: int) -> tuple[float, float, float]:
    """Eq. 2's C0, C1, C2 [rad] of segment ``i``'s largest step."""
    steps = [f.step_size for f in features[i]]
    du = steps[int(np.argmax(np.abs(steps)))]
    c0 = du * (values["dc_gain"] if du >= 0 else values["dc_gain_neg"])
    c1, c2 = (float(c) for c in step_coefficients(values["tau1"], values["tau2"], c0))
    return c0, c1, c2


#: The step model (``--model step``).
STEP = FitModel("step", prepare, robust_start, residual, normal_equations, physical, coefficients)
