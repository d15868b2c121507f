"""The fit of a batch of segments, its standard errors, and what the data do not determine."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._fit_names import LOSSES
from .._sizes import round_up_size
from .._trace import Series, TraceError
from .._units import DEG_PER_RAD, UC_LIMIT
from .._xla import fit_jit
from ._interface import PHYSICAL, FitModel, Variant, group_by_segment, pad_series
from ._lm import covariance_from_normal_equations
from ._output_error import OUTPUT_ERROR
from ._residuals import LJUNG_BOX_ALPHA, LJUNG_BOX_LAGS, ljung_box, ljung_box_p, newey_west_covariance, scores
from ._robust import huber_fit, huber_variance_factor
from ._solve import ROUND_CHUNK, least_squares, normal_equations_of, on_devices
from ._step import STEP

#: The models ``fit_segments`` knows by name (``--model``, in the order of
#: :data:`segment.MODEL_NAMES`); pass a :class:`FitModel` for another.
MODELS = {m.name: m for m in (STEP, OUTPUT_ERROR)}
#: A relative standard error above this makes a parameter "poorly determined".
REL_STD_WARN = 0.25
#: A dead-time standard error above this many sample intervals makes it "poorly determined".
DELAY_STD_WARN_SAMPLES = 5.0
#: Data sampled slower than this [s] get the advice to record at 1 kHz.
SLOW_SAMPLING_S = 1.5e-3
#: Levenberg-Marquardt iteration limit of a fit.
MAX_ITERATIONS = 100
#: A slow time constant beyond this [s] is implausible for a soft bending actuator (the
#: identified one has 0.11 s): the time column is likely in milliseconds.
TAU1_IMPLAUSIBLE_S = 10.0
#: Full-scale angles (DC gain x 30 duty units) outside this range [rad] suggest a unit mix-up.
FULL_SCALE_PLAUSIBLE_RAD = (0.02, 2.0 * math.pi)
#: A sensor whose readings span less than this [rad] never moved.
STILL_SENSOR_RAD = 1e-4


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
        std: standard errors, a dict keyed like :data:`PHYSICAL`: Fisher's (``s^2 (J^T J)^-1``)
            for white residuals, the larger of those and Newey-West's when a Ljung-Box test
            finds the residuals correlated, Huber's for a robust fit (``std_kind`` says which).
        rms: RMS residual [rad]; ``n_samples``: samples fitted; ``experiments``: their count.
        iterations, converged: of the optimizer.
        warnings: identifiability and convergence warnings (strings).
        loss: ``"squared"`` or ``"huber"`` (see :func:`fit_segments`).
        std_kind: ``"fisher"``, ``"newey-west"`` or ``"huber"``.
        whiteness_p: the residuals' Ljung-Box p-value (small: correlated, the model misses something).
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
    std_kind: str = "fisher"
    whiteness_p: float = float("nan")

    def interval(self, name: str, level: float = 0.95) -> tuple[float, float]:
        """A ``level`` interval of a positive parameter (a1, a2, b, b_neg, tau1, tau2, ...) on the
        log scale: ``value exp(+/- z std / value)``. It stays positive and respects products
        such as ``a1 = 1 / (tau1 tau2)`` when tau2 is poorly determined, where the delta
        method's symmetric ``value +/- z std`` would reach below zero."""
        # scipy.special here, not at the top: its import would lengthen every process's start (a
        # node never fits); its normal quantile, without scipy.stats (a slower import still)
        from scipy.special import ndtri

        value, std = getattr(self, name), self.std[name]
        z = float(ndtri(0.5 + level / 2.0))
        if not (np.isfinite(value) and value > 0 and np.isfinite(std)):
            return float("nan"), float("nan")
        spread = math.exp(min(z * std / value, 700.0))  # beyond e^700 the interval is [0, inf) in float64
        return value / spread, value * spread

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
        for name in ("a1", "a2", "b") + (("b_neg",) if self.asymmetric else ()):
            row[f"{name}_ci95"] = list(self.interval(name))
        row.update(std_kind=self.std_kind, whiteness_p=self.whiteness_p, rms=self.rms, rms_deg=self.rms * DEG_PER_RAD,
                   n_samples=self.n_samples, experiments=self.experiments, converged=self.converged,
                   warnings=list(self.warnings))
        return row


@fit_jit(static_argnames=("model", "variant", "linearize"))
def _sample_sums(z, data, n_effective, delta, model: FitModel, variant: Variant, linearize: bool = True):
    """Per segment, everything the uncertainty needs from the samples: ``J^T J`` (with
    ``linearize``; a least-squares fit has it from its last iteration, and skipping the
    Jacobian makes this program much cheaper to compile), the cost, Huber's residual
    sum (``delta`` > 0) and the residuals' Ljung-Box statistic. Split over the host's
    devices, one core each, like the solver's rounds."""

    def batch(z, data, n_effective, delta):
        def one(z, data, n_eff, delta):
            r = model.residual(z, data, variant)
            jtj = normal_equations_of(model, data, variant)(z)[0] if linearize else None
            mask = data.mask.ravel()
            dof = jnp.maximum(n_eff - z.shape[0], 1.0)
            robust_rss = huber_variance_factor(r, mask, delta, z.shape[0]) * dof
            # Whiteness of what least squares sees (Huber's clipped residuals for a robust fit).
            seen = jnp.where(delta > 0, jnp.clip(r, -delta, delta), r)
            return jtj, 0.5 * jnp.sum(r * r), robust_rss, ljung_box(seen, mask)

        return jax.vmap(one)(z, data, n_effective, delta)

    return on_devices(batch, z, data, n_effective, delta)


@fit_jit(static_argnames=("n_exp", "model", "variant"))
def _standard_errors(z, jtj, cost, robust_rss, n_effective, delta, n_exp: int, model: FitModel, variant: Variant):
    """Per segment: physical parameters, their standard errors, the residual variance and
    the Jacobian of the physical parameters (P_phys, P), from :func:`_sample_sums`.

    ``delta`` > 0 (a robust fit): Huber's M-estimator covariance; otherwise Gauss-Newton's
    Fisher information ``s^2 (J^T J)^-1``. Mapped to the physical parameters by the
    delta method (the Jacobian of ``model.physical``). One device: eigh (LAPACK) under
    shard_map across host devices deadlocked here.
    """

    def one(z, jtj, cost, robust_rss, n_eff, delta):
        dof = jnp.maximum(n_eff - z.shape[0], 1.0)
        cov, _ = covariance_from_normal_equations(jtj, jnp.where(delta > 0, robust_rss, 2.0 * cost), n_eff)
        to_physical = functools.partial(model.physical, n_exp=n_exp, variant=variant)
        jac_phys = jax.jacfwd(to_physical)(z)
        std = jnp.sqrt(jnp.maximum(jnp.diag(jac_phys @ cov @ jac_phys.T), 0.0))
        return to_physical(z), std, 2.0 * cost / dof, jac_phys

    return jax.vmap(one)(z, jtj, cost, robust_rss, n_effective, delta)


def _uncertainty(z, data, n_effective, delta, model: FitModel, variant: Variant, jtj=None):
    """``(physical, std, sigma2, jac_phys, ljung_box_q)`` per segment, on the host (see
    :func:`_sample_sums` and :func:`_standard_errors`); ``jtj``: ``J^T J`` at ``z`` if known
    (the solver's), else linearized here."""
    z = np.asarray(z, np.float64)
    new_jtj, cost, robust_rss, q = jax.device_get(_sample_sums(z, data, n_effective, delta, model, variant,
                                                               jtj is None))
    phys, std, sigma2, jac_phys = jax.device_get(
        _standard_errors(z, new_jtj if jtj is None else jtj, cost, robust_rss, n_effective, delta, data.x.shape[1],
                         model, variant))
    return phys, std, sigma2, jac_phys, q


def _compile_uncertainty(z, data, n_effective, delta, model: FitModel, variant: Variant,
                         linearize: bool = True) -> None:
    """Compile (never run) both programs of :func:`_uncertainty` for arguments like these."""
    z = jax.ShapeDtypeStruct(np.shape(z), np.float64)
    _sample_sums.lower(z, data, n_effective, delta, model, variant, linearize).compile()
    n, p = z.shape
    like = functools.partial(jax.ShapeDtypeStruct, dtype=np.float64)
    _standard_errors.lower(z, like((n, p, p)), like((n,)), like((n,)), n_effective, delta, data.x.shape[1], model,
                           variant).compile()


def get_model(model: str | FitModel) -> FitModel:
    """A model by name (:data:`MODELS`), or the :class:`FitModel` given."""
    if isinstance(model, FitModel):
        return model
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; choose from {', '.join(MODELS)}")
    return MODELS[model]


#: Fits are solved in batches of at least this many segments (see :func:`fit_batch_size`).
MIN_FIT_BATCH = 4


def fit_batch_size(n_segments: int) -> int:
    """The batch a fit of ``n_segments`` is solved in: at least :data:`MIN_FIT_BATCH`, a power of
    two up to the solver's chunk (128), a multiple of it beyond (the solver runs such batches
    in chunks of 128 anyway)."""
    return round_up_size(n_segments, ROUND_CHUNK, MIN_FIT_BATCH)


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
    # Solved as a batch of a shared size, the first segment repeated (each problem is solved
    # on its own, so the others' results do not change): the solver and covariance programs
    # compile once per batch shape, and fits of 1 to 4 segments, 5 to 8, ... share them.
    batch = groups + [groups[0]] * (fit_batch_size(len(groups)) - len(groups))
    padded = pad_series(batch)
    variant = Variant(bool(asymmetric), bool(estimate_delay))
    with jax.enable_x64(True):
        start = fit_model.prepare(batch, padded, variant)
        data = start.data
        delta = np.zeros(len(batch))
        n_effective = padded.mask.sum((1, 2))
        # the covariance programs compile on the solver's second thread while the rounds run
        # (least squares: J^T J at the optimum from the solver, so the covariance needs no Jacobian)
        covariance = functools.partial(_compile_uncertainty, start.z0, data, n_effective, delta, fit_model, variant,
                                       linearize=False)
        solution = least_squares(start.z0, data, fit_model, variant, max_iter,
                                 extra=() if loss == "huber" else (covariance,))
        z, iterations, converged, jtj = solution
        if loss == "huber":  # another optimum: linearized there
            z0 = fit_model.robust_start(batch, padded, variant, start)
            z, robust_iters, converged, delta = huber_fit(z, z0, data, fit_model, variant, max_iter)
            iterations, jtj = iterations + robust_iters, None
        phys, std, sigma2, jac_phys, q = _uncertainty(z, data, n_effective, delta, fit_model, variant, jtj)
        p_white = ljung_box_p(q, np.sqrt(sigma2))
        n = len(groups)  # the real segments: the batch's copies need no second look
        std, std_kind = _honest_std(z, data, fit_model, variant, std[:n], jac_phys[:n], p_white[:n], loss, padded)
    fits = []
    about_data = data_warnings(padded)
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
            iterations=int(iterations[i]), converged=bool(converged[i]), warnings=(), loss=loss,
            std_kind=std_kind[i], whiteness_p=float(p_white[i]))
        warnings = (about_data[i] + plausibility_warnings(fit) + residual_warnings(fit)
                    + identifiability_warnings(fit))
        fits.append(fit._replace(warnings=warnings))
    return fits


def _honest_std(z, data, model: FitModel, variant: Variant, std, jac_phys, p_white, loss: str, padded):
    """Standard errors ``(S, P_phys)`` and their kind per segment: Fisher's (or Huber's) where
    the residuals are white, else the larger of those and Newey-West's (least squares only:
    a robust fit keeps Huber's and warns)."""
    kind = ["huber" if loss == "huber" else "fisher"] * len(std)
    correlated = np.flatnonzero(p_white < LJUNG_BOX_ALPHA)
    if loss == "huber" or correlated.size == 0:
        return std, kind
    std = np.array(std, copy=True)
    # Padded to a power of two (repeating the first), as the solver's rounds are: few
    # distinct batch shapes, so few compilations of the scores, however many are flagged.
    size = min(1 << int(np.ceil(np.log2(correlated.size))), len(std))
    rows = np.concatenate([correlated, np.repeat(correlated[:1], max(size - correlated.size, 0))])
    sub = jax.tree.map(lambda a: jnp.asarray(a[rows]), data)
    r, jac = jax.device_get(scores(jnp.asarray(z[rows], jnp.float64), sub, model, variant))
    for k, i in enumerate(correlated):
        cov = newey_west_covariance(np.asarray(jac[k]), np.asarray(r[k]), int(padded.mask[i].sum()))
        with np.errstate(invalid="ignore", over="ignore"):  # an unidentified direction: inf, kept by fmax
            hac = np.sqrt(np.maximum(np.diag(jac_phys[i] @ cov @ jac_phys[i].T), 0.0))
        std[i] = np.fmax(std[i], hac)
        kind[i] = "newey-west"
    return std, kind


def residual_warnings(fit: SegmentFit) -> tuple:
    """A plain warning when the residuals are correlated (the model does not capture the data)."""
    if not fit.whiteness_p < LJUNG_BOX_ALPHA:
        return ()
    return (f"residuals are correlated (Ljung-Box p = {fit.whiteness_p:.2g} over {LJUNG_BOX_LAGS} lags): the linear "
            f"model does not capture these data (a nonlinear plant, drift, a wrong dead time?), so a1, a2, b may be "
            f"biased beyond their standard errors"
            + ("; the standard errors given are Newey-West's (autocorrelation-consistent), not Fisher's"
               if fit.std_kind == "newey-west" else ""),)


def data_warnings(padded) -> list[tuple]:
    """Per segment, warnings about its data themselves: a sensor that never moves, and an
    angle that moves against the input (a sign flip), whatever the model. All segments at
    once (masked reductions over each segment's samples)."""
    n_seg = padded.mask.shape[0]
    mask, x, u = (a.reshape(n_seg, -1) for a in (padded.mask, padded.x, padded.u))
    count = mask.sum(1)
    if count.sum() == mask.size:  # nothing padded: plain reductions
        span = np.ptp(x, axis=1)
        masked_u = u
    else:
        real = mask > 0
        span = np.where(count > 0, np.max(x, 1, where=real, initial=-np.inf)
                        - np.min(x, 1, where=real, initial=np.inf), 0.0)
        masked_u = u * mask
    safe = np.maximum(count, 1)
    # sum (u - mean u)(x - mean x) over the real samples, as sum u x - sum u sum x / n (float64:
    # it only decides the sign of a covariance the span test has already found moving)
    covariance = (np.einsum("st,st->s", masked_u, x)
                  - np.einsum("st->s", masked_u) * np.einsum("st,st->s", mask, x) / safe)
    count = count.astype(int)
    out = []
    for i in range(count.size):
        if span[i] < STILL_SENSOR_RAD:
            out.append((f"the sensor never moves (x spans {span[i]:.2g} rad over {count[i]} samples): check the "
                        f"sensor, its wiring and which column holds x",))
        elif covariance[i] < 0.0:
            out.append(("x moves against u (they are negatively correlated): the sign of u or of x is flipped, or "
                        "the valves are swapped; the fitted gains assume a positive one",))
        else:
            out.append(())
    return out


def plausibility_warnings(fit: SegmentFit) -> tuple:
    """Warnings for values no soft bending actuator has, naming the likely cause."""
    out = []
    if np.isfinite(fit.tau1) and fit.tau1 > TAU1_IMPLAUSIBLE_S:
        out.append(f"tau1 = {fit.tau1:.3g} s is implausibly slow for a soft bending actuator (the paper's has "
                   f"0.11 s), with a {fit.sample_dt * 1e3:.3g} ms sample interval: is the t column in milliseconds? "
                   f"Give t in seconds")
    full_scale = min(fit.dc_gain, fit.dc_gain_neg) * UC_LIMIT
    low, high = FULL_SCALE_PLAUSIBLE_RAD
    if np.isfinite(full_scale) and full_scale > high:
        out.append(f"the full-scale angle b/a1 x {UC_LIMIT:g} = {full_scale:.3g} rad is more than a turn: are the "
                   f"angles in degrees read as radians? (read them with angle_unit='deg')")
    elif np.isfinite(full_scale) and full_scale < low:
        out.append(f"the full-scale angle b/a1 x {UC_LIMIT:g} = {full_scale:.3g} rad ({full_scale * DEG_PER_RAD:.2g} "
                   f"deg) is tiny: are the angles in radians read as degrees (drop angle_unit='deg'), or is the sensor "
                   f"barely moving?")
    return tuple(out)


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
