"""Semi-public, one theme: the process and compilation plumbing the commands and the tests share.

Not for users: no stability guarantee, names here may change without notice.

* :class:`CompileCounter`: counts XLA compilations (the benchmarks' ``compile_s``, and the
  tests that prove a parameter change does not recompile); :func:`trim_compilation_cache`
  and :data:`CACHE_MAX_BYTES` keep the on-disk compilation cache bounded.
* Processes: :func:`stop_processes` (by PID: SIGTERM, then SIGKILL after a grace), and the
  multi-process launcher's pieces (:func:`parse_processes`, :func:`strip_flag`,
  :func:`with_device_count`, :func:`worker_environment`, :func:`free_port`).
"""

from ._compile import (
    CACHE_CHECK_INTERVAL_S,
    CACHE_MAX_BYTES,
    CompileCounter,
    trim_compilation_cache,
    trim_compilation_cache_now_and_then,
)
from ._processes import free_port, parse_processes, stop_processes, strip_flag, with_device_count, worker_environment

__all__ = [
    "CACHE_CHECK_INTERVAL_S",
    "CACHE_MAX_BYTES",
    "CompileCounter",
    "free_port",
    "parse_processes",
    "stop_processes",
    "strip_flag",
    "trim_compilation_cache",
    "trim_compilation_cache_now_and_then",
    "with_device_count",
    "worker_environment",
]
