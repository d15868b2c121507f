"""The embedded 1 kHz loop of one or many segments, as it runs on a segment computer.

One :meth:`EmbeddedLoop.tick` is one tick n for all the hosted segments at once::

    1. setpoints that arrived since the last tick are applied (at the tick boundary)
    2. the watchdog: a segment without a valid setpoint for ``watchdog_s`` enters its safe state
       (counted in ticks, as the firmware does; with ``wall_clock``, also on the wall clock)
    3. x(n) = adapter.read_sensor(n)
    4. the controller step of :mod:`segment._controller` (eq. 4-10 and the adaptive law family of
       :mod:`segment._adaptive`, the same functions the simulations scan): u_c(n), the gains at n,
       duty(n), x_m(n+1)
    5. adapter.write_duty(n, duty)

Every segment runs the law family (:data:`segment.LAWS`), its law set by ``params.gains``
(all 0: the paper's MIT rule, bit for bit); a setpoint carries the coordinator's second
channel u_ff [duty units] beside its value, added to the duty past the reference model. The
firmware (``segment/firmware/seg_ctrl.c``) runs the same tick, bit for bit in float32.

Safe state (watchdog tripped, or no setpoint received yet): duty = ``duty_center`` (both
valves at 50 %, u_ff does not act), the gains frozen (theta, theta_neg, theta0; the measured
rate's filter runs on), and the reference model relaxes with u_c = 0 (x_d = 0 in x_d mode),
so that x_m and the unpowered plant come to rest together. The first valid setpoint after a
trip resumes the segment from that state.

A loop on a host shares its CPU: its ticks can fall behind wall time (a busy machine, a
starved process), and a watchdog that only counts ticks would then put the valves in their
safe state later than ``watchdog_s`` after the last setpoint, by as much as the ticks fell
behind. With ``wall_clock=True`` (the segment node) a segment also trips at the first tick
more than ``watchdog_s`` + :data:`WALL_SLACK_TICKS` periods of wall time after its last
setpoint arrived: on a loop whose ticks keep time the tick count always comes first (the
trip tick is the firmware's), and when they do not, the wall clock bounds the delay by the
gap to the next tick that runs. Ticks that ran late or not at all are counted by the
:class:`Scheduler` (missed ticks), and each trip's delay in wall time is kept
(:attr:`EmbeddedLoop.trip_delay_ns`).

The loop knows nothing of the network: :meth:`offer_setpoint` may be called from any thread
(a zenoh callback) and only stores the newest setpoint per segment.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import threading
import time
from typing import NamedTuple

import jax
import numpy as np

from .._adaptive import AdaptiveState, adaptive_duty, adaptive_update
from .._controller import HORIZON_TICKS_PAPER, ControllerParams
from .._laws import ReferenceModelState, inverse_dynamics_uc, reference_model_step, saturate_uc
from ._hardware import HardwareAdapter

#: The embedded loop's controllers: MRAC on the coordinator's u_c, or inverse dynamics
#: and MRAC on its x_d.
MODES = {"u_c": "mrac", "x_d": "inverse_dynamics_mrac"}
#: Telemetry columns per tick, in order.
SAMPLE_FIELDS = ("x", "x_m", "v_m", "theta", "u_c", "duty")
DEFAULT_WATCHDOG_S = 0.1
#: Periods of wall time past ``watchdog_s`` before the wall-clock watchdog trips. One for the
#: tick boundary a setpoint waits for after it arrives, one for the tick the count trips at:
#: on a loop whose ticks keep time (late by less than a period) the count trips first.
WALL_SLACK_TICKS = 2


class PendingSetpoint(NamedTuple):
    """A setpoint waiting for the next tick boundary: value, its seq, the sender's stamp [ns],
    the local monotonic time [ns] it was received and the second channel u_ff [duty units]."""

    value: float
    seq: int
    stamp_ns: int
    received_ns: int
    feedforward: float = 0.0


class LoopState(NamedTuple):
    """The loop's controller state, NumPy arrays ``(n,)`` (the history ``(k + 1, n)``); ``adaptive``
    is the law family's state beyond theta (:class:`segment.AdaptiveState`, ``(n,)`` each)."""

    x_m: np.ndarray
    v_m: np.ndarray
    theta: np.ndarray
    xm_history: np.ndarray
    adaptive: AdaptiveState


def loop_state(theta_init, horizon_ticks: int) -> LoopState:
    """:class:`LoopState` at rest (as the firmware's ``seg_init``): model, history, bias, rate
    and x(n-1) 0, theta = theta_neg = ``theta_init`` ``(n,)``."""
    theta = np.array(theta_init, np.float32)
    zero = np.zeros_like(theta)
    return LoopState(zero, zero.copy(), theta, np.zeros((horizon_ticks + 1,) + theta.shape, np.float32),
                     AdaptiveState(theta.copy(), zero.copy(), zero.copy(), zero.copy()))


def loop_step(params: ControllerParams, state: LoopState, tick: int, reference, x, safe, horizon_ticks: int,
              adaptive: bool = True, feedforward=0.0):
    """One tick of the controller for the hosted segments, in NumPy, from the laws of
    :mod:`segment._laws` and :mod:`segment._adaptive`, in the order of :func:`segment._controller`
    (tests prove the two equal, and the firmware's tick equal to this one): u_c(n) (eq. 9-10 when
    ``horizon_ticks`` > 0), the gains at n (:func:`segment.adaptive_update`; eq. 5 with zero extra
    gains), duty(n) (:func:`segment.adaptive_duty`, eq. 4 with the bias and ``feedforward``
    u_ff), x_m(n+1) (eq. 6-8). Safe segments (and every segment with ``adaptive=False``) keep
    their gains; safe ones get duty = ``duty_center`` and u_c from a zero reference.

    Returns ``(sample, state)``: ``sample`` rows x_m(n), v_m(n), theta(n), u_c(n), duty(n).
    """
    dt = params.dt_s
    t = np.float32(tick) * dt
    reference = np.where(safe, np.float32(0.0), reference).astype(np.float32, copy=False)
    history = state.xm_history
    if horizon_ticks > 0:
        ring = horizon_ticks + 1
        history[tick % ring] = state.x_m
        u_c = inverse_dynamics_uc(params.model, reference, state.x_m, state.v_m, history[(tick + 1) % ring],
                                  np.float32(horizon_ticks) * dt)
    else:
        u_c = saturate_uc(reference, params.model.uc_limit)
    before = state.adaptive
    theta, extra = adaptive_update(state.theta, before, params.gains, x, state.x_m, state.v_m, u_c,
                                   gamma=params.gamma, theta_init=params.theta_init, theta_min=params.theta_min,
                                   theta_max=params.theta_max, a2m=params.model.a2m, dt=dt)
    frozen = np.asarray(safe) if adaptive else np.True_
    if frozen.any():  # the gains keep their values; the measured rate's filter runs on
        theta = np.where(frozen, state.theta, theta)
        extra = extra._replace(theta_neg=np.where(frozen, before.theta_neg, extra.theta_neg),
                               theta_bias=np.where(frozen, before.theta_bias, extra.theta_bias))
    duty = np.where(safe, params.duty_center, adaptive_duty(u_c, theta, extra, feedforward, params.duty_center,
                                                            params.duty_min, params.duty_max))
    model = reference_model_step(params.model, ReferenceModelState(state.x_m, state.v_m), u_c, t, dt)
    sample = np.stack([state.x_m, state.v_m, theta, u_c, duty]).astype(np.float32, copy=False)
    return sample, LoopState(model.x_m.astype(np.float32, copy=False), model.v_m.astype(np.float32, copy=False),
                             theta.astype(np.float32, copy=False), history, extra)


class EmbeddedLoop:
    """The 1 kHz loop of ``n`` segments over a hardware adapter.

    Args:
        params: :class:`segment.ControllerParams` with leading axis ``(n,)`` (or scalars).
        adapter: the :class:`segment.embedded.HardwareAdapter` of the same ``n`` segments.
        mode: ``"u_c"`` (setpoints are u_c [duty units], MRAC) or ``"x_d"`` (setpoints are
            x_d [rad], inverse dynamics with ``horizon_ticks`` and MRAC on the segment).
        watchdog_s: the setpoint timeout [s] (100 ms by default): the safe state from the
            tick more than ``watchdog_s / dt`` ticks after the last applied setpoint.
        wall_clock: also trip on the wall clock (monotonic), for a loop paced in real time
            (the segment node): see the module's docstring. Off for a loop driven faster or
            slower than real time (a replay, a simulation), whose ticks are its clock.
    """

    def __init__(self, params: ControllerParams, adapter: HardwareAdapter, mode: str = "u_c",
                 watchdog_s: float = DEFAULT_WATCHDOG_S, horizon_ticks: int = HORIZON_TICKS_PAPER,
                 wall_clock: bool = False):
        if mode not in MODES:
            raise ValueError(f"unknown loop mode {mode!r}; choose one of {sorted(MODES)}")
        self.n = int(adapter.n_segments)
        self.mode = mode
        self.adapter = adapter
        #: eq. (9)'s horizon k on the segment (x_d mode); 0 in u_c mode (the coordinator plans).
        self.horizon_ticks = int(horizon_ticks) if mode == "x_d" else 0
        self.dt = float(np.asarray(params.dt_s).reshape(-1)[0])
        self._lock = threading.Lock()
        self._pending: dict[int, PendingSetpoint] = {}
        self.set_params(params)
        self.state = loop_state(self.params.theta_init, self.horizon_ticks)
        self.set_watchdog(watchdog_s)
        self.tick_index = 0
        self.reference = np.zeros(self.n, np.float32)
        #: The second channel u_ff [duty units] of each segment's last applied setpoint.
        self.feedforward = np.zeros(self.n, np.float32)
        self.last_rx_tick = np.full(self.n, -1, np.int64)  # tick a setpoint was last applied at
        self.last_seq = np.zeros(self.n, np.uint32)
        self.applied_tick = np.zeros(self.n, np.uint32)
        self.safe = np.ones(self.n, bool)
        self.ever_set = np.zeros(self.n, bool)
        self.trips = np.zeros(self.n, np.int64)
        self.applied = np.zeros(self.n, np.int64)
        #: A sensor read failed since the node last reported it (the node clears it).
        self.sensor_fault = np.zeros(self.n, bool)
        #: send -> applied latencies [ns] of recent setpoints (same-host monotonic clock).
        self.latency_ns = RingStats(1 << 16)
        self.wall_clock = bool(wall_clock)
        #: When each segment's last applied setpoint arrived [ns, monotonic].
        self.last_rx_ns = np.zeros(self.n, np.int64)
        #: Per trip (with ``wall_clock``): wall time from the setpoint's arrival to the trip [ns].
        self.trip_delay_ns = RingStats(1 << 12)
        #: Per trip (with ``wall_clock``): ticks run from the last applied setpoint to the trip.
        self.trip_ticks = RingStats(1 << 12)

    def _batched(self, params: ControllerParams) -> ControllerParams:
        # NumPy float32 rows, one per hosted segment: the laws then run in NumPy.
        return jax.tree.map(lambda a: np.array(np.broadcast_to(np.asarray(a, np.float32), (self.n,))), params)

    def set_params(self, params: ControllerParams) -> None:
        """Replace the controller settings (same shapes: traced, so nothing recompiles)."""
        self.params = self._batched(params)

    def set_watchdog(self, watchdog_s: float) -> None:
        if not 0 < float(watchdog_s) <= 60.0:
            raise ValueError(f"watchdog must be in (0, 60] s, got {watchdog_s!r}")
        self.watchdog_s = float(watchdog_s)
        #: Per segment: the configuration queryable may change one segment's timeout.
        self.watchdog_ticks = np.full(self.n, max(1, int(round(self.watchdog_s / self.dt))), np.int64)

    def offer_setpoint(self, index: int, value: float, seq: int, stamp_ns: int, feedforward: float = 0.0) -> None:
        """Store the newest setpoint of hosted segment ``index`` with its second channel u_ff
        [duty units] (both applied at the next tick boundary); any thread may call this."""
        with self._lock:
            self._pending[index] = PendingSetpoint(float(value), int(seq), int(stamp_ns), time.monotonic_ns(),
                                                   float(feedforward))

    def _apply_pending(self, now_ns: int) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for i, sp in pending.items():
            self.reference[i] = sp.value
            self.feedforward[i] = sp.feedforward
            self.last_rx_tick[i] = self.tick_index
            self.last_seq[i] = sp.seq & 0xFFFFFFFF
            self.applied_tick[i] = self.tick_index & 0xFFFFFFFF
            self.applied[i] += 1
            self.ever_set[i] = True
            self.last_rx_ns[i] = sp.received_ns
            self.latency_ns.add(now_ns - sp.stamp_ns)

    def _watchdog(self, now_ns: int) -> np.ndarray:
        """Which segments time out at this tick (their first tick in the safe state)."""
        ticks = self.tick_index - self.last_rx_tick
        stale = ticks > self.watchdog_ticks
        if self.wall_clock:
            period_ns = int(round(self.dt * 1e9))
            waited_ns = now_ns - self.last_rx_ns
            # Ticks that run in a burst to catch up after a stall count faster than the wall: the
            # count trips only once the watchdog's time has passed on the wall too (seen: 98 ms).
            stale &= waited_ns >= self.watchdog_ticks * period_ns
            stale |= waited_ns > (self.watchdog_ticks + WALL_SLACK_TICKS) * period_ns
        expired = stale & self.ever_set
        trips = expired & ~self.safe
        self.trips += trips
        self.safe = expired | ~self.ever_set
        if self.wall_clock:
            for i in np.flatnonzero(trips):
                self.trip_delay_ns.add(int(now_ns - self.last_rx_ns[i]))
                self.trip_ticks.add(int(ticks[i]))
        return trips

    def tick(self, now_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Run tick n; returns ``(sample, trips)``: ``(6, n)`` rows of :data:`SAMPLE_FIELDS`
        at tick n, and which segments the watchdog tripped at this tick. ``now_ns`` is the
        tick's time on the monotonic clock [ns] (default: now), for the setpoint latencies
        and, with ``wall_clock``, the watchdog."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        self._apply_pending(now_ns)
        trips = self._watchdog(now_ns)
        x = np.asarray(self.adapter.read_sensor(self.tick_index), np.float32)
        self.sensor_fault |= ~np.isfinite(x)
        sample, self.state = loop_step(self.params, self.state, self.tick_index, self.reference, x, self.safe,
                                       self.horizon_ticks, feedforward=self.feedforward)
        self.adapter.write_duty(self.tick_index, sample[4])
        self.tick_index += 1
        # the reported x: the reading, or the last finite one, which the law family keeps as x(n-1)
        return np.concatenate([self.state.adaptive.x_prev[None], sample], axis=0), trips


class RingStats:
    """The last ``size`` values of a quantity (int64), for percentiles and a maximum."""

    def __init__(self, size: int):
        self.values = np.zeros(size, np.int64)
        self.count = 0

    def add(self, value: int) -> None:
        self.values[self.count % self.values.size] = value
        self.count += 1

    def window(self) -> np.ndarray:
        return self.values[: min(self.count, self.values.size)]

    def recent(self, count: int) -> np.ndarray:
        """The last ``count`` values (fewer if fewer were added), oldest first not guaranteed."""
        count = min(count, self.count, self.values.size)
        end = self.count % self.values.size
        if end >= count:
            return self.values[end - count:end]
        return np.concatenate([self.values[self.values.size - (count - end):], self.values[:end]])

    def percentile_us(self, q: float, last: int | None = None) -> float:
        """The ``q``-th percentile [us] of the window (or of the ``last`` values), -1 when empty."""
        w = self.window() if last is None else self.recent(last)
        return float(np.percentile(w, q) / 1e3) if w.size else -1.0

    def summary_us(self, qs, last: int | None = None) -> tuple:
        """The ``qs``-th percentiles [us] of the window (or of the ``last`` values), as
        :meth:`percentile_us` gives them (linear interpolation), from one sort; -1 each when
        empty. ``100`` is the maximum. For a loop that reports them inside a tick: one sort
        serves every percentile, where ``np.percentile`` (one call each, or one vectorized
        call per window) costs far more (measured: ``docs/benchmarks.md``)."""
        w = self.window() if last is None else self.recent(last)
        if not w.size:
            return tuple(-1.0 for _ in qs)
        ordered = np.sort(w)
        top = ordered.size - 1
        out = []
        for q in qs:
            pos = q / 100.0 * top
            low = int(pos)
            high = min(low + 1, top)
            out.append(float(ordered[low] + (ordered[high] - ordered[low]) * (pos - low)) / 1e3)
        return tuple(out)

    def max_us(self, last: int | None = None) -> float:
        w = self.window() if last is None else self.recent(last)
        return float(w.max() / 1e3) if w.size else -1.0


@contextlib.contextmanager
def collector_off():
    """Inside: the cyclic garbage collector off, after one collection and a freeze of what
    survived. A 1 kHz loop allocates no reference cycles, and a generational collection in
    the middle of a tick would cost milliseconds (the node's loop and the timing floor of
    ``tentacle bench link`` run under this, so they are alike)."""
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        gc.enable()


def lower_timer_slack() -> None:
    """Ask Linux for 1 us of timer slack (default 50 us), so a 1 kHz sleep wakes on time.

    ``prctl(PR_SET_TIMERSLACK, 1000 ns)``; silently nothing where prctl is not available.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


def request_realtime(priority: int = 50) -> str:
    """Ask for SCHED_FIFO at ``priority`` for this thread (as PX4 and ros2_control run their
    loops); returns what was granted, in words. Without the privilege it changes nothing."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (AttributeError, PermissionError, OSError) as exc:
        return f"normal scheduling (SCHED_FIFO refused: {exc})"


class Scheduler:
    """Wall-clock tick deadlines at period ``dt``: lateness and missed ticks, as ros2_control
    reports overruns.

    Each tick's deadline is ``start + n dt``. The wait sleeps until ``spin_s`` before it and
    spins the rest: a sleeping thread wakes late by a large part of a period on a loaded or
    virtual machine, a spinning one on time, at the cost of ``spin_s / dt`` of a core. With
    ``spin_s = dt`` the thread never sleeps, so its vCPU never halts: a hypervisor can give a
    halted vCPU back late by several periods (``tentacle bench link`` measures this floor;
    measured: ``docs/benchmarks.md``). A tick
    that starts more than one period late is a *missed* tick (it ran in its successor's slot). Ticks are never skipped, so a
    simulated plant keeps its own time; after more than ``resync_ticks`` of backlog the
    schedule restarts from now and the skipped slots are counted as missed.

    ``skip_missed=True`` (the coordinator, whose work is for a moment of wall time) keeps the
    schedule instead: a wake a period or more late runs in the slot it falls in, and the
    slots it passed are counted as missed and never run. ``n - 1`` is then always the slot
    that wall time is in, ``(now - start_ns) // period_ns``.
    """

    def __init__(self, dt: float, resync_ticks: int = 50, spin_s: float = 0.0, skip_missed: bool = False):
        self.period_ns = int(round(dt * 1e9))
        self.spin_ns = int(round(spin_s * 1e9))
        self.resync_ticks = resync_ticks
        self.skip_missed = bool(skip_missed)
        self.start_ns = time.monotonic_ns()
        self.n = 0
        self.missed = 0
        self.lateness_ns = RingStats(1 << 16)

    def wait(self) -> int:
        """Sleep until the next deadline; returns the wake time [ns]."""
        deadline = self.start_ns + self.n * self.period_ns
        now = time.monotonic_ns()
        if deadline - self.spin_ns > now:
            time.sleep((deadline - self.spin_ns - now) * 1e-9)
            now = time.monotonic_ns()
        while now < deadline:  # the last spin_ns busy: a wake-up from sleep can be late, a spin is not
            now = time.monotonic_ns()
        late = now - deadline
        if self.skip_missed and late >= self.period_ns:
            passed = late // self.period_ns
            self.missed += passed
            self.n += passed
            late -= passed * self.period_ns
        elif late > self.period_ns:
            self.missed += 1
            if late > self.resync_ticks * self.period_ns:
                self.missed += late // self.period_ns - 1
                self.start_ns = now - self.n * self.period_ns
                late = 0
        self.lateness_ns.add(late)
        self.n += 1
        return now
