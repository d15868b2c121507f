"""The hardware-adapter interface of the embedded loop: read the sensor, write the duty, safe state.

The segment node (:mod:`segment.embedded._loop`) calls an adapter once per 1 kHz tick, for all
the segments it hosts at once (arrays ``(n,)``, segment order fixed at construction)::

    x = adapter.read_sensor(tick)     # bending angles [rad], NaN where a reading failed
    ...                               # reference model, MIT rule, eq. (4)
    adapter.write_duty(tick, duty)    # valve duty [%], already clamped to the limits
    adapter.safe_state()              # both valves of every segment to 50 % (watchdog, exit)
    adapter.close()

Implementations: :class:`sims.SimulatedHardware` (a plant from :mod:`sims`, the default)
and :class:`segment.embedded.SerialHardware` (a valve/sensor board on a serial line). An adapter
never raises into the loop for a failed read: it returns NaN, which the laws treat as
"no measurement" (theta is kept, see :func:`segment.mit_rule_update`).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class HardwareAdapter(Protocol):
    """What the embedded loop needs from the hardware of ``n_segments`` segments."""

    n_segments: int

    def read_sensor(self, tick: int) -> np.ndarray:
        """The angles x(n) [rad] at tick ``tick``, ``(n_segments,)`` float; NaN for a failed read."""
        ...

    def write_duty(self, tick: int, duty: np.ndarray) -> None:
        """Apply the duty [%] ``(n_segments,)`` computed at tick ``tick`` (held until the next write)."""
        ...

    def safe_state(self) -> None:
        """Put every valve at 50 % duty (no net bending moment) and keep it there until the next write."""
        ...

    def close(self) -> None:
        """Release the hardware; the valves are left in the safe state."""
        ...
