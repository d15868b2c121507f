"""Step features: where the input steps, and the response's level, onset and rise.

They give the step model its data (when and how far each input steps) and its
initial point (final value, dead time, slow time constant), without a fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .._trace import Series, TraceError
from ._robust import MAD_TO_STD

#: Smallest input step [duty units] the step model accepts.
MIN_STEP = 1.0
#: Samples at rest before a step from which its noise level is estimated (fewer: the whole series).
MIN_REST_SAMPLES = 20
#: Running-median width [samples] of the despiked step features (robust fits).
DESPIKE_SAMPLES = 5
#: After the step the input must stay within max(this fraction of the step, STEP_FLAT_ABS) of its level.
STEP_FLAT_REL = 0.02
STEP_FLAT_ABS = 0.5
#: The final value is the mean over the last 1/FINAL_DIVISOR of the series.
FINAL_DIVISOR = 10
#: The response has started once it leaves the rest level by max(ONSET_NOISE x noise, ONSET_FRACTION x change).
ONSET_NOISE = 4.0
ONSET_FRACTION = 0.05
#: The slow time constant is the time from the onset to this fraction of the final change (1 - 1/e).
RISE_FRACTION = 0.632
#: Without a rise to RISE_FRACTION, tau1 starts at this fraction of the time after the step.
NO_RISE_FRACTION = 0.3
#: Smallest slow time constant an initial point takes [s].
MIN_TAU1_S = 1e-3


class StepFeatures(NamedTuple):
    """Features of one step response.

    Attributes:
        step_time: when the input steps, from the series' start [s].
        step_size: the input change [duty units].
        x_before: mean angle before the step [rad].
        c0: the final change of the angle [rad].
        delay: the dead time the onset suggests [s].
        tau1: the slow time constant the rise suggests [s].
    """

    step_time: float
    step_size: float
    x_before: float
    c0: float
    delay: float
    tau1: float


def noise_std(x) -> np.ndarray:
    """Robust white-noise level of series ``x`` (..., T) from their second differences
    (the median absolute value; second differences of white noise have variance 6 sigma^2)."""
    d2 = np.diff(x, 2, axis=-1)
    if d2.shape[-1] == 0:
        return np.zeros(x.shape[:-1])
    return MAD_TO_STD * np.median(np.abs(d2), axis=-1) / np.sqrt(6.0)


def step_features(s: Series) -> StepFeatures:
    """Features of one step response: where the input steps, and the response's shape.

    The step is the first sample whose input differs from the first by more than
    :data:`MIN_STEP`; the input must then stay constant (it is a step, not a signal).
    Onset: the first sample beyond ``max(4 noise, 5 % of the final change)``, the noise
    level from the second differences of the samples at rest before the step (of the
    whole series if there are fewer than :data:`MIN_REST_SAMPLES`); the slow time
    constant: from onset to 63 % of the final change.
    """
    return step_features_many([s])[0]


def _first(flags) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the index of the first true entry, and whether there is one."""
    return np.argmax(flags, axis=1), flags.any(axis=1)


def step_features_many(series: Sequence[Series], despike: bool = False) -> list[StepFeatures]:
    """:func:`step_features` of many series, vectorized over the series that have the
    same length and step at the same sample (usually all of them).

    ``despike``: read the response through a running median of :data:`DESPIKE_SAMPLES`
    samples first, so that isolated glitches cannot fake the onset or the rise.
    """
    out: list[StepFeatures | None] = [None] * len(series)
    by_length: dict[int, list[int]] = {}
    for i, s in enumerate(series):
        by_length.setdefault(s.t.size, []).append(i)
    for rows in by_length.values():
        u = np.stack([series[i].u for i in rows])
        k, moved = _first(np.abs(u - u[:, :1]) > MIN_STEP)
        for r in np.flatnonzero(~moved):
            s = series[rows[r]]
            raise TraceError(f"segment {s.segment}, experiment {s.experiment}: the input has no step (it never "
                             f"moves by more than {MIN_STEP} duty units); fit other inputs with model='output-error'")
        for step_at in np.unique(k):
            block = np.flatnonzero(k == step_at)
            picked = [series[rows[r]] for r in block]
            for r, f in zip(block, _step_features_block(picked, u[block], int(step_at), despike)):
                out[rows[r]] = f
    return out


def _despiked(x: np.ndarray) -> np.ndarray:
    half = DESPIKE_SAMPLES // 2
    padded = np.pad(x, ((0, 0), (half, half)), mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, DESPIKE_SAMPLES, axis=1), axis=-1)


def _step_features_block(series: list[Series], u: np.ndarray, k: int, despike: bool) -> list[StepFeatures]:
    """Features of series of one length whose input steps at sample ``k``; ``u`` (n, T)."""
    x = np.stack([s.x for s in series])
    if despike and x.shape[1] >= DESPIKE_SAMPLES:
        x = _despiked(x)
    dt = np.array([s.dt for s in series])
    n, n_t = u.shape
    after = u[:, k:]
    level = after[:, 0].copy()
    varying = np.flatnonzero(np.any(after != level[:, None], axis=1))
    if varying.size:  # a constant input needs no median
        level[varying] = np.median(after[varying], axis=1)
    spread = np.max(np.abs(after - level[:, None]), axis=1)
    for i in np.flatnonzero(spread > np.maximum(STEP_FLAT_REL * np.abs(level - u[:, 0]), STEP_FLAT_ABS)):
        s = series[i]
        raise TraceError(f"segment {s.segment}, experiment {s.experiment}: the input is not a single step (it keeps "
                         f"changing after t = {s.t[k]:.4g} s); fit it with model='output-error'")
    du = level - np.mean(u[:, :k], axis=1)
    x_before = np.mean(x[:, :k], axis=1)
    tail = max(n_t // FINAL_DIVISOR, 1)
    c0 = np.mean(x[:, -tail:], axis=1) - x_before
    rel = np.abs(x[:, k:] - x_before[:, None])
    # The noise from the samples at rest before the step when there are enough (cheap, and
    # free of the transient), else from the whole series.
    noise = noise_std(x[:, :k] if k >= MIN_REST_SAMPLES else x)
    onset_row, has_onset = _first(rel > np.maximum(ONSET_NOISE * noise, ONSET_FRACTION * np.abs(c0))[:, None])
    rise_row, has_rise = _first(rel >= RISE_FRACTION * np.abs(c0)[:, None])

    def since_step(rows):  # time from the step to sample k + rows[i] of series i
        return np.array([s.t[k + j] - s.t[k] for s, j in zip(series, rows)])

    onset = np.where(has_onset, since_step(onset_row), 0.0)
    rest = np.array([s.t[-1] - s.t[k] for s in series])
    rise = np.where(has_rise, since_step(rise_row), NO_RISE_FRACTION * rest)
    tau1 = np.maximum(np.maximum(rise - onset, 2.0 * dt), MIN_TAU1_S)
    # A first-order lag reaches 5 % after 0.05 tau1; the rest of the onset is dead time.
    delay = np.maximum(onset - ONSET_FRACTION * tau1 - dt, 0.0)
    return [StepFeatures(float(s.t[k] - s.t[0]), float(du[i]), float(x_before[i]), float(c0[i]),
                         float(delay[i]), float(tau1[i])) for i, s in enumerate(series)]


def features_by_segment(groups: list[list[Series]], despike: bool = False) -> list[list[StepFeatures]]:
    """:func:`step_features_many` of all experiments at once, regrouped per segment."""
    flat = iter(step_features_many([s for group in groups for s in group], despike=despike))
    return [[next(flat) for _ in group] for group in groups]
