"""One segment's controller: the three controllers the paper compares.

A controller is a pair of pure functions held in a NamedTuple (optax style)::

    state = controller.init(params)
    output, state = controller.step(params, state, obs)

``obs.reference`` is the nominal input u_c [duty units] for :func:`mrac`, and the
desired angle x_d [rad] for the two inverse-dynamics controllers. One call is one
tick of the 1 kHz loop; ``lax.scan`` it over time.

Shapes: with scalar parameters the step is one segment. Every law is elementwise,
so parameters of shape ``(N,)`` run N segments in one call; the only buffer, the
x_m history, is stored time-first, ``(k + 1,) + batch``, and the tick counter is
shared. ``jax.vmap`` over a single-segment step gives the same numbers (tests
prove it), but XLA on CPU lowers vmapped ring-buffer updates to scatters, which
measured about 15x slower than this row-update layout.

Per tick n, in this order (the same order as the firmware):

1. ``u_c(n)``: given (MRAC), or eq. (9)-(10) from ``x_m(n)``, ``v_m(n)``, ``x_m(n-k)``.
2. ``theta(n)``: MIT rule, eq. (5) with the errata's sign (skipped when open loop).
3. ``duty(n) = clip(u_c(n) theta(n) + 50, 20, 80)``: eq. (4).
4. the reference model advances to ``x_m(n+1)``: eq. (6)-(8).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _validate as v
from ._adaptive import AdaptiveGains, AdaptiveState, adaptive_duty, adaptive_init, adaptive_update, law_gains
from ._laws import (
    ReferenceModelParams,
    ReferenceModelState,
    inverse_dynamics_uc,
    mit_rule_update,
    mrac_duty,
    reference_model_step,
    saturate_uc,
)
from ._paper import A1M_PAPER, A2M_PAPER, BM_SINE_PAPER
from ._units import DT_PAPER_S, DUTY_CENTER, DUTY_MAX, DUTY_MIN, UC_LIMIT, gamma_from_paper

#: The paper's inverse-dynamics horizon: 10 ticks, i.e. 0.01 s at 1 kHz (Sec. VI-B).
HORIZON_TICKS_PAPER = 10


class ControllerParams(NamedTuple):
    """Traced parameters of one segment controller (scalars; ``(N,)`` when batched).

    Attributes:
        model: the reference model (eq. 6).
        gamma: MIT-rule gain in SI [1/(rad^2 s)]; build from the paper's value with
            :func:`segment.gamma_from_paper` or ``controller_params(gamma_paper=...)``.
        theta_init: adaptive gain at t = 0 [-]; 1 means "plant input = u_c".
        theta_min, theta_max: guard bounds on theta [-].
        duty_center, duty_min, duty_max: eq. (4) offset and valve clamp [%].
        dt_s: loop period [s].
        gains: the extra gains of the adaptive law family (:class:`segment.AdaptiveGains`, all 0
            for the paper's MIT rule); read only by the ``adaptive_mrac`` controllers.

    The inverse-dynamics horizon k is not here: it sizes a buffer, so it belongs to
    the controller itself (``inverse_dynamics_mrac(horizon_ticks=10)``).
    """

    model: ReferenceModelParams
    gamma: jnp.ndarray
    theta_init: jnp.ndarray
    theta_min: jnp.ndarray
    theta_max: jnp.ndarray
    duty_center: jnp.ndarray
    duty_min: jnp.ndarray
    duty_max: jnp.ndarray
    dt_s: jnp.ndarray
    gains: AdaptiveGains


class ControllerState(NamedTuple):
    """Caller-owned controller state.

    Attributes:
        model: reference model state at the current tick.
        theta: adaptive gain [-].
        xm_history: ring buffer of past x_m [rad], shape ``(k + 1,) + batch``;
            slot ``n % (k + 1)`` holds x_m(n). Empty (length 1) without inverse dynamics.
        tick: loop counter n (int32 scalar), shared by all segments of a batch.
        adaptive: the law family's state beyond theta (:class:`segment.AdaptiveState`);
            carried unchanged by the paper's controllers.
    """

    model: ReferenceModelState
    theta: jnp.ndarray
    xm_history: jnp.ndarray
    tick: jnp.ndarray
    adaptive: AdaptiveState


class SegmentObs(NamedTuple):
    """What the loop reads each tick: the reference, the measured angle x(n) [rad] and the
    coordinator's second channel u_ff [duty units], added to the duty past the reference model
    (read only by the ``adaptive_mrac`` controllers)."""

    reference: jnp.ndarray
    x_measured: jnp.ndarray
    feedforward: jnp.ndarray = 0.0


class ControllerOutput(NamedTuple):
    """What one tick produces: duty [%], u_c [duty units], x_m(n) [rad], theta(n) [-]."""

    duty: jnp.ndarray
    u_c: jnp.ndarray
    x_m: jnp.ndarray
    theta: jnp.ndarray


class SegmentController(NamedTuple):
    """A controller: ``init(params) -> state``, ``step(params, state, obs) -> (output, state)``.

    ``reference_kind`` says what ``obs.reference`` is: ``"u_c"`` [duty units] or
    ``"angle"`` [rad]. ``horizon_ticks`` is the inverse-dynamics horizon k (0 for MRAC
    alone).
    """

    name: str
    reference_kind: str
    horizon_ticks: int
    init: Callable[[ControllerParams], ControllerState]
    step: Callable[[ControllerParams, ControllerState, SegmentObs], tuple]


def _make_init(history_len: int):
    def init(params: ControllerParams) -> ControllerState:
        # The state has the batch shape of all parameters together (scalars are shared).
        batch = jnp.broadcast_shapes(*(jnp.shape(leaf) for leaf in jax.tree.leaves(params)))
        # The parameters' precision: float32 from controller_params (as the rollouts run), float64
        # where a caller differentiates in float64 (sims.closed_loop); never below float32.
        dtype = jnp.result_type(jnp.float32, *jax.tree.leaves(params))
        theta = jnp.broadcast_to(jnp.asarray(params.theta_init, dtype), batch)
        zero = jnp.zeros_like(theta)
        return ControllerState(
            model=ReferenceModelState(zero, zero),
            theta=theta,
            xm_history=jnp.zeros((history_len,) + jnp.shape(zero), dtype),
            tick=jnp.zeros((), jnp.int32),
            adaptive=adaptive_init(theta),
        )

    return init


def _make_step(horizon_ticks: int, adaptive: bool, family: bool = False):
    inverse_dynamics = horizon_ticks > 0
    ring = horizon_ticks + 1

    def step(params: ControllerParams, state: ControllerState, obs: SegmentObs):
        dt = params.dt_s
        t = state.tick.astype(jnp.float32) * dt
        x_m, v_m = state.model
        history = state.xm_history
        if inverse_dynamics:
            # Write x_m(n) first, then read x_m(n-k) from the next slot: with a ring of
            # k + 1 the two never alias, so XLA updates the buffer in place.
            history = lax.dynamic_update_index_in_dim(history, x_m, jnp.mod(state.tick, ring), 0)
            x_m_past = lax.dynamic_index_in_dim(history, jnp.mod(state.tick + 1, ring), 0, keepdims=False)
            u_c = inverse_dynamics_uc(params.model, obs.reference, x_m, v_m, x_m_past, horizon_ticks * dt)
        else:
            u_c = saturate_uc(obs.reference, params.model.uc_limit)
        extra = state.adaptive
        if family:
            theta, extra = adaptive_update(state.theta, extra, params.gains, obs.x_measured, x_m, v_m, u_c,
                                           gamma=params.gamma, theta_init=params.theta_init,
                                           theta_min=params.theta_min, theta_max=params.theta_max,
                                           a2m=params.model.a2m, dt=dt)
            duty = adaptive_duty(u_c, theta, extra, obs.feedforward, params.duty_center, params.duty_min,
                                 params.duty_max)
        else:
            if adaptive:
                theta = mit_rule_update(
                    state.theta, obs.x_measured, x_m, params.gamma, dt, params.theta_min, params.theta_max
                )
            else:
                theta = state.theta
            duty = mrac_duty(u_c, theta, params.duty_center, params.duty_min, params.duty_max)
        model = reference_model_step(params.model, state.model, u_c, t, dt)
        output = ControllerOutput(duty=duty, u_c=u_c, x_m=x_m, theta=theta)
        return output, ControllerState(model, theta, history, state.tick + 1, extra)

    return step


@functools.cache
def mrac() -> SegmentController:
    """MRAC alone on a given u_c (Fig. 2-4): ``obs.reference`` is u_c [duty units]."""
    return SegmentController("mrac", "u_c", 0, _make_init(1), _make_step(0, True))


@functools.cache
def _inverse(horizon_ticks: int, adaptive: bool) -> SegmentController:
    name = "inverse_dynamics_mrac" if adaptive else "inverse_dynamics"
    return SegmentController(name, "angle", horizon_ticks, _make_init(horizon_ticks + 1),
                             _make_step(horizon_ticks, adaptive))


def inverse_dynamics(horizon_ticks: int = HORIZON_TICKS_PAPER) -> SegmentController:
    """Inverse dynamics, open loop (Fig. 5): ``duty = u_c theta_init + 50``, no adaptation.

    ``obs.reference`` is x_d [rad]; ``horizon_ticks`` is k in eq. (9).
    """
    return _inverse(v.check_positive_int("horizon_ticks", horizon_ticks), False)


def inverse_dynamics_mrac(horizon_ticks: int = HORIZON_TICKS_PAPER) -> SegmentController:
    """Inverse dynamics + MRAC (Fig. 6-9): ``obs.reference`` is x_d [rad]."""
    return _inverse(v.check_positive_int("horizon_ticks", horizon_ticks), True)


@functools.cache
def adaptive_mrac() -> SegmentController:
    """The adaptive law family on a given u_c (:mod:`segment._adaptive`): ``obs.reference`` is
    u_c [duty units], ``obs.feedforward`` the second channel u_ff [duty units]; each segment's
    law is its ``params.gains`` (traced: a batch mixes laws without recompiling). With every
    extra gain 0 it computes what :func:`mrac` computes, bit for bit."""
    return SegmentController("adaptive_mrac", "u_c", 0, _make_init(1), _make_step(0, True, True))


CONTROLLERS = {"mrac": mrac, "inverse_dynamics": inverse_dynamics, "inverse_dynamics_mrac": inverse_dynamics_mrac,
               "adaptive_mrac": adaptive_mrac}


def get_controller(name: str, horizon_ticks: int = HORIZON_TICKS_PAPER) -> SegmentController:
    """Controller by name; raises ``ValueError`` listing the known names."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}")
    if name in ("mrac", "adaptive_mrac"):
        return CONTROLLERS[name]()
    return CONTROLLERS[name](horizon_ticks)


def controller_params(
    *,
    gamma_paper=None,
    gamma_si=None,
    a1m=A1M_PAPER,
    a2m=A2M_PAPER,
    bm=BM_SINE_PAPER,
    hold_s=0.05,
    uc_limit=UC_LIMIT,
    theta_init=1.0,
    theta_min=0.0,
    theta_max=10.0,
    duty_center=DUTY_CENTER,
    duty_min=DUTY_MIN,
    duty_max=DUTY_MAX,
    dt=DT_PAPER_S,
    law="mit",
    **law_overrides,
) -> ControllerParams:
    """Validated :class:`ControllerParams`; every argument may be a scalar or an array.

    Give the adaptation gain either as ``gamma_paper`` (the paper's 0.005 ... 0.02,
    1/(deg^2 s)) or as ``gamma_si`` (1/(rad^2 s)); the default is 0 (no adaptation).
    ``law`` (:data:`segment.LAWS`) sets the extra gains of the adaptive family to that law's
    defaults (:func:`segment.law_gains`), each replaced by a keyword of the same name
    (``gamma_bias``, ``gamma_lyapunov``, ``normalization``, ``sigma``, ``split``,
    ``bias_limit``); the ``lyapunov`` law turns the MIT gain off unless gamma is given.
    Each field keeps its own shape: a scalar is shared by every segment of a batch,
    an array ``(N,)`` sets one value per segment; the shapes must broadcast together.

    Raises:
        ValueError: NaN/inf, ``dt <= 0``, ``gamma < 0``, non-positive model
            coefficients, or inconsistent bounds.

    Example: the paper's gamma in SI units (errata section 3), one setting per segment.

    >>> import segment
    >>> p = segment.controller_params(gamma_paper=0.005, bm=segment.BM_SINE_PAPER)
    >>> round(float(p.gamma), 2), float(p.model.a1m), float(p.model.bm)  # 0.005 (180/pi)^2
    (16.41, 4000.0, 80.0)
    >>> segment.controller_params(gamma_paper=[0.0, 0.01, 0.02]).gamma.shape  # one gain per segment
    (3,)
    >>> segment.controller_params(gamma_paper=-1.0)
    Traceback (most recent call last):
    ...
    segment.ParameterError: gamma_paper must be >= 0, got min -1
    """
    if gamma_paper is not None and gamma_si is not None:
        raise ValueError("give gamma_paper or gamma_si, not both")
    gains = law_gains(law, **law_overrides)
    if gamma_paper is None and gamma_si is None and "gamma" in gains:
        gamma_si = gains["gamma"]
    gains.pop("gamma", None)
    if gamma_si is None:
        gamma_si = gamma_from_paper(v.check_nonnegative("gamma_paper", 0.0 if gamma_paper is None else gamma_paper))
    gamma_si = v.check_nonnegative("gamma", gamma_si)
    dt = v.check_positive("dt", dt)
    fields = dict(
        a1m=v.check_positive("a1m", a1m),
        a2m=v.check_positive("a2m", a2m),
        bm=v.check_positive("bm", bm),
        hold_s=v.check_nonnegative("hold_s", hold_s),
        uc_limit=v.check_positive("uc_limit", uc_limit),
        theta_init=v.as_float_array("theta_init", theta_init),
        theta_min=v.as_float_array("theta_min", theta_min),
        theta_max=v.as_float_array("theta_max", theta_max),
        duty_center=v.as_float_array("duty_center", duty_center),
        duty_min=v.check_range("duty_min", duty_min, 0.0, 100.0),
        duty_max=v.check_range("duty_max", duty_max, 0.0, 100.0),
        gamma=gamma_si,
        dt=dt,
    )
    if np.any(fields["theta_min"] > fields["theta_init"]) or np.any(fields["theta_init"] > fields["theta_max"]):
        raise ValueError("theta bounds must satisfy theta_min <= theta_init <= theta_max")
    if np.any(fields["duty_min"] >= fields["duty_center"]) or np.any(fields["duty_center"] >= fields["duty_max"]):
        raise ValueError("duty bounds must satisfy duty_min < duty_center < duty_max")
    try:
        np.broadcast_shapes(*(np.shape(a) for a in fields.values()))
    except ValueError:
        shapes = {k: np.shape(a) for k, a in fields.items() if np.ndim(a)}
        raise ValueError(f"controller parameters do not broadcast together: {shapes}") from None

    given = {"gamma": f"gamma_paper = {gamma_paper!r}" if gamma_paper is not None else None}

    def f32(key):
        # Scalars stay scalars: a setting shared by the whole batch costs nothing per tick.
        return jnp.asarray(v.check_float32(key, fields[key], given.get(key)), jnp.float32)

    return ControllerParams(
        model=ReferenceModelParams(f32("a1m"), f32("a2m"), f32("bm"), f32("hold_s"), f32("uc_limit")),
        gamma=f32("gamma"),
        theta_init=f32("theta_init"),
        theta_min=f32("theta_min"),
        theta_max=f32("theta_max"),
        duty_center=f32("duty_center"),
        duty_min=f32("duty_min"),
        duty_max=f32("duty_max"),
        dt_s=f32("dt"),
        gains=check_gains(gains),
    )


def check_gains(gains: dict) -> AdaptiveGains:
    """:class:`AdaptiveGains` (float32) from a dict of its fields; ``ParameterError`` naming a
    gain that is negative or not finite, or a ``split`` other than 0 or 1."""
    values = {name: v.check_nonnegative(name, gains[name]) for name in AdaptiveGains._fields}
    if np.any((values["split"] != 0.0) & (values["split"] != 1.0)):
        raise v.ParameterError("split", f"split must be 0 or 1, got {values['split']!r}")
    return AdaptiveGains(**{name: jnp.asarray(v.check_float32(name, a), jnp.float32) for name, a in values.items()})
