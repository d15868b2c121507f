"""One soft bending segment: the paper's laws as pure JAX functions.

Reference model (eq. 6-8), MIT-rule MRAC (eq. 4-5, errata sign), inverse-dynamic
feedforward (eq. 9-10, horizon k) and the three controllers built from them.
Everything is SI (seconds, radians); see :mod:`segment._units` for the one place
where the paper's degrees, duty percent and gamma are converted.
"""

from ._controller import (
    CONTROLLERS,
    HORIZON_TICKS_PAPER,
    ControllerOutput,
    ControllerParams,
    ControllerState,
    SegmentController,
    SegmentObs,
    controller_params,
    get_controller,
    inverse_dynamics,
    inverse_dynamics_mrac,
    mrac,
)
from ._laws import (
    ReferenceModelParams,
    ReferenceModelState,
    inverse_dynamics_uc,
    mit_rule_update,
    mrac_duty,
    reference_model_step,
    saturate_uc,
)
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

__all__ = [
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
