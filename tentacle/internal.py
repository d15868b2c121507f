"""Semi-public: what the tests share with ``tentacle`` beyond its public API. Not for users.

* :class:`CompileCounter`: counts XLA compilations (the benchmarks' ``compile_s``, and
  the tests that prove a parameter change does not recompile).
"""

from ._compile import CompileCounter

__all__ = ["CompileCounter"]
