"""What every identification model provides, and the padded data all of them read.

A model is a NamedTuple of pure functions (as a controller is in
:mod:`segment._controller`, in optax's style), so the solver
(:mod:`segment.sysid._solve`) and the robust refinement never ask which model they
run: adding a model is one new module that builds a :class:`FitModel`.

Parameters ``z`` are unconstrained (P,) vectors; each model maps them to the
physical parameters named in :data:`PHYSICAL`. Data are NamedTuples whose leaves all
have the segment axis first; every model's data have the named fields ``x``
(measured angle [rad], ``(S, E, T)``) and ``mask`` (1 for a real sample, ``(S, E, T)``),
which is all the model-independent code reads.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from .._trace import Series

#: The physical parameters every model reports, in this order (``FitModel.physical``).
PHYSICAL = ("a1", "a2", "b", "b_neg", "delay_s", "tau1", "tau2", "dc_gain", "dc_gain_neg")
#: Samples per row of running sums (series are padded to a multiple of it).
LANES = 8
#: Series are padded to a multiple of 1/2**this of their length's power of two (see
#: :func:`padded_samples`).
SAMPLE_BUCKETS_LOG2 = 3
#: The tick assumed for padding experiments a segment does not have [s] (masked, never fitted).
PAD_DT_S = 1e-3


class Variant(NamedTuple):
    """Static model options: a separate negative-input gain; an estimated dead time."""

    asymmetric: bool
    delay: bool


class Start(NamedTuple):
    """A model's data for a batch and its initial point.

    Attributes:
        z0: initial unconstrained parameters, ``(S, P)``.
        data: the model's data NamedTuple (fields ``x`` and ``mask`` among them).
        aux: whatever the model keeps per segment for its result (step features, or ``None``).
    """

    z0: np.ndarray
    data: NamedTuple
    aux: object


class FitModel(NamedTuple):
    """An identification model: pure functions of one segment (``vmap``-ed by the solver).

    Attributes:
        name: the name users pick it by (``--model``).
        prepare: ``(groups, padded, variant) -> Start``: data and initial point of a batch.
        robust_start: ``(groups, padded, variant, start) -> z0``: the initial point of the
            outlier-robust fit (a model may re-read its features more cautiously).
        residual: ``(z, data, variant) -> (E*T,)``: masked model minus measurement [rad].
        normal_equations: ``(z, data, variant) -> (J^T J, J^T r, cost)`` of ``residual``.
        physical: ``(z, n_exp, variant) -> (len(PHYSICAL),)``: ``z`` in physical units.
        coefficients: ``(values, aux, i) -> (c0, c1, c2)``: eq. 2 coefficients [rad] of
            segment ``i``'s largest step, NaN where the model has no step.
    """

    name: str
    prepare: Callable
    robust_start: Callable
    residual: Callable
    normal_equations: Callable
    physical: Callable
    coefficients: Callable


class PaddedSeries(NamedTuple):
    """Series of S segments x E experiments x T samples in rectangular arrays.

    Attributes:
        t: time from each experiment's start [s], ``(S, E, T)``.
        u: input [duty units], ``(S, E, T)``.
        x: measured angle [rad], ``(S, E, T)``.
        mask: 1 for a real sample, 0 for padding, ``(S, E, T)``.
        dt: each experiment's tick [s], ``(S, E)``.
    """

    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    mask: np.ndarray
    dt: np.ndarray


def group_by_segment(series: Sequence[Series]) -> list[list[Series]]:
    """The series of each segment, segments in order of first appearance."""
    by_segment: dict[int, list[Series]] = {}
    for s in series:
        by_segment.setdefault(s.segment, []).append(s)
    return list(by_segment.values())


def padded_samples(n: int) -> int:
    """The padded length of a fit's series of ``n`` samples: ``n`` rounded up to a multiple of
    ``2**(floor(log2 n) - SAMPLE_BUCKETS_LOG2)`` (and of :data:`LANES`): at most 12.5 % more
    from 64 samples on.

    The fit's programs compile for this length, so traces whose lengths differ a little share
    them (the compilation cache serves the second fit): a ``tentacle demo`` of the same
    duration records a slightly different number of samples from run to run (its ticks run on
    wall time), and 4097 to 4608 samples all pad to 4608. 3000 samples pad to 3072.
    """
    step = max(LANES, 1 << max(0, int(n).bit_length() - 1 - SAMPLE_BUCKETS_LOG2))
    return -(-int(n) // step) * step


def pad_series(groups: list[list[Series]]) -> PaddedSeries:
    """Stack the series into (S, E, T) arrays, ``T = padded_samples(longest series)``. A
    segment with fewer experiments repeats its last ones, fully masked; a shorter series
    holds its last value, masked, and its time runs on at its own tick (shapes stay valid
    and the padding never counts)."""
    n_seg = len(groups)
    n_exp = max(len(g) for g in groups)
    n_t = padded_samples(max(s.t.size for g in groups for s in g))  # masked padding
    t = np.zeros((n_seg, n_exp, n_t))
    u = np.zeros_like(t)
    x = np.zeros_like(t)
    mask = np.zeros_like(t)
    dt = np.ones((n_seg, n_exp)) * PAD_DT_S
    # Fill all cells of one series length at once (usually there is one length).
    cells: dict[int, list[tuple[int, int, Series]]] = {}
    for i, group in enumerate(groups):
        for j in range(n_exp):
            s = group[j % len(group)]
            cells.setdefault(s.t.size, []).append((i, j, s))
    if len(cells) == 1 and n_t in cells and all(len(g) == n_exp for g in groups):
        # Every segment has every experiment, all of one length that needs no padding (a
        # length of its own bucket): the stacks are the arrays (``cells`` lists them in
        # (segment, experiment) order).
        items = cells[n_t]
        t = np.stack([s.t for _, _, s in items]).reshape(n_seg, n_exp, n_t)
        t -= t[..., :1]
        u = np.stack([s.u for _, _, s in items]).reshape(n_seg, n_exp, n_t)
        x = np.stack([s.x for _, _, s in items]).reshape(n_seg, n_exp, n_t)
        dt = np.array([s.dt for _, _, s in items], float).reshape(n_seg, n_exp)
        return PaddedSeries(t, u, x, np.ones_like(t), dt)
    for k, items in cells.items():
        rows = np.array([i for i, _, _ in items])
        cols = np.array([j for _, j, _ in items])
        step = np.array([s.dt for _, _, s in items])
        ts = np.stack([s.t for _, _, s in items])
        ts -= ts[:, :1]
        t[rows, cols, :k] = ts
        t[rows, cols, k:] = ts[:, -1:] + step[:, None] * np.arange(1, n_t - k + 1)
        for out, key in ((u, "u"), (x, "x")):
            values = np.stack([getattr(s, key) for _, _, s in items])
            out[rows, cols, :k] = values
            out[rows, cols, k:] = values[:, -1:]
        real = np.array([j < len(groups[i]) for i, j, _ in items])
        mask[rows, cols, :k] = real[:, None]
        dt[rows, cols] = step
    return PaddedSeries(t, u, x, mask, dt)
