"""``tentacle fit``: read traces, fit every segment, recommend a reference model, write it back.

The numerics live in :mod:`segment` (:func:`segment.fit_segments`); this is the
front end: files in, a table or JSON out (the plot of data against the fitted response
is :func:`tentacle.viz.plot_fit`), and an optional segment configuration (TOML) holding the fitted
plants and the recommended reference model, which :func:`read_segment_config`
turns back into :class:`sims.PlantParams` for simulation.
"""

from __future__ import annotations

import math
import sys
import tomllib
from pathlib import Path
from typing import NamedTuple

import numpy as np

import segment
import sims
from segment import DEG_PER_RAD
from segment.internal import atomic_path

#: Experiment ids of the k-th file are offset by k times this, so files never share an experiment.
EXPERIMENT_ID_STRIDE = 1_000_000


class FitReport(NamedTuple):
    """Fits of every segment in some files, and the reference model they can all follow."""

    fits: list
    recommendation: segment.ReferenceRecommendation
    series: list

    def to_json(self) -> dict:
        return {"segments": [f.to_json() for f in self.fits], "reference_model": self.recommendation.to_json()}


def fit_files(paths, *, model: str = "step", estimate_delay: bool = True, asymmetric: bool = False,
              angle_unit: str = "rad", loss: str = "squared") -> FitReport:
    """Read trace files (CSV/NPZ, :mod:`segment._trace` schema) and fit each segment across all of them.

    A segment id that appears in several files is one segment: its experiments are
    fitted jointly. (Experiment ids are made distinct per file.) The same file given
    twice is an error (its samples would count double and shrink the standard errors).
    """
    if isinstance(paths, str | Path):  # one file, not the characters of its name
        paths = [paths]
    if not paths:
        raise ValueError("give at least one trace file")
    seen = {}
    for path in paths:
        key = Path(path).resolve()
        if key in seen:
            raise ValueError(f"{path}: the same file is given twice (as {seen[key]} too); its data would count double")
        seen[key] = path
    traces = []
    for k, path in enumerate(paths):
        trace = segment.read_trace(path, angle_unit=angle_unit)
        if trace.experiment.size and np.max(np.abs(trace.experiment)) >= EXPERIMENT_ID_STRIDE:
            raise ValueError(f"{path}: experiment ids must stay below {EXPERIMENT_ID_STRIDE} (ids of different "
                             f"files are kept apart by adding multiples of it), got {int(np.max(trace.experiment))}")
        traces.append(trace._replace(experiment=trace.experiment + EXPERIMENT_ID_STRIDE * k))
    series = segment.split_series(segment.concat_traces(traces), source=", ".join(str(p) for p in paths))
    fits = segment.fit_segments(series, model=model, asymmetric=asymmetric, estimate_delay=estimate_delay, loss=loss)
    return FitReport(fits, segment.recommend_reference_model(fits), series)


def _pm(value, std, scale=1.0, digits=4) -> str:
    if not math.isfinite(value):
        return "n/a"
    return f"{value * scale:.{digits}g} +/- {std * scale:.2g}" if math.isfinite(std) else f"{value * scale:.{digits}g}"


def fit_table_rows(report: FitReport) -> list[dict]:
    """Rows for the CLI table: one per segment, values with their standard errors."""
    rows = []
    for f in report.fits:
        rows.append({
            "segment": f.segment,
            "a1 [1/s^2]": _pm(f.a1, f.std["a1"]),
            "a2 [1/s]": _pm(f.a2, f.std["a2"]),
            "b": _pm(f.b, f.std["b"]),
            **({"b_neg": _pm(f.b_neg, f.std["b_neg"])} if f.asymmetric else {}),
            "delay [ms]": _pm(f.delay_s, f.std["delay_s"], 1e3, 3),
            "tau1 [ms]": _pm(f.tau1, f.std["tau1"], 1e3),
            "rms [deg]": f"{f.rms * DEG_PER_RAD:.3g}",
            "warnings": len(f.warnings),
        })
    return rows


def fitted_response(fit: segment.SegmentFit, s: segment.Series) -> np.ndarray:
    """The fitted model's angle [rad] on one series' samples, offset to its first sample's level."""
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        dt = jnp.asarray([s.dt])
        x = np.asarray(segment.simulate_output(fit.a1, fit.a2, fit.b, fit.b_neg, fit.delay_s,
                                               jnp.asarray(s.u[None]), dt))[0]
    # simulate_output starts at the first input's equilibrium; align the level to the data's start.
    return x - x[0] + float(np.mean(s.x[: max(1, min(20, s.x.size))]))


def _fitted_plant(fit: segment.SegmentFit) -> dict:
    """A fit's :class:`sims.PlantParams` fields: a1, a2, b, delay_s, and the chamber gains
    (``gain_pos = 1``, ``gain_neg`` relative to it)."""
    return {"a1": fit.a1, "a2": fit.a2, "b": fit.b, "delay_s": fit.delay_s, "gain_pos": 1.0,
            "gain_neg": fit.b_neg / fit.b}


def write_segment_config(report: FitReport, path) -> Path:
    """Write the fitted plants and the recommended reference model as TOML (atomically).

    ``[reference_model]`` holds a1m, a2m, bm; ``[segments.<id>]`` holds the fitted
    :class:`sims.PlantParams` fields (a1, a2, b, delay_s, gain_pos = 1 and gain_neg
    relative to the positive gain; the names ``tentacle fit --json`` uses) and their
    standard errors.
    """
    rec = report.recommendation
    lines = ["# Written by `tentacle fit`: fitted segment plants and a reference model they can all follow.",
             "[reference_model]", f"a1m = {rec.a1m!r}", f"a2m = {rec.a2m!r}"]
    if math.isnan(rec.bm):  # TOML has no null: leave b_m out, and say why
        lines += [f"# no b_m: {reason}" for reason in rec.reasons]
    else:
        lines.append(f"bm = {rec.bm!r}")
    lines.append("")
    for f in report.fits:
        values = _fitted_plant(f)
        stds = {"a1_std": f.std["a1"], "a2_std": f.std["a2"], "b_std": f.std["b"],
                "delay_s_std": f.std["delay_s"]}
        lines.append(f"[segments.{f.segment}]")
        lines += [f"{k} = {float(v)!r}" for k, v in values.items()]
        lines += [f"{k} = {float(v)!r}" if math.isfinite(v) else f"{k} = inf" for k, v in stds.items()]
        lines.append(f"rms_rad = {f.rms!r}")
        lines.append(f"warnings = {len(f.warnings)}")
        lines.append("")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines))
    return path


def fitted_description(report: FitReport, base=None):
    """The tentacle description ``base`` (a path, a :class:`tentacle.Tentacle`, or None: the
    shipped one) with each fitted segment's plant replaced by its fit: a1, a2, b, delay_s,
    gain_pos = 1 and gain_neg (:func:`write_segment_config`'s fields; the plant's other fields,
    which a fit does not estimate, stay as ``base`` gives them). Segment ``k`` of the traces is
    segment ``k`` of the tentacle, base to tip; ``ValueError`` naming the segment when the
    traces hold a segment the tentacle does not have, or a fit that is not finite."""
    from ._description import Tentacle, read_tentacle

    tentacle = base if isinstance(base, Tentacle) else read_tentacle(base)
    n_seg = len(tentacle.lengths_m)
    plants = {k: np.array(np.broadcast_to(np.asarray(v, float), (n_seg,))) for k, v in tentacle.plants._asdict().items()}
    for f in report.fits:
        if not 0 <= f.segment < n_seg:
            raise ValueError(f"the traces hold segment {f.segment}; the tentacle {tentacle.name!r} has segments "
                             f"0..{n_seg - 1}")
        for key, value in _fitted_plant(f).items():
            if not math.isfinite(float(value)):
                raise ValueError(f"the fit of segment {f.segment} has {key} = {float(value)!r}")
            plants[key][f.segment] = float(value)
    return tentacle._replace(plants=sims.plant_params(**plants))


#: The plant fields of a ``[segments.<id>]`` table: the first four required, the gains 1 if absent.
CONFIG_PLANT_FIELDS = ("a1", "a2", "b", "delay_s", "gain_pos", "gain_neg")


def read_segment_config(path) -> tuple[list[int], sims.PlantParams, dict]:
    """Read a segment configuration: ``(segment ids, PlantParams (N,), reference model dict)``.

    The file :func:`write_segment_config` writes: UTF-8 (a byte-order mark allowed) TOML,
    ``[segments.<id>]`` tables with an integer id and finite numbers for the plant fields
    (:data:`CONFIG_PLANT_FIELDS`), and an optional ``[reference_model]`` table. Any other
    shape is a ``ValueError`` naming the file, the entry and the key.
    """
    path = Path(path)
    try:
        config = tomllib.loads(path.read_bytes().decode("utf-8-sig"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # TOMLDecodeError is a ValueError
        raise ValueError(f"{path}: not a readable segment configuration ({exc})") from None
    segments = config.get("segments")
    if not isinstance(segments, dict) or not segments:
        raise ValueError(f"{path}: no [segments.<id>] tables")
    reference = config.get("reference_model", {})
    if not isinstance(reference, dict):
        raise ValueError(f"{path}: reference_model must be a table ([reference_model]), got {type(reference).__name__}")
    ids, columns = [], {k: [] for k in CONFIG_PLANT_FIELDS}
    for key, table in segments.items():
        entry = f"segments.{key}"
        try:
            sid = int(key)
        except ValueError:
            raise ValueError(f"{path}: {entry}: the segment id must be an integer, got {key!r}") from None
        if sid in ids:
            raise ValueError(f"{path}: {entry}: segment {sid} is given twice")
        if not isinstance(table, dict):
            raise ValueError(f"{path}: {entry} must be a table ([{entry}] with a1, a2, b, delay_s), "
                             f"got {type(table).__name__} {table!r}")
        missing = [k for k in CONFIG_PLANT_FIELDS[:4] if k not in table]
        if missing:
            raise ValueError(f"{path}: {entry} lacks {', '.join(missing)}")
        for k in CONFIG_PLANT_FIELDS:
            value = table.get(k, 1.0)
            # abs() <= the largest float: false for NaN, inf and an integer too large for a float
            if isinstance(value, bool) or not isinstance(value, int | float) or not abs(value) <= sys.float_info.max:
                raise ValueError(f"{path}: {entry}.{k} must be a finite number, got {value!r}")
            columns[k].append(float(value))
        ids.append(sid)
    try:
        plants = sims.plant_params(**{k: np.asarray(v) for k, v in columns.items()})
    except ValueError:
        for n, sid in enumerate(ids):  # name the entry (a file holds a few segments: one check each)
            try:
                sims.plant_params(**{k: v[n] for k, v in columns.items()})
            except ValueError as exc:
                raise ValueError(f"{path}: segments.{sid}: {exc}") from None
        raise
    return ids, plants, dict(reference)
