"""XLA compile choices made per program: XLA:CPU's older fusion emitters for the fit.

XLA:CPU has two code generators for fused elementwise work, its newer fusion emitters
(the default) and the older ones (``xla_cpu_use_fusion_emitters=false``). The older ones
compile the fit's programs in less time and run its warm fit faster, but run the population
rollout slower (measured: ``docs/benchmarks.md``). So the fit's programs ask for them
(:func:`fit_jit`) and the rollouts keep the default; the test suite compiles everything with
them (``tests/conftest.py``, the same :func:`older_fusion_emitters_known` check).
"""

from __future__ import annotations

import functools
import threading
from importlib.metadata import version

import jax

#: The XLA option and its value that select the older fusion emitters.
OLDER_FUSION_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def older_fusion_emitters_known() -> bool:
    """Whether this jaxlib takes ``xla_cpu_use_fusion_emitters``: the minor releases from the
    oldest this project allows (0.7, whose library has it) to the newest it was measured with
    (0.10). XLA refuses an option it does not know (``XLA_FLAGS``: the process aborts; a
    program's options: its compile fails), so a later release simply goes without it."""
    major_minor = tuple(int(part) for part in version("jaxlib").split(".")[:2])
    return (0, 7) <= major_minor < (0, 11)


class _BackendJit:
    """``jax.jit(fun, **kwargs)``, with :data:`OLDER_FUSION_EMITTERS` as its compiler options
    when the default backend is the CPU (chosen at the first call or ``lower``, when the
    backend is up, not at import). Calls and ``lower`` behave as the jitted function's."""

    def __init__(self, fun, jit_kwargs):
        self._fun, self._jit_kwargs, self._jitted = fun, jit_kwargs, {}
        # one jitted function per backend, also when a fit's second thread (the covariance's
        # precompile) asks first: two would each compile the program
        self._lock = threading.Lock()
        functools.update_wrapper(self, fun)

    def _for_backend(self):
        backend = jax.default_backend()
        with self._lock:
            if backend not in self._jitted:
                options = OLDER_FUSION_EMITTERS if backend == "cpu" and older_fusion_emitters_known() else None
                self._jitted[backend] = jax.jit(self._fun, compiler_options=options, **self._jit_kwargs)
            return self._jitted[backend]

    def __call__(self, *args, **kwargs):
        return self._for_backend()(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._for_backend().lower(*args, **kwargs)


def fit_jit(**jit_kwargs):
    """Decorator: ``jax.jit(**jit_kwargs)`` for a program of the fit, compiled with XLA:CPU's
    older fusion emitters on the CPU (see the module docstring)."""
    return lambda fun: _BackendJit(fun, jit_kwargs)
