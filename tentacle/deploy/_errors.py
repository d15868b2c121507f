"""What every deploy command checks before it touches an output or starts a process.

Each check takes the name it reports (a library parameter, ``watchdog_ms``; the command line
gives its flag, ``--watchdog-ms``) and raises a :class:`segment.ParameterError` naming it and
the value, so that a bad value never reaches a child process, a file or a zenoh session.
"""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path

from segment.internal import ParameterError
from sims.internal import available_memory_bytes

from .._plan import COORDINATOR_HZ


class DeployError(ValueError):
    """A deployment that could not start or run (a node that did not come up, a segment
    whose role does not match, ...)."""


#: The shortest setpoint timeout [ms] a deployment accepts: two of the coordinator's
#: 10 ms updates, so that one late update does not trip every segment.
MIN_WATCHDOG_MS = 2000.0 / COORDINATOR_HZ
#: The longest [ms]: what the wire's config frame carries (u16, 1..60000).
MAX_WATCHDOG_MS = 60000.0
#: Segment ids are the wire's u16.
MAX_SEGMENTS = 0x10000
#: Bytes a planned row costs per segment and per column, with the planner's intermediates:
#: an estimate for the memory check of a run's length (float64 angles, a few copies).
_PLAN_BYTES_PER_VALUE = 8 * 6


def check_watchdog_ms(value, name: str = "watchdog_ms") -> float:
    """A setpoint timeout [ms] in [:data:`MIN_WATCHDOG_MS`, :data:`MAX_WATCHDOG_MS`]."""
    ms = check_finite(value, name)
    if not MIN_WATCHDOG_MS <= ms <= MAX_WATCHDOG_MS:
        raise ParameterError(name, f"{name} must be in {MIN_WATCHDOG_MS:g}..{MAX_WATCHDOG_MS:g} ms (at least two "
                                   f"coordinator updates, at most what the wire carries), got {value!r}")
    return ms


def check_count(value, name: str, high: int = MAX_SEGMENTS, what: str = "") -> int:
    """An integer in 1..``high``."""
    try:
        ok = not isinstance(value, bool) and int(value) == value and 1 <= int(value) <= high
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ParameterError(name, f"{name} must be an integer in 1..{high}{what}, got {value!r}")
    return int(value)


def check_seconds(value, name: str, least_s: float, most_s: float | None = None) -> float:
    """A finite time [s] in [``least_s``, ``most_s``]."""
    seconds = check_finite(value, name)
    if seconds < least_s or (most_s is not None and seconds > most_s):
        span = f">= {least_s:g}" if most_s is None else f"in {least_s:g}..{most_s:g}"
        raise ParameterError(name, f"{name} must be a time {span} s, got {value!r}")
    return seconds


def check_run_length(duration_s, n_segments: int, name: str = "duration_s") -> float:
    """A coordinator's run of ``duration_s`` [s] (at least one 10 ms update) whose plan for
    ``n_segments`` fits in the memory this machine has now (a plan holds every row)."""
    duration_s = check_seconds(duration_s, name, 1.0 / COORDINATOR_HZ)
    rows = (duration_s + 2.0) * COORDINATOR_HZ
    need = rows * (n_segments + 8) * _PLAN_BYTES_PER_VALUE
    have = available_memory_bytes()
    if have is not None and need > have / 2:
        raise ParameterError(name, f"{name} = {duration_s:g} s plans {rows:.3g} rows of {n_segments} segments (about "
                                   f"{need / 1e9:.3g} GB), more than half the {have / 1e9:.3g} GB this machine has "
                                   "available; drive shorter runs one after another")
    return duration_s



def check_output_dir(path, name: str = "out") -> Path:
    """``path`` as a directory this process could write into (it or its nearest existing
    parent), without creating anything."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise ParameterError(name, f"{name} {path}: exists and is not a directory")
        where = path
    else:
        where = next((p for p in path.parents if p.exists()), Path("."))
        if not where.is_dir():
            raise ParameterError(name, f"{name} {path}: {where} is not a directory")
    if not os.access(where, os.W_OK | os.X_OK):
        raise ParameterError(name, f"{name} {path}: {where} is not writable")
    return path


def check_output_file(path, name: str) -> Path:
    """``path`` as a file this process could create or replace, without touching it."""
    path = Path(path)
    if path.is_dir():
        raise ParameterError(name, f"{name} {path}: is a directory; give a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise ParameterError(name, f"{name} {path}: is not writable")
    check_output_dir(path.parent, name)
    return path


def check_finite(value, name: str) -> float:
    """``value`` as a finite float; a ``ParameterError`` naming ``name`` otherwise."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ParameterError(name, f"{name} must be finite, got {value!r}")
    return number


def interruptible(fn, *args, stop: threading.Event | None = None, **kwargs):
    """``fn(*args, **kwargs)`` in a thread of its own while this one waits for it in short
    steps, so that a signal is acted on at once even while ``fn`` is in a long compiled
    call (planning a path: XLA compiles and runs in C++, where Python's signal handlers
    wait until it returns, minutes for a long tentacle). Its exception is raised here;
    ``None`` if ``stop`` is set first (the thread, a daemon, is left to finish unseen)."""
    box: dict = {}

    def target():
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting thread
            box["error"] = exc

    thread = threading.Thread(target=target, name=getattr(fn, "__name__", "work"), daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(0.05)
        if stop is not None and stop.is_set():
            return None
    if "error" in box:
        raise box["error"]
    return box["value"]


def id_ranges(ids) -> str:
    """Segment ids for a message: ``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    ids = sorted(set(int(i) for i in ids))
    runs, start = [], None
    for k, i in enumerate(ids):
        if start is None:
            start = i
        if k + 1 == len(ids) or ids[k + 1] != i + 1:
            runs.append(str(start) if start == i else f"{start}-{i}")
            start = None
    return ", ".join(runs)
