"""Semi-public: what ``tentacle`` (the benchmarks) and the tests share with ``sims``
beyond its public API, as ``equinox.internal`` is for equinox. Not for users.

* :func:`noise_seeds`: the per-actuator sensor-noise seeds a rollout draws from its seed.
* :func:`prepare`: a rollout's discretized plants and initial state, for a batch of any shape
  (the tentacle rollout starts its segments the same way).
* :data:`CPU_COMPILER_OPTIONS`: the XLA options the 1 kHz loops compile with on CPU.
* :func:`available_memory_bytes`: what the machine has available, for the memory checks made
  before a run allocates (the tentacle's rollout and the deploy commands check the same way).
* :func:`batch_mesh`: the one-axis mesh a rollout splits its batch over (across processes in a job).
* :func:`padded_size`: the batch a rollout of N actuators runs (small ones padded to a power of two).
* :func:`batch_part`, :func:`run_parts`, :func:`threaded_parts`: a batch in equal parts, each
  run in its own thread on one single-device program (the tentacle's rollout and tune's
  gradient, instead of ``shard_map``).
* :func:`chunk_plan`, :func:`chunk_capacity`, :func:`plan_capacity`: how a run is cut into
  chunks that one compiled program runs (the tentacle rollout cuts its runs the same way).
* :mod:`distributed`: the pieces a rollout needs to run on the global mesh of a
  multi-process job (devices, global arrays, this process's columns, gathering), and how its
  processes stop together (``process_gone``, which the tests use to see a process has exited).
* The differentiable closed loop's pieces that the tentacle's reuses (:func:`scan_ticks`: a
  checkpointed scan of ticks with decimated records; :func:`loop_dtype`, :func:`as_dtype`:
  the loop's precision from its parameters; :func:`batch_seeds`, :func:`check_static`,
  :func:`positive_int`, :data:`CHECKPOINT_TICKS`).
* :mod:`numpy_baseline`: the closed loop in plain NumPy (the benchmark's other side and
  a parity reference for :func:`sims.rollout`).
"""

from . import _distributed as distributed
from . import _numpy_baseline as numpy_baseline
from ._chunks import chunk_capacity, chunk_plan, plan_capacity
from ._closed_loop import CHECKPOINT_TICKS, as_dtype, batch_seeds, check_static, loop_dtype, positive_int, scan_ticks
from ._rollout import CPU_COMPILER_OPTIONS, available_memory_bytes, noise_seeds, prepare
from ._shards import batch_mesh, batch_part, padded_size, run_parts, threaded_parts

__all__ = [
    "CHECKPOINT_TICKS",
    "CPU_COMPILER_OPTIONS",
    "as_dtype",
    "available_memory_bytes",
    "batch_mesh",
    "batch_part",
    "batch_seeds",
    "check_static",
    "chunk_capacity",
    "chunk_plan",
    "distributed",
    "loop_dtype",
    "noise_seeds",
    "numpy_baseline",
    "padded_size",
    "plan_capacity",
    "positive_int",
    "prepare",
    "run_parts",
    "scan_ticks",
    "threaded_parts",
]
