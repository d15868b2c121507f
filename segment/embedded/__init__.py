"""The segment computer: the 1 kHz MIT-rule loop as it runs on a segment, and its I/O.

* :class:`EmbeddedLoop`: one tick of the hosted segments' loop in NumPy (eq. 4-10, the same
  equations and order as :mod:`segment`'s JAX controllers and the C firmware), with the
  watchdog's safe state; :class:`Scheduler` paces it at 1 kHz.
* :class:`HardwareAdapter`: what a loop needs of its valves and sensor (the simulated plant of
  :class:`sims.SimulatedHardware` and :class:`SerialHardware`, a valve/sensor board on a UART,
  implement it).
* COBS framing of serial links (:func:`cobs_encode`, :func:`cobs_decode`, :class:`FrameSplitter`).
* :class:`RingStats`: a window of timings for percentiles; :func:`collector_off`, the
  garbage-collector setting a 1 kHz loop runs under.
"""

from ._hardware import HardwareAdapter
from ._loop import (
    DEFAULT_WATCHDOG_S,
    MODES,
    SAMPLE_FIELDS,
    EmbeddedLoop,
    LoopState,
    RingStats,
    Scheduler,
    collector_off,
    loop_state,
    loop_step,
    lower_timer_slack,
    request_realtime,
)
from ._serial import FrameError, FrameSplitter, SerialHardware, cobs_decode, cobs_encode

__all__ = [
    "DEFAULT_WATCHDOG_S",
    "MODES",
    "SAMPLE_FIELDS",
    "cobs_decode",
    "cobs_encode",
    "collector_off",
    "EmbeddedLoop",
    "FrameError",
    "FrameSplitter",
    "HardwareAdapter",
    "loop_state",
    "loop_step",
    "LoopState",
    "lower_timer_slack",
    "request_realtime",
    "RingStats",
    "Scheduler",
    "SerialHardware",
]
