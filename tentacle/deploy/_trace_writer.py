"""The deployment trace on disk: telemetry appended in the trace schema, crash-safe.

Rows follow :mod:`segment._trace` (``t,u,x,segment,experiment``) plus ``x_m,theta,u_c,duty_pct``,
which the fit ignores. The file is append-only and flushed every :data:`FLUSH_S` with one
``write`` per flush, so a SIGKILL leaves every flushed row readable and ``tentacle fit`` reads
the file as it is. ``t`` is the segment's own tick time [s]. A run appended to an existing
trace continues its experiment numbering; a last row cut short by a killed run is trimmed first.
The file is created (or, with ``replace``, replaced) only when the first rows are written: a
run that never gets telemetry leaves what was there as it was.
"""

from __future__ import annotations

import io
import os
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

import segment

#: The trace file's columns: the schema's, then what the fit ignores.
TRACE_HEADER = "t,u,x,segment,experiment,x_m,theta,u_c,duty_pct\n"
#: How often buffered rows reach the file [s].
FLUSH_S = 0.5

def log(message: str) -> None:
    print(f"tentacle coordinator: {message}", file=sys.stderr, flush=True)


class TraceWriter:
    """Appends telemetry batches to ``path`` from a thread of its own.

    ``first_experiment`` is the first experiment id free in the file (checked at
    construction: a file that is not a deployment trace is a ``ValueError`` before anything
    runs). With ``replace``, an existing file is not read but replaced by this run's trace
    (written to ``<path>.part`` and renamed over it with its first rows). :meth:`open` checks
    that the file can be written and starts the writer; :meth:`put` queues one telemetry
    batch (``samples``: the wire's structured array, ``(n,)``); :meth:`close` flushes and
    stops. A write that fails (a full disk) sets :attr:`error` and stops taking rows;
    nothing already written is lost.
    """

    def __init__(self, path, dt: float, replace: bool = False):
        self.path = Path(path)
        self.dt = float(dt)
        self.replace = bool(replace)
        self.first_experiment = 0 if self.replace else _continue_trace(self.path)
        self.error: str | None = None
        self._queue: queue.Queue = queue.Queue()
        self._fd = None
        self._thread = None

    def open(self) -> None:
        """Check that the trace can be written (an error now, before driving) and start the writer."""
        if self.path.is_dir():
            raise IsADirectoryError(21, "Is a directory", str(self.path))
        target = self.path if self.path.exists() and not self.replace else self.path.parent
        if not os.access(target, os.W_OK):
            raise PermissionError(13, "Permission denied", str(target))
        self._thread = threading.Thread(target=self._write_loop, name="telemetry-writer", daemon=True)
        self._thread.start()

    def _open_file(self) -> int:
        """The file descriptor rows are appended to, created with its header on first use."""
        if self.replace:
            partial = self.path.with_name(self.path.name + ".part")
            fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
            _write_all(fd, TRACE_HEADER.encode())
            os.replace(partial, self.path)  # the descriptor follows the file to its name
            return fd
        new = not self.path.exists() or self.path.stat().st_size == 0
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        if new:
            _write_all(fd, TRACE_HEADER.encode())
        return fd

    def put(self, segment_id: int, experiment: int, first_tick: int, samples) -> None:
        if self.error is None:
            self._queue.put((segment_id, experiment, first_tick, samples))

    def close(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=10)
            self._thread = None

    def _write_loop(self) -> None:
        fd = None
        try:
            buffer = io.StringIO()
            last_flush = time.monotonic()
            done = False
            # A series (segment, experiment) reaches the file only once it has the fewest samples
            # the fit accepts, so that a gap right after a start never leaves an unfittable stub.
            held: dict[int, tuple] = {}
            while not done:
                try:
                    item = self._queue.get(timeout=FLUSH_S)
                except queue.Empty:
                    item = ()
                if item is None:
                    done = True
                elif item:
                    sid, experiment, first_tick, samples = item
                    if held.get(sid, (None,))[0] != experiment:
                        held[sid] = (experiment, [], 0)  # a new series: held back until it is long enough
                    exp, pending, count = held[sid]
                    if count >= segment.TRACE_MIN_SAMPLES:
                        _format_rows(buffer, sid, experiment, first_tick, samples, self.dt)
                    else:
                        pending.append((first_tick, samples))
                        count += samples.size
                        if count >= segment.TRACE_MIN_SAMPLES:
                            for first, rows in pending:
                                _format_rows(buffer, sid, experiment, first, rows, self.dt)
                            pending = []
                        held[sid] = (exp, pending, count)
                if done or time.monotonic() - last_flush >= FLUSH_S:
                    data = buffer.getvalue().encode()
                    if data:
                        if fd is None:
                            fd = self._fd = self._open_file()
                        _write_all(fd, data)
                    buffer = io.StringIO()
                    last_flush = time.monotonic()
        except OSError as exc:  # a full disk: say so, and stop taking rows nobody will write
            self.error = f"{self.path}: {exc.strerror or exc}"
            log(f"trace writer stopped: {self.error}")
        finally:
            if fd is not None:
                os.close(fd)


def _continue_trace(path) -> int:
    """The first experiment id free in an existing trace file (0 for a new one): a second run
    appended to the same file continues its numbering, so every series stays one run.

    A last row cut short by a killed run is removed first (said on stderr), so that the rows
    appended next start on a line of their own.
    """
    if path is None or not path.exists() or path.stat().st_size in (0, len(TRACE_HEADER)):
        return 0
    with open(path) as f:
        header = f.readline()
    if header != TRACE_HEADER:
        raise ValueError(f"{path}: exists and is not a deployment trace (header {header.strip()!r}); "
                         f"write to another trace file")
    torn = segment.trim_torn_tail(path)
    if torn:
        log(f"{path}: removed a cut-short last row ({torn} bytes) that a killed run left; appending after it")
        if path.stat().st_size == len(TRACE_HEADER):  # killed in its first flush: nothing else in it
            return 0
    try:
        return int(segment.read_trace(path).experiment.max()) + 1
    except segment.TraceError:
        raise ValueError(f"{path}: exists but cannot be read as a trace; write to another trace file") from None


def _write_all(fd: int, data: bytes) -> None:
    """Write every byte: ``os.write`` may write fewer (a signal, a nearly full disk). A kill
    can still cut the last row short; a later run trims it (:func:`segment.trim_torn_tail`)
    and the reader leaves it out."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _format_rows(buffer, sid: int, experiment: int, first_tick: int, samples, dt: float) -> None:
    t = (first_tick + np.arange(samples.size)) * dt
    for j in range(samples.size):
        row = samples[j]
        buffer.write(f"{t[j]:.6f},{row['duty'] - 50.0:.5g},{row['x']:.7g},{sid},{experiment},{row['x_m']:.7g},"
                     f"{row['theta']:.6g},{row['u_c']:.6g},{row['duty']:.5g}\n")
