"""Writing outputs atomically: a failed or interrupted write never leaves a half-written file
under the final name, nor a ``.part`` file behind."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield ``<path>.part`` to write to; on success it replaces ``path``, on any exception
    (Ctrl-C included) it is removed and ``path`` is left as it was."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        yield tmp
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
