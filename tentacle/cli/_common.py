"""What the ``tentacle`` commands share: output paths checked before any work, tables,
the progress bar, list arguments, one-line error text and the note an interrupted command prints."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

#: Where commands write unless told (``--out``).
DEFAULT_OUT = "tentacle-out"


def table(rows, columns) -> str:
    """A plain-text table of ``rows`` (dicts) over ``columns`` (key, header, format)."""
    cells = [[header for _, header, _ in columns]]
    for row in rows:
        cells.append([(fmt.format(row[key]) if not (isinstance(row[key], float) and math.isnan(row[key])) else "-")
                      for key, _, fmt in columns])
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def progress_bar(stream=sys.stderr):
    """A ``progress(done_s, total_s)`` callback drawing a bar of simulated seconds on ``stream``."""
    start = time.perf_counter()

    def show(done_s, total_s):
        frac = done_s / total_s if total_s else 1.0
        bar = "#" * int(30 * frac)
        stream.write(f"\r[{bar:<30}] {done_s:6.1f}/{total_s:.1f} s simulated  {time.perf_counter() - start:5.1f} s")
        if frac >= 1.0:
            stream.write("\n")
        stream.flush()

    return show


def output_dir(path) -> Path:
    """``path`` as a directory the run can write into, made if needed, checked before any work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path}: the output directory is an existing file")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{path}: cannot create the output directory ({describe(exc, with_file=False)})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: the output directory is not writable")
    return path


def output_file(path) -> Path:
    """``path`` as a file the run can write (its directory checked as :func:`output_dir`)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: the output is an existing directory; give a file name")
    output_dir(path.parent)
    return path


def int_list(flag: str, text: str) -> tuple:
    """``"1,64,1024"`` -> ``(1, 64, 1024)``; a clear error naming ``flag`` otherwise."""
    from segment.internal import check_positive_int

    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} must be comma-separated positive integers, got {text!r}") from None
    return tuple(check_positive_int(f"{flag} entries", v) for v in values)


#: The flag each library parameter is given by (same units), for the errors that name one.
PARAMETER_FLAGS = {
    "angles_csv": "--angles-csv",
    "batch": "--batch",
    "checkpoint_ticks": "--checkpoint",
    "cpu": "--cpu",
    "duration_s": "--duration",
    "gamma_paper": "--gamma",
    "ids": "--ids",
    "n_segments": "--segments",
    "segments": "--segments",
    "segments_per_node": "--segments-per-node",
    "telemetry_hz": "--telemetry-hz",
}


#: How a message's hint about a library argument reads on the command line.
ARGUMENT_FLAGS = {"angle_unit='deg'": "--degrees", "model='output-error'": "--model output-error"}


def as_flags(text: str) -> str:
    """``text`` with every library argument it suggests (:data:`ARGUMENT_FLAGS`) as its flag."""
    for argument, flag in ARGUMENT_FLAGS.items():
        text = text.replace(argument, flag)
    return text


def describe(exc: Exception, with_file: bool = True) -> str:
    """One line for a user error; an ``OSError`` names its file and the reason, and an error
    that names a library parameter (:class:`segment.ParameterError`) names its flag instead."""
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename and with_file else ""
        return f"{where}{exc.strerror[0].lower()}{exc.strerror[1:]}"
    message = str(exc)
    flag = PARAMETER_FLAGS.get(getattr(exc, "parameter", None))
    if flag is not None and message.startswith(exc.parameter):
        message = flag + message[len(exc.parameter):]
    return as_flags(message)


#: What an interrupted command has done so far (set as it goes; printed after "interrupted").
INTERRUPT_NOTE: list = []


@contextlib.contextmanager
def signals_held():
    """Ctrl-C and SIGTERM held until the block ends, then acted on as they would have been.

    For a step and its ``INTERRUPT_NOTE`` that must happen together: a chunk of a recording is
    many ``send_columns`` calls (one per actuator and signal: 10,000 for 2,000 actuators),
    and a signal between them would leave part of the chunk recorded while the note still said
    the chunk before. A block that raises drops a held signal: its own error ends the command.
    Signal handlers belong to the main thread; elsewhere the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = []
    previous = {sig: signal.signal(sig, lambda signum, frame: held.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    # None: a handler Python did not install (and cannot put back): the default stands in
    previous = {sig: signal.SIG_DFL if handler is None else handler for sig, handler in previous.items()}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if held:
        handler = previous[held[0]]
        if callable(handler):
            handler(held[0], None)
        elif handler == signal.SIG_DFL:
            signal.raise_signal(held[0])
