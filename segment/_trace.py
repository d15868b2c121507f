"""The one trace schema shared by simulation, deployment and fitting.

A trace is a long table, one row per sample:

==============  ======================================================  =========
column          meaning                                                 unit
==============  ======================================================  =========
``t``           sample time, strictly increasing within one experiment  s
``u``           valve input in *shifted duty units*: ``duty - 50``,     duty units
                -30 .. 30 (a ``duty`` column in % is accepted instead)
``x``           measured bending angle                                  rad
``segment``     segment (actuator) id                                   integer
``experiment``  experiment id within the segment (optional, default 0)  integer
==============  ======================================================  =========

Files: CSV with a header naming the columns (any order, extra columns ignored) or
NPZ with one array per column. ``u`` is the command the segment applied at time
``t`` (zero-order hold until the next sample); ``x`` is what the sensor read at ``t``.
:func:`read_trace` reads either, :func:`write_trace` writes either; simulations and
the deployment telemetry logger write the same columns. A CSV's last row cut short by a
writer killed mid-write (fewer cells than the header, no line break) is left out with a
:class:`TraceWarning`; anything else malformed is a :class:`TraceError` naming the line.
"""

from __future__ import annotations

import codecs
import csv
import os
import warnings
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._files import atomic_path
from ._units import DEG_PER_RAD, DUTY_CENTER, UC_LIMIT, duty_to_shifted

COLUMNS = ("t", "u", "x", "segment", "experiment")
REQUIRED = ("t", "x", "segment")
#: Fewest samples one (segment, experiment) series may have.
MIN_SAMPLES = 20
#: Largest relative deviation of one sampling interval from the median interval.
IRREGULAR_TOLERANCE = 0.01
#: A bending angle beyond this [rad] is taken as a sign that the file holds degrees.
MAX_PLAUSIBLE_ANGLE_RAD = np.pi


class TraceWarning(UserWarning):
    """Something in a trace file was left out, with the reason (for example a cut-short last row)."""


class TraceError(ValueError):
    """A trace that does not follow the schema (the message says where and why)."""


class SegmentTrace(NamedTuple):
    """A trace in the schema, as flat NumPy arrays of equal length ``(S,)``.

    Attributes:
        t: time [s], float64.
        u: shifted valve input [duty units], float64.
        x: measured angle [rad], float64.
        segment: segment id, int64.
        experiment: experiment id, int64.
    """

    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    segment: np.ndarray
    experiment: np.ndarray


class Series(NamedTuple):
    """One (segment, experiment) series, validated: uniform tick ``dt`` [s]."""

    segment: int
    experiment: int
    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    dt: float


def make_trace(t, u, x, segment, experiment=0, source: str = "trace") -> SegmentTrace:
    """Build and check a :class:`SegmentTrace` from column arrays (scalars broadcast)."""
    t = np.asarray(t, np.float64).ravel()
    n = t.size
    cols = {"t": t}
    for name, value in (("u", u), ("x", x)):
        cols[name] = np.broadcast_to(np.asarray(value, np.float64), (n,)).ravel() if np.ndim(value) == 0 \
            else np.asarray(value, np.float64).ravel()
    for name, value in (("segment", segment), ("experiment", experiment)):
        arr = np.asarray(value)
        if arr.ndim == 0:
            arr = np.full(n, arr)
        arr = arr.ravel()
        if arr.size and not np.all(np.isfinite(arr.astype(np.float64))):
            raise TraceError(f"{source}: column {name!r} has a non-finite id")
        if arr.size and np.any(arr.astype(np.float64) != np.round(arr.astype(np.float64))):
            raise TraceError(f"{source}: column {name!r} must hold integer ids")
        cols[name] = arr.astype(np.int64)
    for name, arr in cols.items():
        if arr.size != n:
            raise TraceError(f"{source}: column {name!r} has {arr.size} values, column 't' has {n}")
    trace = SegmentTrace(**cols)
    check_trace(trace, source)
    return trace


def check_trace(trace: SegmentTrace, source: str = "trace") -> None:
    """Reject a trace that breaks the schema: empty, NaN, degrees, duty % in ``u``."""
    if trace.t.size == 0:
        raise TraceError(f"{source}: the trace has no samples")
    for name in ("t", "u", "x"):
        bad = np.flatnonzero(~np.isfinite(getattr(trace, name)))
        if bad.size:
            raise TraceError(f"{source}: column {name!r} is not finite (NaN or inf) at row {bad[0] + 1}"
                             f"{f' and {bad.size - 1} more' if bad.size > 1 else ''}")
    peak = float(np.max(np.abs(trace.x)))
    if peak > MAX_PLAUSIBLE_ANGLE_RAD:
        raise TraceError(
            f"{source}: |x| reaches {peak:.4g}, beyond pi: the angles look like degrees. The schema wants "
            f"radians (divide by {DEG_PER_RAD:.4f}, or read with angle_unit='deg')")
    u_min, u_max = float(np.min(trace.u)), float(np.max(trace.u))
    if u_min >= 0.0 and u_max > 1.5 * UC_LIMIT and u_max <= 100.0:
        raise TraceError(
            f"{source}: u spans {u_min:g}..{u_max:g}, which looks like duty in %: name the column 'duty' "
            f"(u = duty - {DUTY_CENTER:g} is the schema's shifted input)")
    if u_max > 2.0 * UC_LIMIT or u_min < -2.0 * UC_LIMIT:
        raise TraceError(f"{source}: u spans {u_min:g}..{u_max:g}, outside the shifted-duty range "
                         f"-{UC_LIMIT:g}..{UC_LIMIT:g} (duty 20..80 %)")


def _group_rows(segments, experiments) -> list:
    """The rows of each (segment, experiment) pair, in their order, pairs in order of first
    appearance, as index arrays: straight from the run boundaries where each pair's rows are
    one contiguous run (as recorders write them), else from one stable sort (not one scan
    of all rows per pair)."""
    if segments.size == 0:
        return []
    starts = np.r_[0, np.flatnonzero((segments[1:] != segments[:-1]) | (experiments[1:] != experiments[:-1])) + 1]
    keys = np.stack([segments[starts], experiments[starts]], 1)
    if np.unique(keys, axis=0).shape[0] == starts.size:  # every pair is one run
        ends = np.r_[starts[1:], segments.size]
        return [np.arange(a, b) for a, b in zip(starts, ends)]
    _, first, inverse = np.unique(np.stack([segments, experiments], 1), axis=0, return_index=True,
                                  return_inverse=True)
    order = np.argsort(inverse.ravel(), kind="stable")
    bounds = np.cumsum(np.bincount(inverse.ravel(), minlength=first.size))
    rows_of = np.split(order, bounds[:-1])
    return [rows_of[group] for group in np.argsort(first)]


def split_series(trace: SegmentTrace, source: str = "trace") -> list[Series]:
    """Split a trace into validated (segment, experiment) series, in order of first appearance.

    Each series must have at least :data:`MIN_SAMPLES` samples, strictly increasing
    time and a uniform interval (within :data:`IRREGULAR_TOLERANCE` of its median).
    """
    check_trace(trace, source)
    out = []
    for rows in _group_rows(trace.segment, trace.experiment):
        seg, exp = int(trace.segment[rows[0]]), int(trace.experiment[rows[0]])
        where = f"{source}: segment {seg}, experiment {exp}"
        if rows.size < MIN_SAMPLES:
            raise TraceError(f"{where} has {rows.size} samples; at least {MIN_SAMPLES} are needed to fit")
        t = trace.t[rows]
        dts = np.diff(t)
        back = np.flatnonzero(dts <= 0.0)
        if back.size:
            raise TraceError(f"{where}: time is not strictly increasing at row {rows[back[0] + 1] + 1} "
                             f"(t = {t[back[0]]:.6g} then {t[back[0] + 1]:.6g})")
        dt = float(np.median(dts))
        off = np.flatnonzero(np.abs(dts - dt) > IRREGULAR_TOLERANCE * dt)
        if off.size:
            raise TraceError(f"{where}: irregular sampling at row {rows[off[0] + 1] + 1} (interval "
                             f"{dts[off[0]]:.6g} s, median {dt:.6g} s); resample to a uniform tick first")
        out.append(Series(seg, exp, t, trace.u[rows], trace.x[rows], dt))
    return out


def _from_columns(columns: dict, source: str, angle_unit: str) -> SegmentTrace:
    missing = [c for c in REQUIRED if c not in columns]
    if "u" not in columns and "duty" not in columns:
        missing.insert(1, "u (or duty)")
    if missing:
        raise TraceError(f"{source}: missing column(s) {', '.join(missing)}; the schema is "
                         f"t [s], u [shifted duty] or duty [%], x [rad], segment, optional experiment")
    if "u" in columns and "duty" in columns:
        raise TraceError(f"{source}: give either 'u' (shifted duty) or 'duty' (%), not both")
    u = np.asarray(columns["u"], np.float64) if "u" in columns else duty_to_shifted(np.asarray(columns["duty"], np.float64))
    if angle_unit not in ("rad", "deg"):
        raise TraceError(f"angle_unit must be 'rad' or 'deg', not {angle_unit!r}")
    x = np.asarray(columns["x"], np.float64)
    if angle_unit == "deg":
        x = x / DEG_PER_RAD
    return make_trace(columns["t"], u, x, columns["segment"], columns.get("experiment", 0), source)


def _csv_lines(path: Path, end: dict):
    """The text lines of a UTF-8 CSV (a byte-order mark is accepted); a clear error naming the
    line for bytes that are not UTF-8. Sets ``end["line_end"]``: whether the last line ends
    with a line break (a writer killed mid-write leaves a last line without one)."""
    end["line_end"] = True
    with path.open("rb") as f:
        for line_no, raw in enumerate(f, start=1):
            if line_no == 1 and raw.startswith(codecs.BOM_UTF8):
                raw = raw[len(codecs.BOM_UTF8):]
            end["line_end"] = raw.endswith(b"\n")
            try:
                yield raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise TraceError(f"{path}: line {line_no}: not UTF-8 text (byte {raw[exc.start]:#04x} at column "
                                 f"{exc.start + 1}); save the CSV as UTF-8") from None


def trim_torn_tail(path) -> int:
    """Cut a CSV trace back to its last line break; returns the bytes removed (0 if none).

    A process killed in the middle of a ``write`` leaves a partial last row (Linux stops a
    write at a page boundary when a fatal signal is pending). A writer appending to the file
    calls this first, so that its rows do not run on from that fragment; the fragment is
    not a sample (its cells are cut short). A file that is empty, or ends with a line break,
    is left as it is.
    """
    with open(path, "r+b") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return 0
        block = 1 << 16
        pos = size
        while pos > 0:
            start = max(0, pos - block)
            f.seek(start)
            chunk = f.read(pos - start)
            cut = chunk.rfind(b"\n")
            if cut >= 0:
                keep = start + cut + 1
                break
            pos = start
        else:
            keep = 0
        if keep < size:
            f.truncate(keep)
        return size - keep


def _read_csv(path: Path) -> dict:
    end: dict = {}
    reader = csv.reader(_csv_lines(path, end))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise TraceError(f"{path}: the file is empty") from None
    repeated = sorted({h for h in header if h and header.count(h) > 1})
    if repeated:
        raise TraceError(f"{path}: line 1: column(s) {', '.join(map(repr, repeated))} appear more than once")
    wanted = {name: header.index(name) for name in (*COLUMNS, "duty") if name in header}
    values = {name: [] for name in wanted}

    def take(line_no, row):
        if not row or all(not cell.strip() for cell in row):
            return
        for name, col in wanted.items():
            cell = row[col].strip() if col < len(row) else ""
            if not cell:
                raise TraceError(f"{path}: line {line_no}: empty value in column {name!r}")
            try:
                values[name].append(float(cell))
            except ValueError:
                raise TraceError(f"{path}: line {line_no}: column {name!r} holds {cell!r}, not a number") from None

    # Rows are taken one behind the reader: only the last can be a writer's torn row.
    held = None
    for numbered in enumerate(reader, start=2):
        if held is not None:
            take(*held)
        held = numbered
    if held is not None:
        line_no, row = held
        if not end["line_end"] and 0 < len(row) < len(header):
            # A writer killed mid-write: the cells it did write may be cut short too, so the
            # whole row goes (what came before it is intact).
            warnings.warn(f"{path}: line {line_no}: the last row is cut short ({len(row)} of {len(header)} columns "
                          f"and no line break, as a writer killed mid-write leaves it); it is left out", TraceWarning,
                          stacklevel=3)
        else:
            take(line_no, row)
    return {name: np.asarray(v) for name, v in values.items()}


def _read_npz(path: Path) -> dict:
    """The columns of an NPZ archive: plain real numeric arrays, one per column."""
    if not zipfile.is_zipfile(path):
        with path.open("rb") as f:
            head = f.read(6)
        what = "a .npy array renamed .npz" if head == b"\x93NUMPY" else "not a zip archive (truncated or another format)"
        raise TraceError(f"{path}: not a readable NPZ file: {what}; write one with numpy.savez")
    try:
        with np.load(path, allow_pickle=False) as data:
            columns = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise TraceError(f"{path}: not a readable NPZ file ({exc})") from None
    for name, arr in columns.items():
        if name not in (*COLUMNS, "duty"):
            continue
        if arr.dtype.names is not None or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise TraceError(f"{path}: column {name!r} is a {arr.dtype} array; give plain numbers (one array per "
                             f"column)")
        if np.iscomplexobj(arr):
            raise TraceError(f"{path}: column {name!r} is complex ({arr.dtype}); give real numbers")
        if arr.ndim != 1:
            raise TraceError(f"{path}: column {name!r} has shape {arr.shape}; give one value per sample (1-D)")
    return columns


def read_trace(path, *, angle_unit: str = "rad") -> SegmentTrace:
    """Read a trace from CSV or NPZ (by extension). ``angle_unit='deg'`` converts x."""
    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        columns = _read_csv(path)
    elif suffix == ".npz":
        columns = _read_npz(path)
    else:
        raise TraceError(f"{path}: unknown trace format {suffix!r}; use .csv or .npz")
    return _from_columns(columns, str(path), angle_unit)


def concat_traces(traces: Iterable[SegmentTrace]) -> SegmentTrace:
    """Join traces row-wise (series keep their own segment and experiment ids)."""
    traces = list(traces)
    if not traces:
        raise TraceError("no traces to join")
    return SegmentTrace(*(np.concatenate(cols) for cols in zip(*traces, strict=True)))


def write_trace(path, trace: SegmentTrace) -> Path:
    """Write a trace as CSV or NPZ (by extension), atomically (a temporary file, then rename)."""
    path = Path(path)
    check_trace(trace, str(path))
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".csv"):
        raise TraceError(f"{path}: unknown trace format {suffix!r}; use .csv or .npz")
    with atomic_path(path) as tmp:
        if suffix == ".npz":
            with tmp.open("wb") as f:
                np.savez(f, **trace._asdict())
        else:
            with tmp.open("w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(COLUMNS)
                for row in zip(*(c.tolist() for c in trace), strict=True):
                    writer.writerow([f"{row[0]:.9g}", f"{row[1]:.9g}", f"{row[2]:.9g}", row[3], row[4]])
    return path
