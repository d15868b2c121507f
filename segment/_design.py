"""Control design from identified segments: a reference model every segment can follow."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ._paper import A1M_PAPER, A2M_PAPER
from ._units import DEG_PER_RAD, UC_LIMIT
from .sysid import SegmentFit

#: Fraction of the weakest segment's full-scale angle the model may demand (headroom for theta).
BM_HEADROOM = 0.8
#: b_m is rounded down to a multiple of this [rad/(s^2 duty unit)].
BM_STEP = 5.0
#: A segment whose tau1 exceeds the model's by this factor cannot be made to follow it by a gain.
SLOW_SEGMENT_FACTOR = 1.5


class ReferenceRecommendation(NamedTuple):
    """A reference model every fitted segment can follow (a1m [1/s^2], a2m [1/s], bm).

    ``bm`` is NaN when no model can be recommended (``reasons`` says why); never <= 0.
    """

    a1m: float
    a2m: float
    bm: float
    limiting_segment: int
    reasons: tuple

    def to_json(self) -> dict:
        return {"a1m": self.a1m, "a2m": self.a2m, "bm": self.bm, "limiting_segment": self.limiting_segment,
                "reasons": list(self.reasons)}


def recommend_reference_model(fits: Sequence[SegmentFit], a1m: float = A1M_PAPER, a2m: float = A2M_PAPER,
                              headroom: float = BM_HEADROOM) -> ReferenceRecommendation:
    """Choose ``b_m`` so that every segment can follow the model at full nominal input.

    The model's steady angle at ``u_c = 30`` is ``b_m 30 / a1m``; segment ``i`` reaches
    at most ``K_i 30`` with ``K_i = min(b, b_neg) / a1`` (its weaker chamber) at the
    duty clamp, i.e. theta = 1. ``b_m = headroom * a1m * min_i K_i`` (rounded down to
    a multiple of 5) leaves theta room to adapt; a model demanding more makes theta
    run to its bound on the weakest segment (the paper's reason for b_m = 80). The
    poles stay the paper's (a1m = 4000, a2m = 460) unless given: the MIT rule adapts a
    gain, not the poles, so the model's slow pole must not be much faster than the
    slowest segment's, and this is checked.
    """
    if not fits:
        raise ValueError("no fitted segments to recommend a reference model for")
    gains = [min(f.dc_gain, f.dc_gain_neg) for f in fits]
    weakest = int(np.argmin(gains))
    bm = float(np.floor(headroom * a1m * gains[weakest] / BM_STEP) * BM_STEP)
    if not bm > 0.0:  # also NaN
        why = (f"segment {fits[weakest].segment}'s DC gain is {gains[weakest]:.3g} rad/duty, so a model it can "
               f"follow would need b_m = {headroom * a1m * gains[weakest]:.3g}, below the smallest step of "
               f"{BM_STEP:g}: no reference model can be recommended; check that segment's data and fit")
        return ReferenceRecommendation(a1m, a2m, float("nan"), fits[weakest].segment, (why,))
    tau_model = float(2.0 / (a2m - np.sqrt(a2m**2 - 4.0 * a1m))) if a2m**2 > 4 * a1m else float("nan")
    reach_deg = gains[weakest] * UC_LIMIT * DEG_PER_RAD
    reasons = [
        f"segment {fits[weakest].segment} is the weakest: DC gain {gains[weakest]:.4g} rad/duty "
        f"({'weaker chamber, ' if fits[weakest].asymmetric else ''}full scale {reach_deg:.3g} deg at u = {UC_LIMIT:g})",
        f"b_m = {bm:g} puts the model's full scale at {bm * UC_LIMIT / a1m * DEG_PER_RAD:.3g} deg, "
        f"{headroom:.0%} of that segment's, so theta can adapt without running into the duty clamp",
    ]
    slow = [f for f in fits
            if np.isfinite(f.tau1) and np.isfinite(tau_model) and f.tau1 > SLOW_SEGMENT_FACTOR * tau_model]
    if slow:
        reasons.append(f"warning: segment(s) {', '.join(str(f.segment) for f in slow)} are more than "
                       f"{SLOW_SEGMENT_FACTOR:g}x slower (tau1) than the model ({tau_model * 1e3:.3g} ms); MRAC adapts "
                       f"a gain, not poles: lower a1m, a2m")
    return ReferenceRecommendation(a1m, a2m, bm, fits[weakest].segment, tuple(reasons))
