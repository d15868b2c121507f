"""Count XLA compilations (and their time) from JAX's monitoring events, and keep the
on-disk compilation cache bounded."""

from __future__ import annotations

import os
import time
from pathlib import Path

import jax.monitoring

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    _BACKEND_COMPILE,
)


class CompileCounter:
    """Context manager: ``count`` XLA executables built (``names``: their functions' names,
    in order) and ``seconds`` spent tracing, lowering and compiling while it is active. An
    executable read from the persistent compilation cache counts too (JAX records its
    backend-compile event around the cache read as around a compile), so a warm cache does
    not hide a recompilation."""

    def __init__(self):
        self.count = 0
        self.names: list[str] = []
        self.seconds = 0.0
        self._active = False

    def _listener(self, event: str, duration: float, fun_name: str = "?", **_):
        if not self._active:
            return
        if event in _COMPILE_EVENTS:
            self.seconds += duration
        if event == _BACKEND_COMPILE:
            self.count += 1
            self.names.append(str(fun_name))

    def __enter__(self):
        self._active = True
        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc):
        self._active = False
        jax.monitoring.unregister_event_duration_listener(self._listener)
        return False


#: The compilation cache is trimmed once it holds more than this [bytes] ...
CACHE_MAX_BYTES = 1 << 30
#: ... to this fraction of it, so that trimming is rare and not on every command.
CACHE_TRIM_TO = 0.5
#: A command looks at the cache's size at most this often [s]: a full cache holds some 70,000
#: programs (15 kB each on average), too many to list at every command's start (measured:
#: ``docs/benchmarks.md``).
CACHE_CHECK_INTERVAL_S = 3600.0
#: JAX's name for a compiled program in its cache directory (``jax._src.lru_cache``).
_CACHE_SUFFIX = "-cache"
#: The file whose modification time says when the cache's size was last looked at.
_CHECKED_STAMP = ".tentacle-size-checked"


def trim_compilation_cache(path: Path, max_bytes: int | None = None) -> int:
    """Remove the least recently used compiled programs from the cache directory ``path``
    once it holds more than ``max_bytes`` (default :data:`CACHE_MAX_BYTES`), down to
    :data:`CACHE_TRIM_TO` of it; the bytes removed.

    JAX's own bound (``jax_compilation_cache_max_size``) rescans the whole directory on every
    write and needs an access-time file per entry, so it is not used. "Used" is the later of a
    file's access and modification times (as the filesystem keeps them: with ``relatime``
    reads count about once a day). A file another process removes meanwhile, or one this user
    may not remove, is skipped; one being read as it is removed costs that process a recompile
    (JAX warns and compiles).
    """
    max_bytes = CACHE_MAX_BYTES if max_bytes is None else max_bytes
    entries = []
    try:
        with os.scandir(path) as listing:
            for entry in listing:
                if entry.name.endswith(_CACHE_SUFFIX) and entry.is_file(follow_symlinks=False):
                    try:
                        info = entry.stat(follow_symlinks=False)
                    except OSError:  # removed meanwhile
                        continue
                    entries.append((max(info.st_atime, info.st_mtime), info.st_size, entry.path))
    except OSError:  # no cache yet, or one this user cannot list: nothing to trim
        return 0
    total = sum(size for _, size, _ in entries)
    if total <= max_bytes:
        return 0
    removed = 0
    for _, size, name in sorted(entries):
        if total - removed <= CACHE_TRIM_TO * max_bytes:
            break
        try:
            os.remove(name)
        except OSError:  # removed meanwhile, or a cache this user may only read
            continue
        removed += size
    return removed


def trim_compilation_cache_now_and_then(path: Path, max_bytes: int | None = None) -> int:
    """:func:`trim_compilation_cache` (to ``max_bytes``, default :data:`CACHE_MAX_BYTES`) if
    :data:`CACHE_CHECK_INTERVAL_S` have passed since the last look at ``path`` (or never), else
    nothing; the bytes removed. What a command calls."""
    path = Path(path)
    stamp = path / _CHECKED_STAMP
    try:
        if time.time() - stamp.stat().st_mtime < CACHE_CHECK_INTERVAL_S:
            return 0
    except OSError:  # never looked at (or not readable: look anyway)
        pass
    removed = trim_compilation_cache(path, max_bytes)
    try:
        path.mkdir(parents=True, exist_ok=True)
        stamp.touch()
    except OSError:  # a cache this user may only read: JAX only reads it too
        pass
    return removed
