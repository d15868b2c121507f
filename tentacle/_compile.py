"""Count XLA compilations (and their time) from JAX's monitoring events."""

from __future__ import annotations

import jax.monitoring

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    _BACKEND_COMPILE,
)


class CompileCounter:
    """Context manager: ``count`` XLA backend compiles and ``seconds`` spent tracing,
    lowering and compiling while it is active."""

    def __init__(self):
        self.count = 0
        self.seconds = 0.0
        self._active = False

    def _listener(self, event: str, duration: float, **_):
        if not self._active:
            return
        if event in _COMPILE_EVENTS:
            self.seconds += duration
        if event == _BACKEND_COMPILE:
            self.count += 1

    def __enter__(self):
        self._active = True
        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc):
        self._active = False
        jax.monitoring.unregister_event_duration_listener(self._listener)
        return False
