"""Rerun recordings of simulated traces (the only module that imports rerun)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from segment import rad_to_deg

#: Signals written per actuator, with the unit shown in the viewer.
_SIGNALS = (("x_deg", "x", True), ("x_m_deg", "x_m", True), ("reference", "reference", False),
            ("theta", "theta", False), ("duty_pct", "duty", False))


def write_trace_rrd(trace, path, *, labels=None, reference_is_angle: bool = True,
                    application_id: str = "tentacle") -> Path:
    """Write every actuator's recorded signals to a ``.rrd`` file with bulk ``send_columns``.

    Entities: ``actuators/<label>/<signal>`` on the ``sim_time`` timeline [s]. Angles
    are written in degrees for reading; the reference is in degrees when it is an
    angle, else in duty units. Returns the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = trace.x.shape[0]
    labels = [str(i) for i in range(n)] if labels is None else [str(label) for label in labels]
    if len(labels) != n:
        raise ValueError(f"{len(labels)} labels for {n} actuators")
    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    try:
        times = [rr.TimeColumn("sim_time", duration=np.asarray(trace.t, np.float64))]
        for i, label in enumerate(labels):
            for name, field, is_angle in _SIGNALS:
                values = np.asarray(getattr(trace, field)[i], np.float64)
                if is_angle or (field == "reference" and reference_is_angle):
                    values = rad_to_deg(values)
                entity = f"actuators/{label}/{name}"
                rec.log(entity, rr.SeriesLines(names=name), static=True)
                rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
        rec.flush()
    finally:
        rec.disconnect()
    return path
