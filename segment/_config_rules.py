"""The rules a segment's controller settings satisfy, wherever they are set.

Settings reach a segment two ways: a tentacle description (read before anything runs) and
a node's runtime config write (a frame on ``.../config``). Both are checked here, by
:func:`check_controller_config`, so a setting one refuses the other refuses too:

* each value finite and within :data:`CONFIG_BOUNDS` (the ranges a config frame may
  carry; ``gamma`` in SI, 1/(rad^2 s), or ``gamma_paper`` in the paper's 1/(deg^2 s));
* ``split`` (the adaptive law's, :class:`segment.AdaptiveGains`) 0 or 1;
* ``theta_min <= theta_max`` and ``duty_min < duty_max``;
* the reference model (eq. 6-8) stable at the tick ``dt``: :func:`reference_model_stable`.

:func:`segment.controller_params` then checks what only the loop's params need (the duty
centre between the duty bounds, ``theta_init`` within the theta bounds, float32 range).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from ._units import GAMMA_PAPER_TO_SI
from ._validate import ParameterError

#: Per setting ``(low, high, low is inclusive)``; ``high`` is always inclusive. Units: gamma
#: 1/(rad^2 s), a1m 1/s^2, a2m 1/s, bm 1/s^2 per duty unit, hold_s s, uc_limit duty units,
#: duty_min/duty_max %, theta_min/theta_max [-] (the MRAC gain), then the adaptive law's gains
#: (:class:`segment.AdaptiveGains`, wire format v3): gamma_bias [duty units/(rad s)] and
#: gamma_lyapunov [1/(rad s duty unit)] up to 1e5 like gamma (200 and 1e5 times their laws'
#: defaults), normalization [1/rad^2] up to 1e5 (the MIT increment then halved at |x_m| =
#: 3 mrad), sigma [1/s] up to 1000 (sigma dt = 1 at the paper's 1 kHz: theta back at theta_init
#: in one tick; beyond, the leakage overshoots it), split in [0, 1] and 0 or 1 exactly, and
#: bias_limit [duty units] up to 50 (the bias then spans the whole 0-100 % duty about its 50 %
#: centre). These are the ranges of a config frame: ``transport.CONFIG_BOUNDS`` holds the same
#: numbers (segment may not import transport, so the numbers live here as well).
CONFIG_BOUNDS = {
    "gamma": (0.0, 1e5, True), "a1m": (0.0, 1e7, False), "a2m": (0.0, 1e5, False), "bm": (0.0, 1e5, False),
    "hold_s": (0.0, 10.0, True), "uc_limit": (0.0, 50.0, False), "duty_min": (0.0, 100.0, True),
    "duty_max": (0.0, 100.0, True), "theta_min": (-100.0, 100.0, True), "theta_max": (-100.0, 100.0, True),
    "gamma_bias": (0.0, 1e5, True), "gamma_lyapunov": (0.0, 1e5, True), "normalization": (0.0, 1e5, True),
    "sigma": (0.0, 1000.0, True), "split": (0.0, 1.0, True), "bias_limit": (0.0, 50.0, True),
}


def reference_model_stable(a1m: float, a2m: float, dt: float) -> bool:
    """Whether the reference model's discrete step (eq. 7-8, constant acceleration over a
    tick of ``dt`` [s]) is stable: the eigenvalues of

        [[1 - a1m dt^2/2, dt - a2m dt^2/2], [-a1m dt, 1 - a2m dt]]

    strictly inside the unit circle. For that 2 x 2 matrix (trace ``2 - a2m dt - a1m dt^2/2``,
    determinant ``1 - a2m dt + a1m dt^2/2``) Jury's test reduces to ``a1m > 0`` and
    ``a1m dt / 2 < a2m < 2 / dt``: too stiff a model for its damping (a1m = 4e6 with the
    paper's a2m = 460 at 1 kHz) or too damped a one (a2m >= 2000 at 1 kHz) diverges.
    """
    return a1m > 0.0 and 0.5 * a1m * dt < a2m < 2.0 / dt


def _bounded(name: str, value: float, low: float, high: float, inclusive: bool, scale: float = 1.0) -> None:
    if not math.isfinite(value):
        raise ParameterError(name, f"{name} must be finite, got {value!r}")
    above = value >= low / scale if inclusive else value > low / scale
    if not above or value > high / scale:
        raise ParameterError(name, f"{name} = {value:g} is outside {'[' if inclusive else '('}{low / scale:g}, "
                                   f"{high / scale:g}]")


def check_controller_config(values: Mapping[str, float], dt: float) -> None:
    """Raise :class:`segment.ParameterError` (a ``ValueError``) naming the first setting of
    ``values`` that breaks a rule of this module; settings not given are not checked.

    Args:
        values: any of the :data:`CONFIG_BOUNDS` names (``gamma`` in SI) or ``gamma_paper``
            (the paper's gain, 1/(deg^2 s)), as floats.
        dt: the segment's tick [s] (the paper's 1 ms), at which the reference model must be stable.

    Example:

    >>> import segment
    >>> segment.check_controller_config({"a1m": 4000.0, "a2m": 460.0}, 1e-3)  # the paper's model
    >>> segment.check_controller_config({"a1m": 4e6, "a2m": 460.0}, 1e-3)
    Traceback (most recent call last):
    ...
    segment.ParameterError: a1m = 4e+06, a2m = 460: the reference model is unstable at dt = 0.001 s (its step, \
eq. 7-8, needs a1m dt/2 < a2m < 2/dt: here a1m < 920000 and a2m < 2000)
    """
    for name, value in values.items():
        if name == "gamma_paper":  # the same bound on the gain, in the units the user wrote
            _bounded(name, float(value), *CONFIG_BOUNDS["gamma"], scale=GAMMA_PAPER_TO_SI)
        elif name in CONFIG_BOUNDS:
            _bounded(name, float(value), *CONFIG_BOUNDS[name])
    if "split" in values and float(values["split"]) not in (0.0, 1.0):
        raise ParameterError("split", f"split must be 0 (one gain) or 1 (a gain per sign of u_c), got "
                                      f"{float(values['split']):g}")
    if "theta_min" in values and "theta_max" in values and values["theta_min"] > values["theta_max"]:
        raise ParameterError("theta_max", f"theta_max = {values['theta_max']:g} is below theta_min = "
                                          f"{values['theta_min']:g}")
    if "duty_min" in values and "duty_max" in values and values["duty_min"] >= values["duty_max"]:
        raise ParameterError("duty_max", f"duty_max = {values['duty_max']:g} % must exceed duty_min = "
                                         f"{values['duty_min']:g} %")
    if not (math.isfinite(dt) and dt > 0):
        raise ParameterError("dt", f"dt must be a finite time > 0 [s], got {dt!r}")
    if "a1m" in values and "a2m" in values:
        a1m, a2m = float(values["a1m"]), float(values["a2m"])
        if not reference_model_stable(a1m, a2m, dt):
            # the name of the coefficient to change: a1m if lowering it alone can restore stability
            name = "a1m" if a2m < 2.0 / dt else "a2m"
            raise ParameterError(name, f"a1m = {a1m:g}, a2m = {a2m:g}: the reference model is unstable at dt = "
                                       f"{dt:g} s (its step, eq. 7-8, needs a1m dt/2 < a2m < 2/dt: here a1m < "
                                       f"{2.0 * a2m / dt:g} and a2m < {2.0 / dt:g})")
