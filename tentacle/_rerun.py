"""Rerun recordings of simulated traces (the only module that imports rerun)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from segment import rad_to_deg

#: Signals written per actuator: (entity name, trace field, is an angle).
_SIGNALS = (("x_deg", "x", True), ("x_m_deg", "x_m", True), ("reference", "reference", False),
            ("theta", "theta", False), ("duty_pct", "duty", False))


class TraceRecorder:
    """Stream trace chunks into a ``.rrd`` file as they are simulated.

    Entities: ``actuators/<label>/<signal>`` on the ``sim_time`` timeline [s]. Angles
    are written in degrees for reading; the reference too when it is an angle, else
    in duty units. Use as a context manager.

    The recording grows in ``<path>.part``, each :meth:`append` flushed to disk, so a
    process that is killed keeps every chunk recorded before it there. Leaving the
    block normally, or by Ctrl-C / SIGTERM (a ``BaseException`` that is not an
    ``Exception``), closes it and renames it to ``path``; an error leaves the ``.part``
    so that a failed run never replaces a good recording under the final name.
    """

    def __init__(self, path, labels, *, reference_is_angle: bool = True, application_id: str = "tentacle"):
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.labels = [str(label) for label in labels]
        self.reference_is_angle = reference_is_angle
        self._rec = rr.RecordingStream(application_id)
        self._rec.save(str(self.partial_path))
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
        """Flush and close; ``keep``: move the recording to its final name."""
        self._rec.flush()
        self._rec.disconnect()
        if keep:
            self.partial_path.replace(self.path)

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
