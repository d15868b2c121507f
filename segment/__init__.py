"""One soft bending segment: the paper's laws as pure JAX functions.

Reference model (eq. 6-8), MIT-rule MRAC (eq. 4-5, errata sign), inverse-dynamic
feedforward (eq. 9-10, horizon k) and the three controllers built from them.
System identification (:mod:`segment.sysid`: eq. 2-3 step fits and output-error
fits with standard errors), the choice of a reference model from its fits
(:mod:`segment._design`), the paper's numbers (:mod:`segment._paper`) and the shared
trace schema live here too. Everything is SI (seconds,
radians); see :mod:`segment._units` for the one place where the paper's degrees, duty percent and gamma are converted.
"""

from ._adaptive import (
    ERROR_RATE_FILTER_S,
    LAW_DEFAULTS,
    LAWS,
    AdaptiveGains,
    AdaptiveState,
    adaptive_duty,
    adaptive_update,
    law_gains,
)
from ._config_rules import CONFIG_BOUNDS, check_controller_config, reference_model_stable
from ._controller import (
    CONTROLLERS,
    HORIZON_TICKS_PAPER,
    ControllerOutput,
    ControllerParams,
    ControllerState,
    SegmentController,
    SegmentObs,
    adaptive_mrac,
    check_gains,
    controller_params,
    get_controller,
    inverse_dynamics,
    inverse_dynamics_mrac,
    mrac,
)
from ._fit_names import LOSSES, MODEL_NAMES
from ._laws import (
    ReferenceModelParams,
    ReferenceModelState,
    inverse_dynamics_uc,
    mit_rule_update,
    mrac_duty,
    reference_model_step,
    saturate_uc,
)
from ._model import (
    params_from_time_constants,
    step_coefficients,
    step_response,
    time_constants,
    zoh_matrices,
    zoh_matrices_closed_form,
)
from ._paper import (
    A1_IDENTIFIED,
    A1M_PAPER,
    A2_IDENTIFIED,
    A2M_PAPER,
    B_IDENTIFIED,
    BM_SINE_PAPER,
    BM_STEP_PAPER,
)
from ._trace import (
    COLUMNS,
    SegmentTrace,
    Series,
    TraceError,
    TraceWarning,
    check_trace,
    concat_traces,
    make_trace,
    read_trace,
    split_series,
    trim_torn_tail,
    write_trace,
)
from ._trace import MIN_SAMPLES as TRACE_MIN_SAMPLES
from ._units import (
    DEG_PER_RAD,
    DT_PAPER_S,
    DUTY_CENTER,
    DUTY_MAX,
    DUTY_MIN,
    GAMMA_PAPER_TO_SI,
    RECORD_HZ_PAPER,
    UC_LIMIT,
    deg_to_rad,
    duty_to_shifted,
    gamma_from_paper,
    gamma_to_paper,
    rad_to_deg,
    shifted_to_duty,
)
from ._validate import ParameterError

#: Identification and the reference-model choice made from its fits, imported on first use
#: (``segment.fit_segments``, ``from segment import SegmentFit``): they pull in optax and the
#: fit's models, which would lengthen every process start that never fits (a segment node, the
#: coordinator, a simulation).
_LAZY = {
    "MODELS": ".sysid",
    "REL_STD_WARN": ".sysid",
    "FitModel": ".sysid",
    "LMResult": ".sysid",
    "SegmentFit": ".sysid",
    "delayed_input": ".sysid",
    "fit_segments": ".sysid",
    "gauss_newton_covariance": ".sysid",
    "identifiability_warnings": ".sysid",
    "levenberg_marquardt": ".sysid",
    "simulate_output": ".sysid",
    "step_features": ".sysid",
    "step_features_many": ".sysid",
    "ReferenceRecommendation": "._design",
    "recommend_reference_model": "._design",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # later lookups skip this hook
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))

__all__ = [
    "ParameterError",
    "CONFIG_BOUNDS", "check_controller_config", "reference_model_stable",
    "A1M_PAPER",
    "A1_IDENTIFIED",
    "A2M_PAPER",
    "A2_IDENTIFIED",
    "BM_SINE_PAPER",
    "BM_STEP_PAPER",
    "B_IDENTIFIED",
    "COLUMNS",
    "TRACE_MIN_SAMPLES",
    "FitModel",
    "LMResult",
    "LOSSES",
    "MODELS",
    "MODEL_NAMES",
    "REL_STD_WARN",
    "ReferenceRecommendation",
    "SegmentFit",
    "SegmentTrace",
    "Series",
    "TraceError",
    "TraceWarning",
    "check_trace",
    "concat_traces",
    "delayed_input",
    "fit_segments",
    "gauss_newton_covariance",
    "identifiability_warnings",
    "levenberg_marquardt",
    "make_trace",
    "params_from_time_constants",
    "read_trace",
    "recommend_reference_model",
    "simulate_output",
    "split_series",
    "step_coefficients",
    "step_features",
    "step_features_many",
    "step_response",
    "time_constants",
    "trim_torn_tail",
    "write_trace",
    "zoh_matrices",
    "zoh_matrices_closed_form",
    "CONTROLLERS",
    "DEG_PER_RAD",
    "DT_PAPER_S",
    "DUTY_CENTER",
    "DUTY_MAX",
    "DUTY_MIN",
    "GAMMA_PAPER_TO_SI",
    "HORIZON_TICKS_PAPER",
    "RECORD_HZ_PAPER",
    "UC_LIMIT",
    "ControllerOutput",
    "AdaptiveGains",
    "AdaptiveState",
    "ERROR_RATE_FILTER_S",
    "LAWS",
    "LAW_DEFAULTS",
    "adaptive_duty",
    "adaptive_mrac",
    "check_gains",
    "adaptive_update",
    "law_gains",
    "ControllerParams",
    "ControllerState",
    "ReferenceModelParams",
    "ReferenceModelState",
    "SegmentController",
    "SegmentObs",
    "controller_params",
    "deg_to_rad",
    "duty_to_shifted",
    "gamma_from_paper",
    "gamma_to_paper",
    "get_controller",
    "inverse_dynamics",
    "inverse_dynamics_mrac",
    "inverse_dynamics_uc",
    "mit_rule_update",
    "mrac",
    "mrac_duty",
    "rad_to_deg",
    "reference_model_step",
    "saturate_uc",
    "shifted_to_duty",
]
