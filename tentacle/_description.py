"""The tentacle description: a TOML file of segments in order, read with ``tomllib``.

Top level: ``name``, ``gravity_m_s2`` (3 numbers, the direction and size of gravity in
the base frame, whose backbone starts along +z), ``tip_payload_kg``, and one
``[[segment]]`` table per segment, base to tip::

    [[segment]]
    length_m = 0.12          # arc length [m], > 0
    twist_deg = 90.0         # bending plane about the backbone, relative to the previous segment's
    mass_kg = 0.035          # > 0; lumped at the previous segment's tip (its connector)
    stiffness_nm_per_rad = 0.4   # optional, > 0: bending stiffness (default: tentacle._dynamics.default_stiffness)
    range_deg = [-90, 90]    # bending range (the sensor reads at most +/- 180 deg)
    plant = { population_seed = 3 }          # or explicit a1, a2, b, delay_s, ... (sims.PlantParams names),
                                             # or { fit_file = "segments.toml", fit_segment = 4 }
    controller = { bm = 100.0, gamma_paper = 0.005 }   # a1m, a2m, bm, gamma_paper, theta_*, duty_*, hold_s

``fit_file`` is the file ``tentacle fit --write-config`` writes, used as it is (a
relative path is read from the description's directory). Degrees in the file, radians
inside. Every defect is a :class:`DescriptionError` naming the file, the key and,
where it can be found, the line.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

import segment
import sims
from segment.internal import atomic_path, check_positive_int

from ._dynamics import default_stiffness

#: The description shipped with the package (8 heterogeneous segments).
DEFAULT_DESCRIPTION = Path(__file__).parent / "data" / "tentacle8.toml"
TOP_KEYS = {"name", "gravity_m_s2", "tip_payload_kg", "segment"}
SEGMENT_KEYS = {"length_m", "twist_deg", "mass_kg", "stiffness_nm_per_rad", "range_deg", "plant", "controller"}
REQUIRED_SEGMENT_KEYS = ("length_m", "mass_kg", "range_deg")
PLANT_KEYS = set(sims.PlantParams._fields)
PLANT_SOURCE_KEYS = {"population_seed", "population_index", "fit_file", "fit_segment"}
CONTROLLER_KEYS = {"a1m", "a2m", "bm", "gamma_paper", "theta_init", "theta_min", "theta_max", "duty_min",
                   "duty_max", "hold_s"}
#: The largest bending range [deg]: the curvature sensor reads angles within +/- 180 deg.
MAX_RANGE_DEG = 180.0


class DescriptionError(ValueError):
    """A tentacle description that cannot be used; the message names the file, key and line."""


class Tentacle(NamedTuple):
    """A tentacle, S segments base to tip; SI units, arrays ``(S,)`` unless said.

    Attributes:
        name: its name.
        lengths_m, twists_rad, masses_kg: geometry and mass per segment.
        stiffness_nm_per_rad: bending stiffness per segment [N m/rad] (given, or
            :func:`tentacle._dynamics.default_stiffness`).
        ranges_rad: bending range per segment, ``(S, 2)``.
        plants: :class:`sims.PlantParams` with leading axis ``(S,)``.
        controllers: :class:`segment.ControllerParams` with leading axis ``(S,)``.
        gravity_m_s2: ``(3,)`` in the base frame; ``tip_payload_kg``: a mass at the tip.
        source: the file it came from.
    """

    name: str
    lengths_m: np.ndarray
    twists_rad: np.ndarray
    masses_kg: np.ndarray
    stiffness_nm_per_rad: np.ndarray
    ranges_rad: np.ndarray
    plants: sims.PlantParams
    controllers: segment.ControllerParams
    gravity_m_s2: np.ndarray
    tip_payload_kg: float
    source: str


def _line(text: str, index: int | None, key: str) -> str:
    """``", line N"`` of ``key`` in segment ``index`` (or at the top level), where it can be found."""
    lines = text.splitlines()
    start, end = 0, len(lines)
    headers = [i for i, ln in enumerate(lines) if re.match(r"\s*\[\[\s*segment\s*\]\]", ln)]
    if index is not None and index < len(headers):
        start = headers[index]
        end = headers[index + 1] if index + 1 < len(headers) else len(lines)
    elif index is None and headers:
        end = headers[0]
    pattern = re.compile(rf"^\s*{re.escape(key)}\s*=|[{{,]\s*{re.escape(key)}\s*=")
    for i in range(start, end):
        if pattern.search(lines[i]):
            return f", line {i + 1}"
    return f", line {start + 1}" if index is not None and index < len(headers) else ""


class _Reader:
    def __init__(self, path: Path, text: str):
        self.path, self.text = path, text

    def fail(self, where: str, index: int | None, key: str, why: str):
        raise DescriptionError(f"{self.path}{_line(self.text, index, key)}: {where}{key}: {why}")

    def number(self, table: dict, key: str, where: str, index, *, positive=False, default=None) -> float:
        if key not in table:
            if default is None:
                self.fail(where, index, key, "missing")
            return float(default)
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(where, index, key, f"must be a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            self.fail(where, index, key, f"must be finite, got {value!r}")
        if positive and value <= 0:
            self.fail(where, index, key, f"must be > 0, got {value!r}")
        return float(value)

    def unknown(self, table: dict, allowed: set, where: str, index) -> None:
        for key in table:
            if key not in allowed:
                self.fail(where, index, key, f"unknown key (known: {', '.join(sorted(allowed))})")


def read_tentacle(path=None) -> Tentacle:
    """Read and check a tentacle description (default: :data:`DEFAULT_DESCRIPTION`)."""
    path = Path(DEFAULT_DESCRIPTION if path is None else path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DescriptionError(f"{path}: cannot read the tentacle description ({exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(f"{path}: not valid TOML ({exc})") from None
    r = _Reader(path, text)
    r.unknown(doc, TOP_KEYS, "", None)
    segments = doc.get("segment")
    if not isinstance(segments, list) or not segments or not all(isinstance(s, dict) for s in segments):
        raise DescriptionError(f"{path}: no [[segment]] tables (one per segment, base to tip)")
    name = doc.get("name", path.stem)
    if not isinstance(name, str):
        r.fail("", None, "name", "must be a string")
    gravity = doc.get("gravity_m_s2", [0.0, 0.0, -9.81])
    if not (isinstance(gravity, list) and len(gravity) == 3 and all(
            isinstance(g, int | float) and not isinstance(g, bool) and math.isfinite(g) for g in gravity)):
        r.fail("", None, "gravity_m_s2", f"must be 3 finite numbers [m/s^2], got {gravity!r}")
    payload = r.number(doc, "tip_payload_kg", "", None, default=0.0)
    if payload < 0:
        r.fail("", None, "tip_payload_kg", f"must be >= 0, got {payload!r}")

    rows, plants, controls = [], [], []
    for i, seg in enumerate(segments):
        where = f"segment {i}: "
        r.unknown(seg, SEGMENT_KEYS, where, i)
        for key in REQUIRED_SEGMENT_KEYS:
            if key not in seg:
                r.fail(where, i, key, "missing")
        length = r.number(seg, "length_m", where, i, positive=True)
        mass = r.number(seg, "mass_kg", where, i, positive=True)
        twist = r.number(seg, "twist_deg", where, i, default=0.0)
        stiffness = (r.number(seg, "stiffness_nm_per_rad", where, i, positive=True)
                     if "stiffness_nm_per_rad" in seg else math.nan)
        rng = seg["range_deg"]
        if not (isinstance(rng, list) and len(rng) == 2 and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in rng)):
            r.fail(where, i, "range_deg", f"must be [low, high] in degrees, got {rng!r}")
        if not -MAX_RANGE_DEG <= rng[0] < rng[1] <= MAX_RANGE_DEG:
            r.fail(where, i, "range_deg", f"must satisfy -{MAX_RANGE_DEG:g} <= low < high <= {MAX_RANGE_DEG:g} "
                                          f"(the sensor reads at most +/- 180 deg), got {rng!r}")
        rows.append((length, math.radians(twist), mass, stiffness, math.radians(rng[0]), math.radians(rng[1])))
        plants.append(_plant(r, seg.get("plant", {}), where, i))
        controls.append(_controller(r, seg.get("controller", {}), where, i))
    lengths, twists, masses, stiffness, low, high = (np.array(c) for c in zip(*rows))
    plant_params = sims.plant_params(**{k: np.array([p[k] for p in plants]) for k in sims.PlantParams._fields})
    for i, (plant, control) in enumerate(zip(plants, controls)):
        reach = static_reach_rad(plant, control)
        if rows[i][4] < -reach[0] - 1e-9 or rows[i][5] > reach[1] + 1e-9:
            r.fail(f"segment {i}: ", i, "range_deg", f"[{math.degrees(rows[i][4]):g}, {math.degrees(rows[i][5]):g}] "
                                                   f"deg goes beyond what the segment can hold: "
                                                   f"[{-math.degrees(reach[0]):.1f}, {math.degrees(reach[1]):.1f}] deg "
                                                   "(its plant at the duty clamp, and its reference model at the u_c "
                                                   "limit, whichever is less)")
    given = np.isfinite(stiffness)
    stiffness = np.where(given, stiffness, default_stiffness(lengths, masses, payload, np.asarray(plant_params.a1),
                                                             gravity))
    fields = {k: np.array([c[k] for c in controls]) for k in controls[0]}
    try:
        controllers = segment.controller_params(**fields)
    except ValueError as exc:
        raise DescriptionError(f"{path}: controller: {exc}") from None
    return Tentacle(name, lengths, twists, masses, stiffness, np.stack([low, high], 1), plant_params, controllers,
                    np.asarray(gravity, float), payload, str(path))


def static_reach_rad(plant: dict, control: dict) -> tuple[float, float]:
    """The largest steady bend [rad] a segment holds (negative side, positive side), unloaded:
    its plant at the duty clamp (``b m / a1``, ``m`` through the chamber gains, bias and
    moment limit), and its reference model at the u_c limit (``b_m u_c,max / a1m``),
    whichever is less."""
    span = segment.DUTY_MAX - segment.DUTY_CENTER
    sides = []
    for sign, gain, duty in ((-1.0, plant["gain_neg"], control["duty_min"]), (1.0, plant["gain_pos"],
                                                                             control["duty_max"])):
        u = gain * min(span, abs(duty - segment.DUTY_CENTER)) * sign + plant["bias_duty"]
        moment = float(sims.soft_limit(np.float32(u), np.float32(plant["moment_limit"])))  # as the loop, in float32
        model = control["bm"] * segment.UC_LIMIT / control["a1m"]
        sides.append(min(max(sign * moment, 0.0) * plant["b"] / plant["a1"], model))
    return sides[0], sides[1]


def _plant(r: _Reader, table, where: str, i: int) -> dict:
    """One segment's plant parameters (every :class:`sims.PlantParams` field)."""
    if not isinstance(table, dict):
        r.fail(where, i, "plant", "must be a table")
    r.unknown(table, PLANT_KEYS | PLANT_SOURCE_KEYS, where + "plant.", i)
    sources = [k for k in ("population_seed", "fit_file") if k in table]
    if len(sources) > 1:
        r.fail(where + "plant.", i, sources[1], "give population_seed or fit_file, not both")
    if "population_seed" in table:
        seed = table["population_seed"]
        index = table.get("population_index", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or not isinstance(index, int) or index < 0:
            r.fail(where + "plant.", i, "population_seed", "population_seed and population_index must be integers")
        try:
            drawn = sims.sample_population(index + 1, seed=seed)
        except ValueError as exc:
            r.fail(where + "plant.", i, "population_seed", str(exc))
        base = {k: float(np.asarray(v)[index]) for k, v in drawn._asdict().items()}
    elif "fit_file" in table:
        base = _fitted_plant(r, table, where, i)
    else:
        base = {k: float(np.asarray(v)) for k, v in sims.plant_params()._asdict().items()}
    for key in PLANT_KEYS & set(table):
        base[key] = r.number(table, key, where + "plant.", i)
    try:
        sims.plant_params(**base)
    except ValueError as exc:
        r.fail(where + "plant.", i, str(exc).split(" ")[0], str(exc))
    return base


def _fitted_plant(r: _Reader, table: dict, where: str, i: int) -> dict:
    from tentacle._fit import read_segment_config

    file = Path(str(table["fit_file"]))
    file = file if file.is_absolute() else r.path.parent / file
    try:
        ids, fitted, _ = read_segment_config(file)
    except ValueError as exc:
        r.fail(where + "plant.", i, "fit_file", str(exc))
    wanted = table.get("fit_segment", ids[0] if len(ids) == 1 else None)
    if wanted not in ids:
        r.fail(where + "plant.", i, "fit_segment", f"give one of the fitted segments {ids}, got {wanted!r}")
    k = ids.index(wanted)
    return {name: float(np.asarray(v)[k]) for name, v in fitted._asdict().items()}


def _controller(r: _Reader, table, where: str, i: int) -> dict:
    if not isinstance(table, dict):
        r.fail(where, i, "controller", "must be a table")
    r.unknown(table, CONTROLLER_KEYS, where + "controller.", i)
    defaults = dict(a1m=segment.A1M_PAPER, a2m=segment.A2M_PAPER, bm=segment.BM_STEP_PAPER, gamma_paper=0.005,
                    theta_init=1.0, theta_min=0.0, theta_max=10.0, duty_min=segment.DUTY_MIN,
                    duty_max=segment.DUTY_MAX, hold_s=0.05)
    values = {k: r.number(table, k, where + "controller.", i, default=v) for k, v in defaults.items()}
    for key in ("duty_min", "duty_max"):
        if not segment.DUTY_MIN <= values[key] <= segment.DUTY_MAX:
            r.fail(where + "controller.", i, key, f"must lie within the valves' {segment.DUTY_MIN:g}-"
                                                  f"{segment.DUTY_MAX:g} %, got {values[key]:g}")
    return values


def resize(tentacle: Tentacle, n_segments: int, seed: int = 0) -> Tentacle:
    """The first ``n_segments`` of ``tentacle``; more than it has repeat its last segment
    (geometry, mass, stiffness, range, controller), with plants drawn from the fabrication
    population (``seed``)."""
    n = check_positive_int("n_segments", n_segments)
    s = len(tentacle.lengths_m)
    pick = np.minimum(np.arange(n), s - 1)

    def take(a):
        a = np.asarray(a)
        return a[pick] if a.ndim else a  # shared settings (the tick dt) stay scalars

    plants = jax.tree.map(take, tentacle.plants)
    if n > s:
        drawn = sims.sample_population(n, seed=seed)
        plants = jax.tree.map(lambda a, d: np.where(np.arange(n) < s, np.asarray(a), np.asarray(d)), plants, drawn)
    return tentacle._replace(lengths_m=take(tentacle.lengths_m), twists_rad=take(tentacle.twists_rad),
                             masses_kg=take(tentacle.masses_kg),
                             stiffness_nm_per_rad=take(tentacle.stiffness_nm_per_rad),
                             ranges_rad=take(tentacle.ranges_rad), plants=plants,
                             controllers=jax.tree.map(take, tentacle.controllers))


def batch_plants(tentacle: Tentacle, batch: int, seed: int) -> sims.PlantParams:
    """``(S, batch)`` plants: tentacle 0 as described; the others with each segment's a1, a2
    and b scaled by a fabrication draw (:func:`sims.sample_population`, relative to the
    identified actuator) and its other traits (dead time, asymmetry, bias, moment limit,
    drift, noise) drawn from the same population."""
    s = len(tentacle.lengths_m)
    nominal = jax.tree.map(lambda a: np.repeat(np.asarray(a, float)[:, None], batch, 1), tentacle.plants)
    if batch == 1:
        return sims.plant_params(**nominal._asdict())
    drawn = jax.tree.map(lambda a: np.asarray(a, float).reshape(s, batch), sims.sample_population(s * batch, seed))
    fields = dict(drawn._asdict())
    for key, ref in (("a1", segment.A1_IDENTIFIED), ("a2", segment.A2_IDENTIFIED), ("b", segment.B_IDENTIFIED)):
        fields[key] = getattr(nominal, key) * getattr(drawn, key) / ref
    fields = {k: np.where(np.arange(batch)[None, :] == 0, getattr(nominal, k), v) for k, v in fields.items()}
    return sims.plant_params(**fields)


def _toml_value(value) -> str:
    """One TOML value: a string, a finite number (``repr``: round-trips float64), or a list."""
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(v) for v in np.asarray(value).tolist()) + "]"
    value = float(value)
    if not math.isfinite(value):
        raise DescriptionError(f"cannot write {value!r}: a description holds finite numbers only")
    return repr(value)


def write_tentacle(tentacle: Tentacle, path) -> Path:
    """Write ``tentacle`` as a description that :func:`read_tentacle` reads back to the same values.

    Every segment is written in full: its geometry (degrees in the file, as the reader takes
    them), its stiffness, its plant as explicit :class:`sims.PlantParams` values and its
    controller (the paper's gamma, :func:`segment.gamma_to_paper`). The file is written to a
    temporary name and renamed, so an existing file is replaced whole or not at all.
    """
    s = len(tentacle.lengths_m)
    plants = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a, float), (s,)), tentacle.plants)
    ctrl = tentacle.controllers
    control = {"a1m": ctrl.model.a1m, "a2m": ctrl.model.a2m, "bm": ctrl.model.bm, "hold_s": ctrl.model.hold_s,
               "gamma_paper": segment.gamma_to_paper(np.asarray(ctrl.gamma, float)), "theta_init": ctrl.theta_init,
               "theta_min": ctrl.theta_min, "theta_max": ctrl.theta_max, "duty_min": ctrl.duty_min,
               "duty_max": ctrl.duty_max}
    control = {k: np.broadcast_to(np.asarray(v, float), (s,)) for k, v in control.items()}
    lines = [f"name = {_toml_value(tentacle.name)}", f"gravity_m_s2 = {_toml_value(tentacle.gravity_m_s2)}",
             f"tip_payload_kg = {_toml_value(tentacle.tip_payload_kg)}"]
    for i in range(s):
        plant = ", ".join(f"{k} = {_toml_value(getattr(plants, k)[i])}" for k in sims.PlantParams._fields)
        controller = ", ".join(f"{k} = {_toml_value(v[i])}" for k, v in control.items())
        lines += ["", "[[segment]]", f"length_m = {_toml_value(tentacle.lengths_m[i])}",
                  f"twist_deg = {_toml_value(math.degrees(tentacle.twists_rad[i]))}",
                  f"mass_kg = {_toml_value(tentacle.masses_kg[i])}",
                  f"stiffness_nm_per_rad = {_toml_value(tentacle.stiffness_nm_per_rad[i])}",
                  f"range_deg = {_toml_value(np.degrees(tentacle.ranges_rad[i]))}",
                  f"plant = {{ {plant} }}", f"controller = {{ {controller} }}"]
    path = Path(path)
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
