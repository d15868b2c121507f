"""ctypes binding of the firmware's C99 loop core (``segment/firmware/seg_ctrl.c``), one segment.

:class:`FirmwareController` runs the same tick as :class:`segment.embedded.EmbeddedLoop` for one segment
(apply the pending setpoint at the tick boundary, watchdog, laws of eq. 4-10), in the C code that
runs on the segment's microcontroller, compiled for the host by :func:`segment.firmware._build.build`.
The structs of ``seg_ctrl.h`` are mirrored here; their sizes are checked against the library's.

>>> import segment
>>> from segment.firmware._ctrl import FirmwareController
>>> ctrl = FirmwareController(segment.controller_params(gamma_paper=0.02), mode="u_c")
>>> ctrl.update(0.0).safe  # no setpoint yet: waiting, valves at 50 %
True
>>> ctrl.offer_setpoint(10.0, seq=1)
>>> sample = ctrl.update(0.0)
>>> sample.safe, sample.u_c, sample.duty  # duty = u_c theta + 50 (eq. 4)
(False, 10.0, 60.0)

The adaptive law family (:data:`segment.LAWS`) is the settings' ``gains``; the second channel u_ff
[duty units] comes with the setpoint:

>>> ctrl = FirmwareController(segment.controller_params(gamma_paper=0.02, law="mit-bias", gamma_bias=50.0))
>>> ctrl.state.params.gamma_bias, ctrl.state.params.bias_limit
(50.0, 6.0)
>>> ctrl.offer_setpoint(10.0, seq=1, feedforward=2.5)
>>> ctrl.update(0.0).duty  # (u_c theta + 50) + (theta0 + u_ff), theta0 = 0 while x_m = x = 0
62.5
"""

from __future__ import annotations

import ctypes
import functools
from typing import NamedTuple

import numpy as np

from .._adaptive import AdaptiveGains, AdaptiveState
from .._controller import HORIZON_TICKS_PAPER, ControllerParams
from ..embedded._loop import DEFAULT_WATCHDOG_S, MODES
from ._build import build

#: Mirrors of seg_ctrl.h.
MAX_HORIZON = 32
FLAG_SAFE, FLAG_WAITING, FLAG_TRIPPED, FLAG_SENSOR_FAULT, FLAG_APPLIED = 1, 2, 4, 8, 16
#: SEG_ERR_* codes by name (seg_params_check, seg_init, seg_set_params, seg_offer_setpoint).
ERRORS = {
    "NULL": -1, "NOT_FINITE": -2, "A1M": -3, "A2M": -4, "BM": -5, "HOLD": -6, "UC_LIMIT": -7, "GAMMA": -8,
    "THETA_BOUNDS": -9, "DUTY_RANGE": -10, "DUTY_ORDER": -11, "DT": -12, "HORIZON": -13, "WATCHDOG": -14,
    "HORIZON_CHANGED": -15, "GAMMA_BIAS": -16, "GAMMA_LYAPUNOV": -17, "NORMALIZATION": -18, "SIGMA": -19,
    "SPLIT": -20, "BIAS_LIMIT": -21,
}
_FLOAT_PARAMS = ("a1m", "a2m", "bm", "hold_s", "uc_limit", "gamma", "theta_init", "theta_min", "theta_max",
                 "duty_center", "duty_min", "duty_max", "dt_s")
#: The law family's gains at the end of ``seg_params_t``, named as :class:`segment.AdaptiveGains`.
GAIN_PARAMS = AdaptiveGains._fields


class SegParams(ctypes.Structure):
    """``seg_params_t``."""

    _fields_ = [*((name, ctypes.c_float) for name in _FLOAT_PARAMS),
                ("horizon_ticks", ctypes.c_uint32), ("watchdog_ticks", ctypes.c_uint32),
                *((name, ctypes.c_float) for name in GAIN_PARAMS)]


class SegCtrl(ctypes.Structure):
    """``seg_ctrl_t`` (caller-owned state; change it only through the library)."""

    _fields_ = [("params", SegParams),
                *((name, ctypes.c_float) for name in ("x_m", "v_m", "theta", "reference", "pending_value",
                                                      "feedforward", "pending_feedforward", "theta_neg",
                                                      "theta_bias", "x_prev", "x_rate")),
                ("xm_history", ctypes.c_float * (MAX_HORIZON + 1)),
                *((name, ctypes.c_uint32) for name in ("ring_pos", "tick", "age_ticks", "since_applied", "pending_seq",
                                                       "has_pending", "ever_set", "safe", "last_seq", "applied_tick",
                                                       "applied", "trips"))]


class SegOutput(ctypes.Structure):
    """``seg_output_t``."""

    _fields_ = [("tick", ctypes.c_uint32), ("flags", ctypes.c_uint32),
                *((name, ctypes.c_float) for name in ("x", "x_m", "v_m", "theta", "u_c", "duty"))]


class FirmwareSample(NamedTuple):
    """One tick of the firmware: the node's sample row (:data:`segment.embedded.SAMPLE_FIELDS`: x, x_m, v_m,
    theta, u_c, duty) as float32 values, then the tick and its flags."""

    x: float
    x_m: float
    v_m: float
    theta: float
    u_c: float
    duty: float
    tick: int
    safe: bool
    waiting: bool
    tripped: bool
    sensor_fault: bool
    applied: bool


@functools.cache
def library() -> ctypes.CDLL:
    """The host build of ``seg_ctrl.c`` (built once per process, cached on disk), with prototypes."""
    lib = ctypes.CDLL(str(build(["seg_ctrl.c"], "seg_ctrl")))
    ctrl_p, params_p = ctypes.POINTER(SegCtrl), ctypes.POINTER(SegParams)
    for name, restype, argtypes in (
        ("seg_params_check", ctypes.c_int, [params_p]),
        ("seg_init", ctypes.c_int, [ctrl_p, params_p]),
        ("seg_set_params", ctypes.c_int, [ctrl_p, params_p]),
        ("seg_reset", None, [ctrl_p]),
        ("seg_offer_setpoint", ctypes.c_int, [ctrl_p, ctypes.c_float, ctypes.c_float, ctypes.c_uint32]),
        ("seg_update", SegOutput, [ctrl_p, ctypes.c_float]),
        ("seg_strerror", ctypes.c_char_p, [ctypes.c_int]),
        ("seg_struct_size", ctypes.c_size_t, [ctypes.c_int]),
    ):
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = restype, argtypes
    for which, struct in enumerate((SegParams, SegCtrl, SegOutput)):
        if lib.seg_struct_size(which) != ctypes.sizeof(struct):
            raise RuntimeError(f"{struct.__name__} is {ctypes.sizeof(struct)} bytes here and "
                               f"{lib.seg_struct_size(which)} in seg_ctrl.h: update the binding")
    return lib


def error_text(code: int) -> str:
    """The library's text for a SEG_ERR_* code."""
    return library().seg_strerror(code).decode()


def _scalar(name: str, value) -> float:
    a = np.asarray(value, np.float32)
    if a.size != 1:
        raise ValueError(f"FirmwareController runs one segment: {name} must be a scalar, got shape {a.shape}")
    return float(a.reshape(()))


def watchdog_ticks(watchdog_s: float, dt_s) -> int:
    """The watchdog in ticks, as :meth:`segment.embedded.EmbeddedLoop.set_watchdog` rounds it."""
    if not 0 < float(watchdog_s) <= 60.0:
        raise ValueError(f"watchdog must be in (0, 60] s, got {watchdog_s!r}")
    return max(1, int(round(float(watchdog_s) / _scalar("dt_s", dt_s))))


def seg_params(params: ControllerParams, horizon_ticks: int, watchdog_ticks: int) -> SegParams:
    """A ``seg_params_t`` from scalar :class:`segment.ControllerParams` (float32 values), the law
    family's gains (``params.gains``) included."""
    m = params.model
    values = dict(a1m=m.a1m, a2m=m.a2m, bm=m.bm, hold_s=m.hold_s, uc_limit=m.uc_limit, gamma=params.gamma,
                  theta_init=params.theta_init, theta_min=params.theta_min, theta_max=params.theta_max,
                  duty_center=params.duty_center, duty_min=params.duty_min, duty_max=params.duty_max, dt_s=params.dt_s,
                  **params.gains._asdict())
    return SegParams(**{k: _scalar(k, v) for k, v in values.items()}, horizon_ticks=int(horizon_ticks),
                     watchdog_ticks=int(watchdog_ticks))


class FirmwareController:
    """One segment's loop in the firmware's C core.

    Args:
        params: scalar :class:`segment.ControllerParams` (``segment.controller_params(...)``).
        mode: ``"u_c"`` (setpoints are u_c [duty units]) or ``"x_d"`` (setpoints are x_d [rad],
            inverse dynamics with ``horizon_ticks`` on the segment), as :class:`segment.embedded.EmbeddedLoop`.
        watchdog_s: setpoint timeout [s], rounded to ticks as the node does.
        horizon_ticks: eq. (9)'s k in x_d mode (ignored in u_c mode), at most :data:`MAX_HORIZON`.

    Raises:
        ValueError: an unknown mode, a bad watchdog, or settings ``seg_params_check`` rejects.
    """

    def __init__(self, params: ControllerParams, mode: str = "u_c", watchdog_s: float = DEFAULT_WATCHDOG_S,
                 horizon_ticks: int = HORIZON_TICKS_PAPER):
        if mode not in MODES:
            raise ValueError(f"unknown loop mode {mode!r}; choose one of {sorted(MODES)}")
        self.mode = mode
        self.horizon_ticks = int(horizon_ticks) if mode == "x_d" else 0
        if mode == "x_d" and not 1 <= self.horizon_ticks <= MAX_HORIZON:
            raise ValueError(f"horizon_ticks must be in 1..{MAX_HORIZON}, got {horizon_ticks!r}")
        self._lib = library()
        self.state = SegCtrl()
        self._ref = ctypes.byref(self.state)
        self._check(self._lib.seg_init(self._ref, self._params(params, watchdog_s)))

    def _params(self, params: ControllerParams, watchdog_s: float) -> SegParams:
        return seg_params(params, self.horizon_ticks, watchdog_ticks(watchdog_s, params.dt_s))

    @staticmethod
    def _check(code: int) -> None:
        if code != 0:
            raise ValueError(f"firmware rejected the settings: {error_text(code)} (code {code})")

    def set_params(self, params: ControllerParams, watchdog_s: float = DEFAULT_WATCHDOG_S) -> None:
        """A config write: new settings and watchdog; theta and the model state are kept."""
        self._check(self._lib.seg_set_params(self._ref, self._params(params, watchdog_s)))

    def reset(self) -> None:
        """Back to the start state (waiting, theta = theta_init), same settings."""
        self._lib.seg_reset(self._ref)

    def offer_setpoint(self, value: float, seq: int, feedforward: float = 0.0) -> None:
        """Store the newest setpoint and its second channel u_ff [duty units]; applied at the next
        :meth:`update`. A non-finite value or feedforward is ignored."""
        self._lib.seg_offer_setpoint(self._ref, value, feedforward, seq & 0xFFFFFFFF)

    def update(self, x: float) -> FirmwareSample:
        """Run one tick with the measured angle ``x`` [rad] (NaN for a failed read)."""
        o = self._lib.seg_update(self._ref, x)
        f = o.flags
        return FirmwareSample(o.x, o.x_m, o.v_m, o.theta, o.u_c, o.duty, o.tick, bool(f & FLAG_SAFE),
                              bool(f & FLAG_WAITING), bool(f & FLAG_TRIPPED), bool(f & FLAG_SENSOR_FAULT),
                              bool(f & FLAG_APPLIED))

    @property
    def trips(self) -> int:
        return int(self.state.trips)

    @property
    def tick(self) -> int:
        """The next tick n (uint32, wraps)."""
        return int(self.state.tick)

    @property
    def theta(self) -> float:
        return float(self.state.theta)

    @property
    def adaptive(self) -> AdaptiveState:
        """The law family's state beyond theta (:class:`segment.AdaptiveState` of floats)."""
        s = self.state
        return AdaptiveState(float(s.theta_neg), float(s.theta_bias), float(s.x_prev), float(s.x_rate))
