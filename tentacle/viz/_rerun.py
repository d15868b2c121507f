"""Rerun recordings of simulated traces (the only module that imports rerun)."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import rerun as rr

from segment import rad_to_deg

#: Signals written per actuator: (entity name, trace field, is an angle).
_SIGNALS = (("x_deg", "x", True), ("x_m_deg", "x_m", True), ("reference", "reference", False),
            ("theta", "theta", False), ("duty_pct", "duty", False))


def _save(rec, partial: Path) -> None:
    """``rec`` streamed into ``partial``; rerun's failure to create it (a ``RuntimeError``) as the
    ``OSError`` it is, so that a command reports it in one line."""
    try:
        rec.save(str(partial))
    except RuntimeError as exc:
        raise OSError(errno.EIO, f"cannot write the recording ({exc})", str(partial)) from None


class TraceRecorder:
    """Stream trace chunks into a ``.rrd`` file as they are simulated.

    Entities: ``actuators/<label>/<signal>`` on the ``sim_time`` timeline [s]. Angles
    are written in degrees for reading; the reference too when it is an angle, else
    in duty units. ``labels`` name the rows of the fields :meth:`append` gets. Use as a
    context manager.

    The recording grows in ``<path>.part``, each :meth:`append` flushed to disk, so a
    process that is killed keeps every chunk recorded before it there. Leaving the
    block normally, or by Ctrl-C / SIGTERM (a ``BaseException`` that is not an
    ``Exception``), closes it and renames it to ``path``; an error leaves the ``.part``
    so that a failed run never replaces a good recording under the final name.
    """

    def __init__(self, path, labels, *, reference_is_angle: bool = True, application_id: str = "tentacle",
                 recording_id: str | None = None):
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.labels = [str(label) for label in labels]
        self.reference_is_angle = reference_is_angle
        self._closed = False
        #: Whether the recording took its final name (:meth:`close` with ``keep``).
        self.kept = False
        # One recording id shared by the parts that processes of one job write: the viewer
        # shows them as one recording (``rerun sim.p*.rrd``), ``rerun rrd merge`` joins them.
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id)
        _save(self._rec, self.partial_path)
        for label in self.labels:
            for name, _, _ in _SIGNALS:
                self._rec.log(f"actuators/{label}/{name}", rr.SeriesLines(names=name), static=True)

    def append(self, t, fields: dict) -> None:
        """Write samples at times ``t`` ``(R,)``; ``fields`` maps trace fields to ``(N, R)``."""
        times = [rr.TimeColumn("sim_time", duration=np.asarray(t, np.float64))]
        for name, field, is_angle in _SIGNALS:
            values = np.asarray(fields[field], np.float64)
            if values.shape[0] != len(self.labels):
                raise ValueError(f"{values.shape[0]} actuators in {field!r} for {len(self.labels)} labels")
            if is_angle or (field == "reference" and self.reference_is_angle):
                values = rad_to_deg(values)
            for label, row in zip(self.labels, values):
                self._rec.send_columns(f"actuators/{label}/{name}", indexes=times,
                                       columns=rr.Scalars.columns(scalars=row))
        self._rec.flush()

    def close(self, keep: bool = True) -> None:
        """Flush and close; ``keep``: move the recording to its final name. Once: later
        calls (the ``with`` block's end after an early close) do nothing."""
        if self._closed:
            return
        self._closed = True
        self._rec.flush()
        self._rec.disconnect()
        if keep:
            self.partial_path.replace(self.path)
            self.kept = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(keep=exc_type is None or not issubclass(exc_type, Exception))
        return False


def write_trace_rrd(trace, path, *, labels=None, reference_is_angle: bool = True) -> Path:
    """Write a whole :class:`sims.Trace` to ``path`` (see :class:`TraceRecorder`)."""
    n = trace.x.shape[0]
    labels = [str(i) for i in range(n)] if labels is None else list(labels)
    if len(labels) != n:
        raise ValueError(f"{len(labels)} labels for {n} actuators")
    with TraceRecorder(path, labels, reference_is_angle=reference_is_angle) as recorder:
        recorder.append(trace.t, {field: getattr(trace, field) for _, field, _ in _SIGNALS})
    return Path(path)


#: Per-segment colors (RGB), cycled: the 3D view and the time series use the same one.
SEGMENT_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                  (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
#: Signals written per segment of the tentacle view: (entity name, what it is).
TENTACLE_SIGNALS = ("x_deg", "x_m_deg", "x_d_deg", "theta", "duty_pct")


def write_tentacle_rrd(path, t, backbones, tips, goal, signals: dict, *, frame_every: int = 2,
                       application_id: str = "tentacle") -> Path:
    """A tentacle over time, headless, in ``path`` (written as ``<path>.part``, renamed at the end).

    Args:
        t: sample times [s] ``(R,)``.
        backbones: points along each segment ``(R, S, P, 3)`` [m]: one line strip per
            segment (``tentacle/segments/<i>``), drawn every ``frame_every``-th sample.
        tips: the tip ``(R, 3)`` [m] (``tentacle/tip``, and its path so far as
            ``tentacle/tip_path``); ``goal``: the goal ``(R, 3)`` (``tentacle/goal``, NaN where none).
        signals: ``x``, ``x_m``, ``x_d`` [rad], ``theta`` [-], ``duty`` [%], each ``(R, S)``,
            sent as ``segments/<i>/<signal>`` with one ``send_columns`` call per signal.
    """
    path = Path(path)
    partial = path.with_name(path.name + ".part")
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    _save(rec, partial)
    try:
        n_seg = backbones.shape[1]
        frames = np.arange(0, len(t), max(1, int(frame_every)))
        frame_time = [rr.TimeColumn("sim_time", duration=np.asarray(t, np.float64)[frames])]
        ones = [1] * len(frames)
        for i in range(n_seg):
            color = SEGMENT_COLORS[i % len(SEGMENT_COLORS)]
            rec.log(f"tentacle/segments/{i}", rr.LineStrips3D.from_fields(colors=[color], radii=[0.004]),
                    static=True)
            strips = rr.LineStrips3D.columns(strips=list(np.asarray(backbones[frames, i], np.float32)))
            rec.send_columns(f"tentacle/segments/{i}", indexes=frame_time, columns=strips.partition(ones))
        rec.send_columns("tentacle/tip", indexes=frame_time,
                         columns=rr.Points3D.columns(positions=np.asarray(tips[frames], np.float32)).partition(ones))
        has_goal = np.all(np.isfinite(goal[frames]), axis=1)
        if np.any(has_goal):
            goal_time = [rr.TimeColumn("sim_time", duration=np.asarray(t, np.float64)[frames[has_goal]])]
            rec.log("tentacle/goal", rr.Points3D.from_fields(colors=[(255, 255, 255)], radii=[0.008]), static=True)
            rec.send_columns("tentacle/goal", indexes=goal_time, columns=rr.Points3D.columns(
                positions=np.asarray(goal[frames[has_goal]], np.float32)).partition([1] * int(has_goal.sum())))
            rec.log("tentacle/goal_path", rr.LineStrips3D([np.asarray(goal[np.all(np.isfinite(goal), axis=1)],
                                                                     np.float32)], colors=[(200, 200, 200)]),
                    static=True)
        rec.log("tentacle/tip_path", rr.LineStrips3D([np.asarray(tips, np.float32)], colors=[(255, 215, 0)]),
                static=True)
        times = [rr.TimeColumn("sim_time", duration=np.asarray(t, np.float64))]
        values = {"x_deg": rad_to_deg(signals["x"]), "x_m_deg": rad_to_deg(signals["x_m"]),
                  "x_d_deg": rad_to_deg(signals["x_d"]), "theta": signals["theta"], "duty_pct": signals["duty"]}
        for i in range(n_seg):
            color = SEGMENT_COLORS[i % len(SEGMENT_COLORS)]
            for name in TENTACLE_SIGNALS:
                entity = f"segments/{i}/{name}"
                rec.log(entity, rr.SeriesLines(names=name, colors=[color]), static=True)
                rec.send_columns(entity, indexes=times,
                                 columns=rr.Scalars.columns(scalars=np.asarray(values[name][:, i], np.float64)))
        rec.flush()
    finally:
        rec.disconnect()
    partial.replace(path)
    return path


#: Deployed telemetry written per segment: (entity name, telemetry field, is an angle).
_TELEMETRY_SIGNALS = (("x_deg", "x", True), ("x_m_deg", "x_m", True), ("u_c", "u_c", False),
                      ("theta", "theta", False), ("duty_pct", "duty", False))


class TelemetryRecorder:
    """Deployed segments' telemetry into a ``.rrd`` file (the coordinator's ``--rrd``).

    Entities ``segments/<id>/<signal>`` on the ``tick_time`` timeline (each segment's own
    tick times [s]). Batches are buffered and sent with ``send_columns`` on :meth:`flush`
    (the coordinator flushes twice a second): one call per signal and flush, not per tick.
    Written to ``<path>.part`` and renamed to ``path`` on :meth:`close`.
    """

    def __init__(self, path, dt: float, application_id: str = "tentacle-deploy"):
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.dt = float(dt)
        self._rec = rr.RecordingStream(application_id)
        _save(self._rec, self.partial_path)
        self._pending: dict[int, list] = {}

    def log(self, segment_id: int, first_tick: int, samples) -> None:
        if segment_id not in self._pending:
            self._pending[segment_id] = []
            for name, _, _ in _TELEMETRY_SIGNALS:
                self._rec.log(f"segments/{segment_id}/{name}", rr.SeriesLines(names=name), static=True)
        self._pending[segment_id].append((first_tick, samples))

    def flush(self) -> None:
        for sid, batches in self._pending.items():
            if not batches:
                continue
            t = np.concatenate([(first + np.arange(s.size)) * self.dt for first, s in batches])
            samples = np.concatenate([s for _, s in batches])
            times = [rr.TimeColumn("tick_time", duration=t)]
            for name, field, is_angle in _TELEMETRY_SIGNALS:
                values = np.asarray(samples[field], np.float64)
                self._rec.send_columns(f"segments/{sid}/{name}", indexes=times,
                                       columns=rr.Scalars.columns(scalars=rad_to_deg(values) if is_angle else values))
            batches.clear()
        self._rec.flush()

    def close(self) -> None:
        self.flush()
        self._rec.disconnect()
        self.partial_path.replace(self.path)
