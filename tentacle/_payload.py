"""The coordinator's tip-payload estimate: the two-channel feedforward corrected by telemetry.

The two-channel plan (:func:`tentacle.two_channel_setpoints`) is made for the described tip
payload ``m_p``. A payload that changes (a gripped object) leaves a gravity and inertia moment
the plan does not carry; each segment's bias (``theta0``) integrates its own share of it, but
that share moves with the pose along the path, so a per-segment integrator lags it. The
payload is one number behind all of them, and the plan's inverse dynamics are linear in it
(the lumped model's tip mass: :func:`tentacle.geometry`), so the coordinator estimates the
payload beyond the described one, ``dm`` [kg], from the segments' tracking errors, and adds its
share to every segment's u_ff::

    u_ff,i(c) = u_ff,i(c; m_p) + dm_hat(c) s_i(c)                      (the correction)
    s_i(c)    = (u_ff,i(c; m_p + delta) - u_ff,i(c; m_p)) / delta     [duty units/kg]
    phi_i(c)  = (b_i / a1_i) s_i(c)                                   [rad/kg]
    dm_hat'   = gamma_p sum_i w_i(c) e_i,   w_i = phi_i / (alpha + sum_j phi_j^2)   (normalized gradient)

with ``e_i = x_m,i - x_i`` the tracking error each segment reports in its telemetry (the MIT
rule's error, every tick), ``b_i / a1_i`` the segment's static gain as described (the angle a
duty unit holds), ``delta`` :func:`payload_step_kg`, ``alpha`` :data:`NORMALIZATION_SHARE` of the
path's mean ``sum phi^2`` (the update stays bounded at poses where the payload moves no
joint) and ``dm_hat`` kept within ``[-m_p, MAX_PAYLOAD_KG - m_p]``. ``gamma_p`` [1/s] is the
description's ``payload_gain_per_s`` (0: off): with the regressor right, a payload error decays
as ``exp(-gamma_p t)``. The update is linear in the errors, so it splits per segment and per
sample: the deployed coordinator adds each telemetry sample's share as it arrives
(:class:`PayloadObserver`); the simulated one (:func:`tentacle.tentacle_rollout`) every tick, the
correction applied one coordinator update late (telemetry comes in 10-tick batches).

This is a Slotine-Li style adaptive feedforward on one physical parameter: it corrects only
what a payload explains. What else the model misses (the arc's mass, identification error)
moves the estimate too; it is bounded, and what it absorbs is the part that looks like a payload.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from segment.internal import ParameterError

from ._chain import model_geometry
from ._description_checks import MAX_PAYLOAD_GAIN_PER_S, MAX_PAYLOAD_KG
from ._feedforward import two_channel_setpoints

#: ``gamma_p`` [1/s] where a command offers the estimate by default (``tentacle experiment compare``'s
#: coupled rows): measured on 8 held-out tentacles (docs/benchmarks.md, 2026-12-25).
PAYLOAD_GAIN_DEFAULT = 2.0
#: ``alpha`` as a share of the path's mean ``sum_i phi_i^2`` (module docstring).
NORMALIZATION_SHARE = 0.1
#: The least payload step the sensitivity is taken over [kg] (a payload-free tentacle's).
MIN_PAYLOAD_STEP_KG = 0.005


class PayloadAdaptation(NamedTuple):
    """What the coordinator's payload estimate reads (module docstring); float32, rows first.

    Attributes:
        sensitivity: ``s``, ``(T_c, S)`` or ``(T_c, S, B)`` [duty units/kg].
        weights: ``w``, shaped as ``sensitivity`` [kg/rad].
        gain: ``gamma_p`` [1/s], scalar or ``(B,)``.
        low, high: the bounds of ``dm_hat`` [kg], scalars or ``(B,)``.
    """

    sensitivity: np.ndarray
    weights: np.ndarray
    gain: np.ndarray
    low: np.ndarray
    high: np.ndarray


def payload_step_kg(tip_payload_kg: float) -> float:
    """``delta`` [kg]: the described payload (the change the estimate is for: a payload that
    doubles), at least :data:`MIN_PAYLOAD_STEP_KG`."""
    return max(float(tip_payload_kg), MIN_PAYLOAD_STEP_KG)


def payload_adaptation(tentacle, x_d, every: int, dt: float, gain=None) -> PayloadAdaptation:
    """The payload estimate's inputs for ``tentacle`` (its model, plants and reference models, as
    the coordinator plans on them) along ``x_d`` ``(T_c, S)`` [rad]; ``gain``: ``gamma_p`` [1/s]
    (default: the description's ``payload_gain_per_s``). NumPy, about twice a plan's time."""
    reference, plants = tentacle.controllers.model, tentacle.plants
    step = payload_step_kg(tentacle.tip_payload_kg)
    heavier = tentacle._replace(tip_payload_kg=tentacle.tip_payload_kg + step)
    u_ff = [two_channel_setpoints(reference, model_geometry(t), plants, x_d, every, dt)[1].astype(float)
            for t in (tentacle, heavier)]
    sensitivity = (u_ff[1] - u_ff[0]) / step
    phi = (np.asarray(plants.b, float) / np.asarray(plants.a1, float)) * sensitivity
    power = np.sum(phi * phi, axis=1, keepdims=True)
    alpha = NORMALIZATION_SHARE * max(float(np.mean(power)), 1e-12)
    gain = tentacle.payload_gain_per_s if gain is None else gain
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return PayloadAdaptation(f32(sensitivity), f32(phi / (alpha + power)), f32(gain), f32(-tentacle.tip_payload_kg),
                             f32(MAX_PAYLOAD_KG - tentacle.tip_payload_kg))


def payload_increment(weights, error, gain, dt):
    """``gamma_p dt sum_i w_i e_i`` [kg]: one tick's change of ``dm_hat`` from the errors ``e``
    [rad] (``(S,)`` or ``(S, B)``, with ``weights`` the row's ``w``, shaped alike). NumPy or JAX."""
    return gain * dt * (weights * error).sum(axis=0)


class PayloadObserver:
    """The deployed coordinator's ``dm_hat`` (host NumPy): telemetry samples :meth:`add` in,
    :meth:`correction` of each update out. ``adaptation``: :func:`payload_adaptation` ``(T_c, S)``."""

    def __init__(self, adaptation: PayloadAdaptation, dt: float):
        self.adaptation = adaptation
        self.dt = float(dt)
        self.estimate_kg = 0.0
        self.samples = 0

    def add(self, segment_id: int, rows, error) -> None:
        """Segment ``segment_id``'s samples: plan rows ``rows`` ``(n,)`` (where the plan was when
        each ran) and errors ``x_m - x`` ``(n,)`` [rad]; non-finite errors are skipped."""
        a = self.adaptation
        error = np.asarray(error, float)
        keep = np.isfinite(error)
        rows = np.clip(np.asarray(rows, int)[keep], 0, a.weights.shape[0] - 1)
        step = float(a.gain) * self.dt * float(np.sum(a.weights[rows, segment_id] * error[keep]))
        self.estimate_kg = float(np.clip(self.estimate_kg + step, float(a.low), float(a.high)))
        self.samples += int(keep.sum())

    def correction(self, row: int) -> np.ndarray:
        """``dm_hat s(row)`` [duty units], ``(S,)``: what update ``row`` adds to u_ff."""
        return (self.estimate_kg * self.adaptation.sensitivity[row]).astype(np.float32)


def payload_observer(tentacle, x_d, every: int, dt: float, feedforward: str) -> PayloadObserver | None:
    """The deployed coordinator's :class:`PayloadObserver` along ``x_d`` ``(T_c, S)``, or None where
    the plan has no second channel (``feedforward`` other than ``two-channel``) or the
    description's ``payload_gain_per_s`` is 0."""
    if feedforward != "two-channel" or tentacle.payload_gain_per_s <= 0.0:
        return None
    return PayloadObserver(payload_adaptation(tentacle, x_d, every, dt), dt)


def check_payload_gain(payload_gain, feedforward: str = "two-channel") -> float:
    """``payload_gain`` [1/s] as a float in ``[0, MAX_PAYLOAD_GAIN_PER_S]``; above 0 it needs
    ``feedforward`` ``two-channel`` (the estimate corrects the second channel). A
    ``ParameterError`` names ``payload_gain`` otherwise."""
    value = float(payload_gain)
    if not (math.isfinite(value) and 0.0 <= value <= MAX_PAYLOAD_GAIN_PER_S):
        raise ParameterError("payload_gain", f"payload_gain must lie in [0, {MAX_PAYLOAD_GAIN_PER_S:g}] 1/s, "
                                             f"got {payload_gain!r}")
    if value > 0.0 and feedforward != "two-channel":
        raise ParameterError("payload_gain", "payload_gain above 0 runs the payload estimate, which corrects the "
                                             f"second channel: it needs the two-channel feedforward, got {feedforward!r}")
    return value
