"""The fit of a batch of segments, its standard errors, and what the data do not determine."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._trace import Series, TraceError
from .._units import DEG_PER_RAD
from ._interface import PHYSICAL, FitModel, Variant, group_by_segment, pad_series
from ._lm import covariance_from_normal_equations
from ._output_error import OUTPUT_ERROR
from ._robust import huber_fit, huber_variance_factor
from ._solve import least_squares, normal_equations_of
from ._step import STEP

#: The models ``fit_segments`` knows by name (``--model``); pass a :class:`FitModel` for another.
MODELS = {m.name: m for m in (STEP, OUTPUT_ERROR)}
#: Losses: least squares, or Huber's (robust to outliers; :mod:`segment.sysid._robust`).
LOSSES = ("squared", "huber")
#: A relative standard error above this makes a parameter "poorly determined".
REL_STD_WARN = 0.25
#: A dead-time standard error above this many sample intervals makes it "poorly determined".
DELAY_STD_WARN_SAMPLES = 5.0
#: Data sampled slower than this [s] get the advice to record at 1 kHz.
SLOW_SAMPLING_S = 1.5e-3
#: Levenberg-Marquardt iteration limit of a fit.
MAX_ITERATIONS = 100


class SegmentFit(NamedTuple):
    """The fit of one segment. Values in SI; ``*_std`` are standard errors.

    Attributes:
        segment: segment id.
        model: the model's name (``"step"`` or ``"output-error"``).
        a1, a2, b: eq. 1 (a1 stiffness [1/s^2], a2 damping [1/s], b [rad/(s^2 duty)]);
            with ``asymmetric``, ``b`` is the positive-input gain and ``b_neg`` the negative.
        delay_s: dead time [s].
        tau1, tau2: slow and fast time constants [s] (NaN for complex poles).
        dc_gain, dc_gain_neg: ``b / a1`` [rad/duty unit].
        c0, c1, c2: eq. 2 coefficients [rad] of the largest step (step model; NaN otherwise).
        std: standard errors, a dict keyed like :data:`PHYSICAL`.
        rms: RMS residual [rad]; ``n_samples``: samples fitted; ``experiments``: their count.
        iterations, converged: of the optimizer.
        warnings: identifiability and convergence warnings (strings).
        loss: ``"squared"`` or ``"huber"`` (see :func:`fit_segments`).
    """

    segment: int
    model: str
    asymmetric: bool
    a1: float
    a2: float
    b: float
    b_neg: float
    delay_s: float
    tau1: float
    tau2: float
    dc_gain: float
    dc_gain_neg: float
    c0: float
    c1: float
    c2: float
    std: dict
    rms: float
    n_samples: int
    experiments: int
    sample_dt: float
    iterations: int
    converged: bool
    warnings: tuple
    loss: str = "squared"

    def to_json(self) -> dict:
        """The ``tentacle fit --json`` row (c0, c1, c2 only where the model has them)."""
        row = {"segment": self.segment, "model": self.model, "loss": self.loss}
        for name in ("a1", "a2", "b"):
            row[name] = getattr(self, name)
            row[f"{name}_std"] = self.std[name]
        if self.asymmetric:
            row["b_neg"], row["b_neg_std"] = self.b_neg, self.std["b_neg"]
        row["delay_s"], row["delay_s_std"] = self.delay_s, self.std["delay_s"]
        row.update(tau1=self.tau1, tau1_std=self.std["tau1"], tau2=self.tau2, tau2_std=self.std["tau2"])
        if not math.isnan(self.c0):
            row.update(c0=self.c0, c1=self.c1, c2=self.c2)
        row.update(rms=self.rms, rms_deg=self.rms * DEG_PER_RAD, n_samples=self.n_samples,
                   experiments=self.experiments, converged=self.converged, warnings=list(self.warnings))
        return row


@functools.partial(jax.jit, static_argnames=("model", "variant"))
def _uncertainty(z, data, n_effective, delta, model: FitModel, variant: Variant):
    """Physical parameters, their standard errors and the residual variance per segment.

    ``delta`` > 0 (a robust fit): Huber's M-estimator covariance; otherwise Gauss-Newton's
    Fisher information ``s^2 (J^T J)^-1``. Mapped to the physical parameters by the
    delta method (the Jacobian of ``model.physical``).
    """

    def one(z, data, n_eff, delta):
        jtj, _, cost = normal_equations_of(model, data, variant)(z)
        r = model.residual(z, data, variant)
        dof = jnp.maximum(n_eff - z.shape[0], 1.0)
        robust_rss = huber_variance_factor(r, data.mask.ravel(), delta, z.shape[0]) * dof
        cov, _ = covariance_from_normal_equations(jtj, jnp.where(delta > 0, robust_rss, 2.0 * cost), n_eff)
        to_physical = functools.partial(model.physical, n_exp=data.x.shape[0], variant=variant)
        jac_phys = jax.jacfwd(to_physical)(z)
        std = jnp.sqrt(jnp.maximum(jnp.diag(jac_phys @ cov @ jac_phys.T), 0.0))
        return to_physical(z), std, 2.0 * cost / dof

    # One device: eigh (LAPACK) under shard_map across host devices deadlocked here.
    return jax.vmap(one)(z, data, n_effective, delta)


def get_model(model: str | FitModel) -> FitModel:
    """A model by name (:data:`MODELS`), or the :class:`FitModel` given."""
    if isinstance(model, FitModel):
        return model
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; choose from {', '.join(MODELS)}")
    return MODELS[model]


def fit_segments(series: Sequence[Series], *, model: str | FitModel = "step", asymmetric: bool = False,
                 estimate_delay: bool = True, max_iter: int = MAX_ITERATIONS,
                 loss: str = "squared") -> list[SegmentFit]:
    """Fit every segment in ``series`` (all its experiments jointly), all segments in one batch.

    Args:
        series: validated series (:func:`segment.split_series`), any number per segment.
        model: ``"step"`` (eq. 2-3, step inputs only), ``"output-error"`` (any input),
            or a :class:`FitModel`.
        asymmetric: separate gains for positive and negative input.
        estimate_delay: fit the dead time (the default); ``False`` holds it at 0 (eq. 2 as printed).
        max_iter: Levenberg-Marquardt iteration limit.
        loss: ``"squared"`` (least squares) or ``"huber"``: robust to sensor glitches
            (:func:`segment.sysid._robust.huber_fit`; the Huber loss minimized with
            ``optax.lbfgs``, Huber's standard errors).

    Returns:
        One :class:`SegmentFit` per segment, in order of first appearance.

    Example: the identified actuator's step response, recovered (a1 is its stiffness).

    >>> import numpy as np, segment
    >>> t = np.arange(3000) * 1e-3
    >>> tau1, tau2 = segment.time_constants(segment.A1_IDENTIFIED, segment.A2_IDENTIFIED)
    >>> c0 = segment.B_IDENTIFIED * 30.0 / segment.A1_IDENTIFIED  # eq. 2's C0 for a step to u = 30
    >>> x = np.asarray(segment.step_response(np.maximum(t - 0.1, 0.0), tau1, tau2, c0))
    >>> trace = segment.make_trace(t, np.where(t >= 0.1, 30.0, 0.0), x, segment=0)
    >>> (fit,) = segment.fit_segments(segment.split_series(trace), estimate_delay=False)
    >>> round(fit.a1), round(fit.a2), round(fit.b, 1), fit.converged
    (4222, 476, 117.7, True)
    """
    fit_model = get_model(model)
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; choose from {', '.join(LOSSES)}")
    if not series:
        raise TraceError("no data to fit")
    groups = group_by_segment(series)
    padded = pad_series(groups)
    variant = Variant(bool(asymmetric), bool(estimate_delay))
    with jax.enable_x64(True):
        start = fit_model.prepare(groups, padded, variant)
        data = start.data
        z, iterations, converged = least_squares(start.z0, data, fit_model, variant, max_iter)
        delta = np.zeros(len(groups))
        if loss == "huber":
            z0 = fit_model.robust_start(groups, padded, variant, start)
            z, robust_iters, converged, delta = huber_fit(z, z0, data, fit_model, variant, max_iter)
            iterations = iterations + robust_iters
        phys, std, sigma2 = jax.device_get(
            _uncertainty(jnp.asarray(z, jnp.float64), data, padded.mask.sum((1, 2)), delta, fit_model, variant))
    fits = []
    for i, group in enumerate(groups):
        values = dict(zip(PHYSICAL, (float(v) for v in phys[i]), strict=True))
        stds = dict(zip(PHYSICAL, (float(v) for v in std[i]), strict=True))
        c0, c1, c2 = fit_model.coefficients(values, start.aux, i)
        fit = SegmentFit(
            segment=int(group[0].segment), model=fit_model.name, asymmetric=bool(asymmetric),
            a1=values["a1"], a2=values["a2"], b=values["b"], b_neg=values["b_neg"], delay_s=values["delay_s"],
            tau1=values["tau1"], tau2=values["tau2"], dc_gain=values["dc_gain"], dc_gain_neg=values["dc_gain_neg"],
            c0=c0, c1=c1, c2=c2, std=stds, rms=float(np.sqrt(sigma2[i])), n_samples=int(padded.mask[i].sum()),
            experiments=len(group), sample_dt=float(np.max(padded.dt[i, :len(group)])),
            iterations=int(iterations[i]), converged=bool(converged[i]), warnings=(), loss=loss)
        fits.append(fit._replace(warnings=identifiability_warnings(fit)))
    return fits


def identifiability_warnings(fit: SegmentFit) -> tuple:
    """Warnings for parameters the data do not determine, and for a fit that did not converge."""
    out = []
    if not fit.converged:
        out.append(f"the fit did not converge in {fit.iterations} iterations")
    if np.isfinite(fit.tau2) and fit.tau2 < fit.sample_dt:
        out.append(
            f"the fast pole tau2 = {fit.tau2 * 1e3:.2g} ms is shorter than the {fit.sample_dt * 1e3:.3g} ms sample "
            f"interval, so a1 = 1/(tau1 tau2) and a2 are not identified from this data; only tau1 = "
            f"{fit.tau1 * 1e3:.4g} ms and the DC gain b/a1 = {fit.dc_gain:.4g} rad/duty are"
            + (". Record at 1 kHz." if fit.sample_dt > SLOW_SAMPLING_S else "."))
    names = ("a1", "a2", "b") + (("b_neg",) if fit.asymmetric else ())
    for name in names:
        value, std = getattr(fit, name), fit.std[name]
        rel = std / abs(value) if value else np.inf
        if not np.isfinite(rel) or rel > REL_STD_WARN:
            out.append(f"{name} is poorly determined: standard error {rel * 100:.3g} % of its value")
    if fit.std["tau2"] > REL_STD_WARN * fit.tau2 and not any(w.startswith("the fast pole") for w in out):
        out.append(f"the fast pole tau2 = {fit.tau2 * 1e3:.3g} +/- {fit.std['tau2'] * 1e3:.2g} ms is not resolved (it "
                   f"trades off against the dead time); a1 and a2 inherit its uncertainty, while tau1 = "
                   f"{fit.tau1 * 1e3:.4g} +/- {fit.std['tau1'] * 1e3:.2g} ms and b/a1 are well determined")
    if fit.std["delay_s"] > DELAY_STD_WARN_SAMPLES * fit.sample_dt:
        out.append(f"the dead time is poorly determined: standard error {fit.std['delay_s'] * 1e3:.3g} ms")
    return tuple(out)
