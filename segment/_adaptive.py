"""Adaptive laws beyond the paper's MIT rule, for one segment and one tick (JAX or NumPy).

The paper's segment (eq. 4-5) adapts one feedforward gain by the MIT rule. Sec. VII and Fig. 4
name the rule's limits; each law here answers one, and all are settings of one update
(:func:`adaptive_update`), so that one batch runs a different law per segment with traced
gains (no recompile), and the C firmware (``seg_ctrl.c``) implements the same family once:

=============  ===========================================  ===========================================
law            what it changes                              the flaw it answers (source)
=============  ===========================================  ===========================================
``mit``        nothing: eq. (5), the errata's sign           the paper's law
``mit-bias``   ``theta0' = gamma_bias e``; duty adds theta0  a bias at 50 % duty, where the MIT
                                                             update ``~ x_m`` vanishes (Sec. VII)
``normalized`` MIT increment ``/ (1 + normalization x_m^2)`` a high gamma over-fits a half-cycle
                                                             (Fig. 4); Astrom & Wittenmark (1995),
                                                             eq. 5.13, with ``alpha = 1/normalization``
``lyapunov``   ``theta' = gamma_lyapunov (e + e'/a2m) u_c``  the MIT rule's stability is not assured
                                                             at high gain; Lyapunov redesign
                                                             (Astrom & Wittenmark 1995, Sec. 5.4)
``sigma``      ``- sigma (theta - theta_init)`` leakage      theta drifts while the actuator cannot
                                                             follow b_m (the moment limit); Ioannou
                                                             & Kokotovic (1983), sigma-modification
``split``      one gain for ``u_c >= 0``, one for ``u_c<0``  asymmetric chambers sharing one gain
=============  ===========================================  ===========================================

Per tick, with ``e = x_m(n) - x(n)`` [rad] (the errata's sign) and everything else at tick n::

    r    = x_rate + c_f ((x(n) - x(n-1)) / dt - x_rate),   c_f = dt / (ERROR_RATE_FILTER_S + dt)
    e'   = v_m(n) - r                                       (the plant's rate, low-passed)
    inc  = gamma e x_m dt / (1 + normalization x_m^2) + gamma_lyapunov (e + e' / a2m) u_c dt
    theta_pos = clip(theta_pos + [split = 0 or u_c >= 0] inc - sigma (theta_pos - theta_init) dt,
                     theta_min, theta_max)                   (the clip is the projection)
    theta_neg = the same with [split = 0 or u_c < 0]
    theta0    = clip(theta0 + gamma_bias e dt - sigma theta0 dt, -bias_limit, bias_limit)
    duty = clip((u_c theta_act + duty_center) + (theta0 + u_ff), duty_min, duty_max),
           theta_act = theta_pos if u_c >= 0 else theta_neg          (eq. 4 with a bias and u_ff)

``u_ff`` [duty units] is the coordinator's second channel (:func:`tentacle.two_channel_setpoints`):
an input the reference model does not see. With every extra gain 0, ``split = 0`` and ``u_ff = 0``
the update is eq. (5) to the bit (theta_neg equals theta_pos, ``+ 0.0`` and ``/ 1.0`` are exact),
which a test proves against :func:`segment.mit_rule_update`.

The Lyapunov rule: for a plant with the model's a1m, a2m and gain b, the error ``e`` obeys
``e'' + a2m e' + a1m e = -b (theta - b_m / b) u_c``; with ``V = eps' P eps + b theta~^2 / gamma``,
``eps = (e, e')``, ``A_m' P + P A_m = -diag(q, 0)`` gives ``B' P eps = q (e + e' / a2m) / (2 a1m)``
and ``V' = -q e^2 <= 0`` for ``theta' = gamma (B' P eps) u_c``; ``q / (2 a1m)`` is folded into
``gamma_lyapunov``. The rate ``e'`` is the model's ``v_m`` less the measured angle's differences,
low-passed with :data:`ERROR_RATE_FILTER_S` (raw differences carry the sensor noise times 1/dt).

Non-finite guards: a non-finite x (sensor fault) adds no increment to any gain (the leakage goes
on: it needs no measurement), leaves ``x_rate`` unchanged and ``x(n-1)`` at the last finite
reading; with ``sigma = 0`` the gains keep their values, as :func:`segment.mit_rule_update` does.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ._laws import array_namespace

#: The low-pass time constant of the measured rate in the Lyapunov law's error rate [s]: 5 ticks
#: at 1 kHz, enough to take the sensor noise (4-7 mrad, i.e. 4-7 rad/s as raw differences) down
#: by about 3x while lagging the plant's 30 ms slow pole little. The firmware's
#: ``SEG_ERROR_RATE_FILTER_S`` is the same number (a test compares them).
ERROR_RATE_FILTER_S = 0.005

#: The named laws, each a setting of :class:`AdaptiveGains` beyond the MIT gain (see the module
#: docstring); :func:`law_gains` gives their default values.
LAWS = ("mit", "mit-bias", "normalized", "lyapunov", "sigma", "split", "combined")

#: Default gains per law, chosen on the shipped tentacle's figure-eight (two-channel feedforward,
#: distributed-mass plant; ``tentacle tune`` fits them per segment). ``gamma_bias`` [duty units/(rad
#: s)]: 0.01 rad of error moves the bias by 0.5 duty units in 1 s (500 went unstable through the
#: dead time, 20-100 gave 5.5-6.8 mm tip RMS); ``normalization`` [1/rad^2]: halves the MIT increment
#: at |x_m| = 0.5 rad; ``gamma_lyapunov`` [1/(rad s duty unit)]: 0.2 (1.0 went unstable, 0.05 adapted
#: slowly); ``sigma`` [1/s]: a 10 s memory; ``bias_limit`` [duty units]: a fifth of the 30
#: duty units of authority either side. ``combined`` is bias + normalized + sigma + split.
LAW_DEFAULTS = {
    "mit": {},
    "mit-bias": {"gamma_bias": 50.0},
    "normalized": {"normalization": 4.0},
    "lyapunov": {"gamma_lyapunov": 0.2, "gamma": 0.0},
    "sigma": {"sigma": 0.1},
    "split": {"split": 1.0},
    "combined": {"gamma_bias": 50.0, "normalization": 4.0, "sigma": 0.1, "split": 1.0},
}
BIAS_LIMIT_DEFAULT = 6.0


class AdaptiveGains(NamedTuple):
    """The extra gains of the law family (scalars for one segment, ``(N,)`` batched); all 0 is eq. (5).

    Attributes:
        gamma_bias: bias adaptation gain [duty units/(rad s)], ``theta0' = gamma_bias e``.
        gamma_lyapunov: Lyapunov-rule gain [1/(rad s duty unit)].
        normalization: MIT-increment normalization [1/rad^2] (``1 / alpha`` of the normalized rule).
        sigma: leakage rate [1/s] of theta toward theta_init and of theta0 toward 0.
        split: 1 for separate gains on ``u_c >= 0`` and ``u_c < 0``, 0 for one gain.
        bias_limit: bound on ``|theta0|`` [duty units] (the bias's projection).
    """

    gamma_bias: jnp.ndarray
    gamma_lyapunov: jnp.ndarray
    normalization: jnp.ndarray
    sigma: jnp.ndarray
    split: jnp.ndarray
    bias_limit: jnp.ndarray


class AdaptiveState(NamedTuple):
    """The law family's state beyond theta (``ControllerState.theta`` is the ``u_c >= 0`` gain).

    Attributes:
        theta_neg: the gain used while ``u_c < 0`` [-] (equal to theta unless ``split``).
        theta_bias: theta0, the adapted bias [duty units].
        x_prev: the last finite measured angle [rad] (0 before any).
        x_rate: the low-passed measured rate [rad/s].
    """

    theta_neg: jnp.ndarray
    theta_bias: jnp.ndarray
    x_prev: jnp.ndarray
    x_rate: jnp.ndarray


def law_gains(law: str = "mit", **overrides) -> dict:
    """The gains of a named law (:data:`LAWS`) as a dict of :class:`AdaptiveGains` field names
    (and ``gamma`` where the law sets it, e.g. ``lyapunov`` turns the MIT gain off), with
    ``overrides`` replacing defaults; ``ValueError`` for an unknown law or gain."""
    if law not in LAW_DEFAULTS:
        raise ValueError(f"unknown law {law!r}; choose one of {', '.join(LAWS)}")
    gains = dict(gamma_bias=0.0, gamma_lyapunov=0.0, normalization=0.0, sigma=0.0, split=0.0,
                 bias_limit=BIAS_LIMIT_DEFAULT)
    gains.update(LAW_DEFAULTS[law])
    unknown = sorted(set(overrides) - set(gains) - {"gamma"})
    if unknown:
        raise ValueError(f"unknown law gains {unknown}; known: {', '.join(sorted(gains))}")
    gains.update(overrides)
    return gains


def adaptive_init(theta):
    """:class:`AdaptiveState` at rest for the gains ``theta`` (theta_neg = theta, the rest 0)."""
    zero = theta * 0.0
    return AdaptiveState(theta, zero, zero, zero)


def adaptive_update(theta, state: AdaptiveState, gains: AdaptiveGains, x_measured, x_m, v_m, u_c, *, gamma,
                    theta_init, theta_min, theta_max, a2m, dt):
    """One tick of the law family (module docstring): ``(theta, AdaptiveState)`` at tick n.

    Args:
        theta: the ``u_c >= 0`` gain at n - 1 [-]; ``state``: the rest of the law's state.
        x_measured: x(n) [rad]; ``x_m``, ``v_m``: the reference model at n [rad, rad/s].
        u_c: this tick's nominal input [duty units]; ``gamma``: the MIT gain [1/(rad^2 s)].
        theta_init, theta_min, theta_max: the leakage's target and the projection [-].
        a2m: the reference model's damping [1/s]; ``dt``: tick [s].
    """
    xp = array_namespace(theta, x_measured, x_m, u_c, gamma, gains.gamma_bias)
    with np.errstate(invalid="ignore", over="ignore"):  # NumPy: a NaN reading is handled right here
        finite = xp.isfinite(x_measured)
        x = xp.where(finite, x_measured, state.x_prev)
        error = x_m - x
        rate = state.x_rate + (dt / (ERROR_RATE_FILTER_S + dt)) * ((x - state.x_prev) / dt - state.x_rate)
        increment = gamma * error * x_m * dt / (1.0 + gains.normalization * x_m * x_m)
        increment = increment + gains.gamma_lyapunov * (error + (v_m - rate) / a2m) * u_c * dt
        increment = xp.where(xp.isfinite(increment) & finite, increment, 0.0)
        bias_increment = xp.where(finite, gains.gamma_bias * error * dt, 0.0)
    positive = u_c >= 0.0
    shared = gains.split == 0.0
    theta_pos = theta + xp.where(shared | positive, increment, 0.0) - gains.sigma * (theta - theta_init) * dt
    theta_neg = (state.theta_neg + xp.where(shared | ~positive, increment, 0.0)
                 - gains.sigma * (state.theta_neg - theta_init) * dt)
    bias = state.theta_bias + bias_increment - gains.sigma * state.theta_bias * dt
    new_state = AdaptiveState(xp.clip(theta_neg, theta_min, theta_max),
                              xp.clip(bias, -gains.bias_limit, gains.bias_limit),
                              x, xp.where(finite, rate, state.x_rate))
    return xp.clip(theta_pos, theta_min, theta_max), new_state


def adaptive_duty(u_c, theta, state: AdaptiveState, u_ff, duty_center, duty_min, duty_max):
    """Duty [%]: ``clip((u_c theta_act + duty_center) + (theta0 + u_ff), duty_min, duty_max)``,
    ``theta_act`` the ``u_c >= 0`` gain ``theta`` or ``state.theta_neg``; eq. (4) with the bias
    and the coordinator's second channel. A non-finite sum falls back to ``duty_center``."""
    xp = array_namespace(u_c, theta, u_ff)
    gain = xp.where(u_c >= 0.0, theta, state.theta_neg)
    duty = (u_c * gain + duty_center) + (state.theta_bias + u_ff)
    duty = xp.where(xp.isfinite(duty), duty, duty_center)
    return xp.clip(duty, duty_min, duty_max)
