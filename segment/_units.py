"""Units and the paper's conventions, converted in one place.

Inside the code everything is SI: seconds, radians, radians per second. The paper
speaks in three other units, and this module is the only place they are converted:

* Angles in degrees (figures, step targets, RMS errors): :func:`deg_to_rad`,
  :func:`rad_to_deg`.
* Valve duty cycle in percent, and the paper's *shifted* input
  ``u = duty - 50`` in [-30, 30] (Sec. III). The plant gain ``b`` and the
  reference-model gain ``b_m`` multiply the shifted input, so they are in
  rad / (s^2 * duty-percent).
* The MIT-rule adaptation gain. Eq. (5) only reproduces Fig. 4 when the error and
  the model angle are in degrees (errata section 2), so the paper's gamma has units
  1 / (deg^2 s). In radians the same law needs ``gamma_si = gamma_paper * (180/pi)^2``
  (about 3283 x), in 1 / (rad^2 s): :func:`gamma_from_paper`.
"""

from __future__ import annotations

import math

#: Degrees per radian, exact.
DEG_PER_RAD = 180.0 / math.pi
#: Paper gamma [1/(deg^2 s)] to SI gamma [1/(rad^2 s)]: (180/pi)^2.
GAMMA_PAPER_TO_SI = DEG_PER_RAD**2

#: Control loop period of the paper, 1 kHz [s].
DT_PAPER_S = 1e-3
#: Duty cycle at which both antagonistic valves are open half the time [%].
DUTY_CENTER = 50.0
#: Valves saturate outside 20..80 % duty (Sec. II); duty is clamped there.
DUTY_MIN = 20.0
DUTY_MAX = 80.0
#: Bound on the nominal input u_c, in shifted duty units (Sec. IV).
UC_LIMIT = 30.0
#: Telemetry rate of the paper's logger [Hz] (Sec. VI).
RECORD_HZ_PAPER = 40.0


def deg_to_rad(angle_deg):
    """Degrees to radians; works on floats and arrays."""
    return angle_deg / DEG_PER_RAD


def rad_to_deg(angle_rad):
    """Radians to degrees; works on floats and arrays."""
    return angle_rad * DEG_PER_RAD


def gamma_from_paper(gamma_paper):
    """Paper MIT-rule gain [1/(deg^2 s)] -> SI gain [1/(rad^2 s)].

    ``gamma_si = gamma_paper * (180/pi)^2``. The paper's 0.005, 0.01, 0.02 become
    about 16.4, 32.8, 65.7 in SI.
    """
    return gamma_paper * GAMMA_PAPER_TO_SI


def gamma_to_paper(gamma_si):
    """Inverse of :func:`gamma_from_paper`."""
    return gamma_si / GAMMA_PAPER_TO_SI


def duty_to_shifted(duty_percent):
    """Duty [%] -> the paper's shifted input ``u = duty - 50`` [duty units]."""
    return duty_percent - DUTY_CENTER


def shifted_to_duty(u_shifted):
    """Shifted input [duty units] -> duty [%]."""
    return u_shifted + DUTY_CENTER
