"""The ``tentacle`` command: parsing, one-line errors, signals; no numerics.

Every command calls a documented public function (:mod:`tentacle`, :mod:`tentacle.deploy`,
:mod:`tentacle.bench`, :mod:`sims`, :mod:`segment`); library errors name parameters and the
command line reports them by its flags. A user error prints ``tentacle: error: ...`` and exits
2; Ctrl-C exits 130 and SIGTERM 143.
"""

from ._common import signals_held
from ._main import CACHE_ENV, Terminated, build_parser, compilation_cache_dir, main, on_sigterm, use_compilation_cache

__all__ = [
    "CACHE_ENV",
    "build_parser",
    "compilation_cache_dir",
    "main",
    "on_sigterm",
    "signals_held",
    "Terminated",
    "use_compilation_cache",
]
