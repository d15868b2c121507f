"""System identification of a segment's model (eq. 1-3), batched over segments.

One module per job, as diffrax keeps one file per solver behind one interface:

* :mod:`._interface`: :class:`FitModel` (what a model provides: a NamedTuple of pure
  functions), the padded data every model reads, the physical parameter names;
* :mod:`._params`: the unconstrained parameterization (logs, a scaled sigmoid, a softplus);
* :mod:`._features`: step features (where the input steps, onset, rise);
* :mod:`._step`: the paper's step model, eq. 2-3 (:data:`STEP`);
* :mod:`._output_error`: eq. 1 simulated over any input (:data:`OUTPUT_ERROR`);
* :mod:`._lm`: Levenberg-Marquardt for one small problem, and its covariance;
* :mod:`._solve`: the batched solver (float64 rounds in chunks of 128, every core);
* :mod:`._robust`: the Huber loss, optax L-BFGS, and the robust fit of a batch;
* :mod:`._fit`: :func:`fit_segments`, :class:`SegmentFit`, standard errors, warnings.

Choosing a reference model from the fits is control design: :mod:`segment._design`.
"""

from ._features import StepFeatures, noise_std, step_features, step_features_many
from ._fit import (
    LOSSES,
    MODELS,
    REL_STD_WARN,
    SegmentFit,
    fit_batch_size,
    fit_segments,
    get_model,
    identifiability_warnings,
)
from ._interface import (
    PHYSICAL,
    FitModel,
    PaddedSeries,
    Start,
    Variant,
    group_by_segment,
    pad_series,
    padded_samples,
)
from ._lm import LMResult, gauss_newton_covariance, levenberg_marquardt, residual_normal_equations
from ._output_error import OUTPUT_ERROR, OutputErrorData, delayed_input, simulate_output
from ._params import MAX_POLE_RATIO, delay_free, delay_from_free, fast_time_constant
from ._residuals import ljung_box, ljung_box_p, newey_west_covariance
from ._robust import huber_loss, minimize_huber, robust_scale
from ._solve import least_squares
from ._step import STEP, StepData
from ._step import initial_point as step_initial_point
from ._step import unpack as step_unpack

__all__ = [
    "LOSSES",
    "MAX_POLE_RATIO",
    "MODELS",
    "OUTPUT_ERROR",
    "PHYSICAL",
    "REL_STD_WARN",
    "STEP",
    "delay_free",
    "delay_from_free",
    "delayed_input",
    "fast_time_constant",
    "fit_batch_size",
    "fit_segments",
    "FitModel",
    "gauss_newton_covariance",
    "get_model",
    "group_by_segment",
    "huber_loss",
    "identifiability_warnings",
    "least_squares",
    "levenberg_marquardt",
    "ljung_box",
    "ljung_box_p",
    "LMResult",
    "minimize_huber",
    "newey_west_covariance",
    "noise_std",
    "OutputErrorData",
    "pad_series",
    "padded_samples",
    "PaddedSeries",
    "residual_normal_equations",
    "robust_scale",
    "SegmentFit",
    "simulate_output",
    "Start",
    "step_features",
    "step_features_many",
    "step_initial_point",
    "step_unpack",
    "StepData",
    "StepFeatures",
    "Variant",
]
