"""``tentacle bench ...``: benchmarks that print JSON, each measuring two sides in one run.

* :func:`bench_sim`: the batched JAX closed loop against the same loop in NumPy
  (actuator-steps per second, compile time, peak memory), in one or several processes.
* :func:`bench_tentacle`: the coupled tentacle rollout against a NumPy tentacle.
* :func:`bench_grad`: the memory and time of a gradient through the coupled closed loop, checkpointed
  against one plain scan (XLA's buffers of each gradient program, the process's peak memory).
* :func:`bench_fit`: the batched JAX fit against SciPy's ``least_squares`` per segment.
* :func:`bench_link`: the deploy path on loopback (setpoint latency, telemetry age, loop
  lateness, how soon a killed node or coordinator is noticed) beside the machine's timing floor.
* :func:`bench_firmware`: the C firmware's size on a Cortex-M4F, its tick cost, the UART's capacity.
* :func:`bench_chaos`: 8 segments on 4 node processes under a seeded schedule of faults (SIGKILL,
  SIGSTOP, a coordinator restart, a dropped link, corrupted frames): time to the safe state and to
  rejoin, what was lost outside the fault windows, file descriptors and memory, processes left.
"""

from ._chaos import bench_chaos
from ._firmware import bench_firmware, cross_size, telemetry_capacity
from ._fit import bench_fit, step_population
from ._floor import floor
from ._grad import bench_grad
from ._link import NodeWatch, bench_link, watchdog_entry
from ._sim import bench_sim, device_report
from ._tentacle import bench_tentacle, numpy_tentacles

__all__ = [
    "bench_chaos",
    "bench_firmware",
    "bench_fit",
    "bench_grad",
    "bench_link",
    "bench_sim",
    "bench_tentacle",
    "cross_size",
    "device_report",
    "floor",
    "NodeWatch",
    "numpy_tentacles",
    "step_population",
    "telemetry_capacity",
    "watchdog_entry",
]
