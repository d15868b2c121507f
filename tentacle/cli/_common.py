"""What the ``tentacle`` commands share: output paths checked before any work, tables,
the progress bar, list arguments, one-line error text and the note an interrupted command prints."""

from __future__ import annotations

import contextlib
import math
import os
import queue
import signal
import sys
import tempfile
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


def _probe(directory: Path, name: str | None, what: str) -> None:
    """Create and remove a file in ``directory``: ``name`` (the writer's own temporary,
    ``<output>.part``) when it is free, else a fresh name. Permission bits decide nothing for
    root, and a directory the kernel will not write into (``/proc``, a read-only mount) passes
    ``os.access``: only a file really created proves that the outputs can be."""
    try:
        if name is not None:
            target = directory / name
            if target.is_dir():
                raise ValueError(f"{what}: {target} is a directory, and the output is written through it")
            try:
                fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            except FileExistsError:
                pass  # a killed run's: kept as it is (the fresh name below proves as much)
            else:
                os.close(fd)
                os.unlink(target)
                return
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tentacle-probe-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create a file in {directory} ({describe(exc, with_file=False)})") from None


def output_dir(path, flag: str = "--out") -> Path:
    """``path`` as a directory the run can write into, made if needed and proved writable by
    creating (and removing) a file in it; checked before any work (``ValueError`` naming ``flag``)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path}: the output directory is an existing file")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot create the output directory ({describe(exc, with_file=False)})") \
            from None
    _probe(path, None, f"{flag} {path}")
    return path


def output_file(path, flag: str | None = None) -> Path:
    """``path`` as a file the run can write: not a directory, its directory made if needed,
    and its temporary ``<path>.part`` (where the writers put it first) created and removed."""
    path = Path(path)
    what = f"{flag} {path}" if flag else str(path)
    if path.is_dir():
        raise ValueError(f"{path}: the output is an existing directory; give a file name")
    directory = path.parent
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{what}: {directory} is a file, not a directory")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create {directory} ({describe(exc, with_file=False)})") from None
    _probe(directory, path.name + ".part", what)
    return path


def _identity(path: Path):
    """What makes two paths one file: its device and inode where it exists (hard links,
    ``./a`` and ``a``), else its absolute path with every link resolved."""
    try:
        st = os.stat(path)
        return (st.st_dev, st.st_ino)
    except OSError:
        return os.path.realpath(path)


def check_distinct_paths(outputs: dict, inputs: dict | None = None) -> None:
    """Refuse two outputs with one path (the second would replace the first, and both be
    reported written), an output whose temporary (``<path>.part``) is another output, and an
    output that is one of the inputs. ``outputs`` and ``inputs`` map a label (the flag) to a path."""
    taken = {}  # identity -> (label, path, role: "input", "output" or "temporary")
    for label, path in (inputs or {}).items():
        if path is not None:
            taken.setdefault(_identity(Path(path)), (label, Path(path), "input"))
    for label, path in outputs.items():
        if path is None:
            continue
        path = Path(path)
        partial = path.with_name(path.name + ".part")
        for key, mine in ((_identity(path), "output"), (_identity(partial), "temporary")):
            if key not in taken:
                continue
            other, other_path, role = taken[key]
            if role == "input":
                raise ValueError(f"{label} {path} would overwrite the input {other} {other_path}: give the output a "
                                 "file of its own")
            if mine == role == "output":
                clash = "are the same file"
            elif mine == "output":
                clash = f"collide ({other_path} is written as {path} first)"
            else:
                clash = f"collide ({path} is written as {partial} first)"
            raise ValueError(f"{label} {path} and {other} {other_path} {clash}: give each output a file of its own")
        taken[_identity(path)] = (label, path, "output")
        taken[_identity(partial)] = (label, path, "temporary")


def split_list(flag: str, text: str, what: str) -> list:
    """``"a, b"`` -> ``["a", "b"]``; an empty list (``''``, ``','``) or an empty entry is an
    error naming ``flag`` (a run over nothing would measure nothing and say so with exit 0)."""
    parts = [part.strip() for part in str(text).split(",")]
    if not any(parts):
        raise ValueError(f"{flag} is empty; give comma-separated {what}")
    if not all(parts):
        raise ValueError(f"{flag} has an empty entry in {text!r}; give comma-separated {what}")
    return parts


def int_list(flag: str, text: str) -> tuple:
    """``"1,64,1024"`` -> ``(1, 64, 1024)``; a clear error naming ``flag`` and the value otherwise."""
    from segment.internal import check_positive_int

    values = []
    for part in split_list(flag, text, "positive integers"):
        try:
            values.append(int(part))
        except ValueError:
            raise ValueError(f"{flag} must be comma-separated positive integers, got {text!r} ({part!r} is not "
                             "an integer)") from None
    return tuple(check_positive_int(f"{flag} entries", v) for v in values)


def choice_list(flag: str, text: str, choices) -> tuple:
    """``"full,gravity"`` -> ``("full", "gravity")``, each one of ``choices``, none twice."""
    parts = split_list(flag, text, f"names from {', '.join(choices)}")
    for part in parts:
        if part not in choices:
            raise ValueError(f"{flag}: unknown {part!r}; choose from {', '.join(choices)}")
    if len(set(parts)) != len(parts):
        raise ValueError(f"{flag} names an entry twice: {text!r}")
    return tuple(parts)


def check_finite(what: str, values: dict) -> None:
    """``ValueError`` naming the first of ``values`` (label -> number) that is NaN, inf or
    missing: a result with no error to report is a failed run, never exit 0."""
    for label, value in values.items():
        if value is None or not math.isfinite(float(value)):
            raise ValueError(f"{what}: {label} is {'missing' if value is None else value}, not a finite number: "
                             "the run failed")


#: The flag each library parameter is given by (same units), for the errors that name one.
PARAMETER_FLAGS = {
    "angles_csv": "--angles-csv",
    "batch": "--batch",
    "bm": "--bm",
    "checkpoint_ticks": "--checkpoint",
    "cpu": "--cpu",
    "duration_s": "--duration",
    "feedforward": "--feedforward",
    "gamma_paper": "--gamma",
    "ids": "--ids",
    "n_segments": "--segments",
    "numpy_duration_s": "--numpy-duration",
    "payload_gain": "--payload-gain",
    "repeats": "--repeats",
    "scipy_n": "--scipy-n",
    "seed": "--seed",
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


#: How often the main thread wakes while it waits for a worker [s] (a signal wakes it at once).
WAIT_S = 0.2
_WORKER = threading.local()


class _Job:
    """What the main thread and the worker of one :func:`interruptible` call share: the queue
    of callbacks for the main thread (``None``: the worker is done), and, once the main thread
    has left, the exception the worker raises at its next callback."""

    def __init__(self):
        self.calls = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.abandoned = None

    def abandon(self, kind) -> None:
        with self.lock:
            self.abandoned = kind
            while True:  # a callback the worker waits on: answered with the exception
                try:
                    call = self.calls.get_nowait()
                except queue.Empty:
                    break
                if call is not None:
                    call[3].put((False, kind()))


def interruptible(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a worker thread while the main thread waits, so that Ctrl-C and
    SIGTERM end the command at once, whatever JAX is doing.

    XLA compiling a program (tens of seconds for a tentacle of a few dozen segments) or running
    one holds its calling thread in C++, and Python runs signal handlers only in the main thread,
    between bytecodes: called there, a signal waited for the call to return (13.8 s measured).
    Here the main thread waits on a queue, which a signal interrupts, and raises as it would have
    (``KeyboardInterrupt``, ``Terminated``); its ``with`` blocks close the outputs as before.

    Callbacks made with :func:`in_main_thread` run in the main thread meanwhile (a recording's
    chunk under :func:`signals_held`, the progress bar), one at a time. The worker that the main
    thread leaves (a daemon: it ends with the process, which leaves at once,
    :func:`tentacle.cli.main`) raises the same exception at its next such callback; it is not
    interrupted in between (an exception raised into a thread that XLA is compiling in can
    leave XLA hung). Called elsewhere than in the main thread, ``fn`` runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    job = _Job()
    outcome = {}

    def work():
        _WORKER.job = job
        try:
            outcome["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # raised again in the main thread
            outcome["error"] = exc
        finally:
            job.calls.put(None)

    worker = threading.Thread(target=work, name=f"tentacle-{getattr(fn, '__name__', 'work')}", daemon=True)
    worker.start()
    try:
        while True:
            try:
                call = job.calls.get(timeout=WAIT_S)
            except queue.Empty:
                continue
            if call is None:
                break
            callback, cargs, ckwargs, reply = call
            try:
                reply.put((True, callback(*cargs, **ckwargs)))
            except Exception as exc:
                reply.put((False, exc))  # raised in the worker, as a callback's error is
            except BaseException as exc:
                reply.put((False, type(exc)()))  # the worker unwinds too, from where it waits
                raise
    except BaseException as exc:
        job.abandon(type(exc))
        raise
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def in_main_thread(callback):
    """``callback`` as a function that, called in the worker of :func:`interruptible`, runs in the
    main thread and returns (or raises) there as here; called anywhere else, it is ``callback``."""
    if callback is None:
        return None

    def call(*args, **kwargs):
        job = getattr(_WORKER, "job", None)
        if job is None:
            return callback(*args, **kwargs)
        reply = queue.SimpleQueue()
        with job.lock:
            if job.abandoned is not None:
                raise job.abandoned()
            job.calls.put((callback, args, kwargs, reply))
        ok, value = reply.get()
        if ok:
            return value
        raise value

    return call
