"""The tentacle description: a TOML file of segments in order, read with ``tomllib``.

Top level: ``name``, ``gravity_m_s2`` (3 numbers, the direction and size of gravity in
the base frame, whose backbone starts along +z), ``tip_payload_kg``, ``feedforward`` (how the
coordinator plans each segment's u_c: ``"eq9-10"``, the paper's per-segment law and the default,
or ``"inverse"``, the whole tentacle's inverse dynamics: :func:`tentacle.plan_feedforward`), and one
``[[segment]]`` table per segment, base to tip::

    [[segment]]
    length_m = 0.12          # arc length [m], > 0
    twist_deg = 90.0         # bending plane about the backbone, relative to the previous segment's
    mass_kg = 0.035          # > 0; split between its two ends in the lumped model
    stiffness_nm_per_rad = 0.4   # optional, > 0: bending stiffness (default: tentacle.default_stiffness)
    range_deg = [-90, 90]    # bending range (the sensor reads at most +/- 180 deg)
    plant = { population_seed = 3 }          # or explicit a1, a2, b, delay_s, ... (sims.PlantParams names),
                                             # or { fit_file = "segments.toml", fit_segment = 4 }
    controller = { bm = 100.0, gamma_paper = 0.005 }   # a1m, a2m, bm, gamma_paper, theta_*, duty_*, hold_s,
                                             # law (segment.LAWS) and its gains (segment.AdaptiveGains names)

``fit_file`` is the file ``tentacle fit --write-config`` writes, used as it is (a
relative path is read from the description's directory). Degrees in the file, radians
inside. The file is UTF-8, with or without a byte-order mark.

What is accepted. Every defect is a :class:`DescriptionError` (a ``ValueError``), one line
naming the file, the line where it can be found, the table (``segment 3: plant.``) and the
key, raised before anything runs; ``sim``, ``kin``, ``ik``, ``segment``, ``coordinator``
and ``demo`` all read descriptions here, so they all refuse the same things:

* every number is finite and within float32 (the loops' precision), and within its own bound:
* ``length_m`` in (0, :data:`MAX_LENGTH_M`] m, ``mass_kg`` in (0, :data:`MAX_MASS_KG`] kg,
  ``tip_payload_kg`` in [0, :data:`MAX_PAYLOAD_KG`] kg, ``stiffness_nm_per_rad`` in
  (0, :data:`MAX_STIFFNESS_NM_PER_RAD`] N m/rad: a soft arm's sizes with room to spare;
  beyond them the IK and the coupled model lose their float32 precision (a 1e20 m segment
  ended in "Singular matrix").
* ``twist_deg`` within +/- :data:`MAX_TWIST_DEG` (ten turns): it is an angle, so nothing
  larger is needed, and its float32 sine and cosine stay exact to 1e-5 there (1e300 deg
  was finite in float64 and NaN in the float32 geometry).
* ``gravity_m_s2`` 3 numbers of norm at most :data:`MAX_GRAVITY_M_S2` m/s^2 (10 g).
* ``payload_gain_per_s`` (the coordinator's tip-payload estimate, :mod:`tentacle._payload`; 0,
  off, by default) in [0, :data:`MAX_PAYLOAD_GAIN_PER_S`] 1/s; it needs ``feedforward =
  "two-channel"`` (it corrects the second channel).
* ``range_deg`` within +/- :data:`MAX_RANGE_DEG` and what the segment can hold
  (:func:`static_reach_rad`).
* ``plant``: :func:`sims.plant_params`' rules; ``population_index`` (default 0) needs
  ``population_seed`` and lies in 0 .. :data:`MAX_POPULATION_INDEX` (the draw makes
  ``index + 1`` actuators); ``fit_segment`` needs ``fit_file``; one source at most.
* ``controller``: the rules of a node's runtime config write
  (:func:`segment.check_controller_config`: the config frame's bounds, ``theta_min <=
  theta_max``, the reference model stable at the 1 ms tick), the duty limits within the
  valves' 20-80 %, and ``theta_min <= theta_init <= theta_max``.
* 1 to :data:`MAX_SEGMENTS` segments.
* After reading, the float32 geometry (:func:`tentacle.geometry`) and the
  kinematics at q = 0 are evaluated, and a description whose numbers are not all finite
  there is refused, naming the segment.

Reading is linear in the number of segments: each population seed is drawn once (for its
largest index), each fit file read once, the plants checked as one batch (a bad one then found
by bisection), and line numbers looked up only for the error's message.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

import segment
import sims
from segment.internal import ParameterError, atomic_path, check_positive_int

from ._chain import default_stiffness

# The rules (constants, errors, checks) are re-exported: the reader is known by them.
from ._description_checks import (  # noqa: F401
    _CONTROLLER_DEFAULTS,
    _FLOAT32_MAX,
    _HEADER,
    CONTROLLER_KEYS,
    DEFAULT_DESCRIPTION,
    FEEDFORWARDS,
    MAX_GRAVITY_M_S2,
    MAX_LENGTH_M,
    MAX_MASS_KG,
    MAX_PAYLOAD_GAIN_PER_S,
    MAX_PAYLOAD_KG,
    MAX_POPULATION_INDEX,
    MAX_RANGE_DEG,
    MAX_SEGMENTS,
    MAX_STIFFNESS_NM_PER_RAD,
    MAX_TWIST_DEG,
    PLANT_KEYS,
    PLANT_SOURCE_KEYS,
    REQUIRED_SEGMENT_KEYS,
    SEGMENT_KEYS,
    TICK_S,
    TOP_KEYS,
    DescriptionError,
    _check_geometry,
    _check_reach,
    _checked_plants,
    _controller,
    _finite32,
    _frames_at_rest,
    _gravity,
    _int,
    _is_number,
    _plant_columns,
    _plant_spec,
    _range,
    _read_fit,
    _read_text,
    _Reader,
    _show,
    _too_many,
    static_reach_rad,
)


class Tentacle(NamedTuple):
    """A tentacle, S segments base to tip; SI units, arrays ``(S,)`` unless said.

    Attributes:
        name: its name.
        lengths_m, twists_rad, masses_kg: geometry and mass per segment.
        stiffness_nm_per_rad: bending stiffness per segment [N m/rad] (given, or
            :func:`tentacle.default_stiffness`).
        ranges_rad: bending range per segment, ``(S, 2)``.
        plants: :class:`sims.PlantParams` with leading axis ``(S,)``.
        controllers: :class:`segment.ControllerParams` with leading axis ``(S,)``.
        gravity_m_s2: ``(3,)`` in the base frame; ``tip_payload_kg``: a mass at the tip.
        source: the file it came from.
        feedforward: how the coordinator plans u_c, one of :data:`tentacle.FEEDFORWARDS`
            (``eq9-10``, the paper's, by default).
        laws: each segment's adaptive law (:data:`segment.LAWS`), ``("mit",) * S`` by default;
            its gains are ``controllers.gains``.
        payload_gain_per_s: the coordinator's tip-payload estimate's gain ``gamma_p`` [1/s]
            (:mod:`tentacle._payload`; two-channel only), 0 (off) by default.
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
    feedforward: str = FEEDFORWARDS[0]
    laws: tuple = ()
    payload_gain_per_s: float = 0.0

    @property
    def controller(self) -> segment.SegmentController:
        """The segments' controller: the paper's MRAC (:func:`segment.mrac`) when every law is
        the MIT rule and no second channel is planned, else :func:`segment.adaptive_mrac`."""
        paper = all(law == segment.LAWS[0] for law in self.laws) and self.feedforward != "two-channel"
        return segment.mrac() if paper else segment.adaptive_mrac()


def read_tentacle(path=None) -> Tentacle:
    """Read and check a tentacle description (default: :data:`DEFAULT_DESCRIPTION`); what it
    accepts is in the module docstring, anything else is a :class:`DescriptionError`."""
    path = Path(DEFAULT_DESCRIPTION if path is None else path)
    text = _read_text(path, "tentacle description", DescriptionError)
    r = _Reader(path, text)
    # Counted before parsing, so a description far too large is refused at once.
    if len(r.headers()) > MAX_SEGMENTS:
        raise DescriptionError(_too_many(path, len(r.headers())))
    try:
        doc = tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, or an integer too long for Python to convert
        raise DescriptionError(f"{path}: not valid TOML ({exc})") from None
    r.unknown(doc, TOP_KEYS, None)
    segments = doc.get("segment")
    if not isinstance(segments, list) or not segments or not all(isinstance(s, dict) for s in segments):
        raise DescriptionError(f"{path}: no [[segment]] tables (one per segment, base to tip)")
    if len(segments) > MAX_SEGMENTS:  # an inline array of tables has no headers to count
        raise DescriptionError(_too_many(path, len(segments)))
    name = doc.get("name", path.stem)
    if not isinstance(name, str):
        r.fail(None, "", "name", f"must be a string, got {type(name).__name__}")
    gravity = _gravity(r, doc.get("gravity_m_s2", [0.0, 0.0, -9.81]))
    payload = r.number(doc, "tip_payload_kg", None, low=0.0, high=MAX_PAYLOAD_KG, unit=" kg", default=0.0)
    feedforward = doc.get("feedforward", FEEDFORWARDS[0])
    if feedforward not in FEEDFORWARDS:
        r.fail(None, "", "feedforward", f"must be one of {', '.join(map(repr, FEEDFORWARDS))}, got {feedforward!r}")
    payload_gain = r.number(doc, "payload_gain_per_s", None, low=0.0, high=MAX_PAYLOAD_GAIN_PER_S, unit=" 1/s",
                            default=0.0)
    if payload_gain > 0.0 and feedforward != "two-channel":
        r.fail(None, "", "payload_gain_per_s", f"corrects the second channel: it needs feedforward = "
                                               f"'two-channel', got {feedforward!r}")

    rows, plants, controls = [], [], []
    for i, seg in enumerate(segments):
        r.unknown(seg, SEGMENT_KEYS, i)
        for key in REQUIRED_SEGMENT_KEYS:
            if key not in seg:
                r.fail(i, "", key, "missing")
        length = r.number(seg, "length_m", i, low=0.0, low_open=True, high=MAX_LENGTH_M, unit=" m")
        mass = r.number(seg, "mass_kg", i, low=0.0, low_open=True, high=MAX_MASS_KG, unit=" kg")
        twist = r.number(seg, "twist_deg", i, low=-MAX_TWIST_DEG, high=MAX_TWIST_DEG, unit=" deg (ten turns)",
                         default=0.0)
        stiffness = (r.number(seg, "stiffness_nm_per_rad", i, low=0.0, low_open=True, high=MAX_STIFFNESS_NM_PER_RAD,
                              unit=" N m/rad") if "stiffness_nm_per_rad" in seg else math.nan)
        low, high = _range(r, seg["range_deg"], i)
        rows.append((length, math.radians(twist), mass, stiffness, math.radians(low), math.radians(high)))
        plants.append(_plant_spec(r, seg.get("plant", {}), i))
        controls.append(_controller(r, seg.get("controller", {}), i))
    lengths, twists, masses, stiffness, low, high = (np.array(c, float) for c in zip(*rows))
    columns = _plant_columns(r, plants)
    plant_params = _checked_plants(r, columns)
    fields = {k: np.array([c[k] for c in controls]) for k in (*_CONTROLLER_DEFAULTS, *segment.AdaptiveGains._fields)}
    _check_reach(r, columns, fields, low, high)
    a1 = np.asarray(plant_params.a1, float)  # float32, as the rollouts see it
    given = np.isfinite(stiffness)
    if not given.all():
        stiffness = np.where(given, stiffness, default_stiffness(lengths, masses, payload, a1, gravity))
    try:
        controllers = segment.controller_params(**fields, dt=TICK_S)
    except ValueError as exc:  # the per-segment rules came first; this is what they do not cover
        raise DescriptionError(f"{path}: controller: {exc}") from None
    _check_geometry(r, lengths, twists, masses, payload, stiffness, a1, gravity)
    return Tentacle(name, lengths, twists, masses, stiffness, np.stack([low, high], 1), plant_params, controllers,
                    np.asarray(gravity, float), payload, str(path), feedforward, tuple(c["law"] for c in controls),
                    payload_gain)


def resize(tentacle: Tentacle, n_segments: int, seed: int = 0) -> Tentacle:
    """The first ``n_segments`` of ``tentacle``; more than it has repeat its last segment
    (geometry, mass, stiffness, range, controller), with plants drawn from the fabrication
    population (``seed``)."""
    n = check_positive_int("n_segments", n_segments)
    if n > MAX_SEGMENTS:
        raise ParameterError("n_segments", f"n_segments = {n} is beyond the {MAX_SEGMENTS} segments a tentacle may "
                                           "have (tentacle._description.MAX_SEGMENTS)")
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
                             controllers=jax.tree.map(take, tentacle.controllers),
                             laws=tuple(tentacle.laws[j] for j in pick) if tentacle.laws else ())


def with_law(tentacle: Tentacle, law: str, **gains) -> Tentacle:
    """``tentacle`` with every segment on the adaptive law ``law`` (:data:`segment.LAWS`), its
    gains the law's defaults (:func:`segment.law_gains`) replaced by ``gains`` (scalars or
    ``(S,)``); a law that replaces the MIT rule (``lyapunov``) sets gamma to 0."""
    s = len(tentacle.lengths_m)
    values = segment.law_gains(law, **gains)
    ctrl = tentacle.controllers
    if "gamma" in values:
        ctrl = ctrl._replace(gamma=np.broadcast_to(np.float32(values.pop("gamma")), (s,)).astype(np.float32))
    new = segment.check_gains({k: np.broadcast_to(np.asarray(v, float), (s,)) for k, v in values.items()})
    return tentacle._replace(controllers=ctrl._replace(gains=new), laws=(law,) * s)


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
               "duty_max": ctrl.duty_max, **ctrl.gains._asdict()}
    control = {k: np.broadcast_to(np.asarray(v, float), (s,)) for k, v in control.items()}
    lines = [f"name = {_toml_value(tentacle.name)}", f"gravity_m_s2 = {_toml_value(tentacle.gravity_m_s2)}",
             f"tip_payload_kg = {_toml_value(tentacle.tip_payload_kg)}",
             f"feedforward = {_toml_value(tentacle.feedforward)}",
             f"payload_gain_per_s = {_toml_value(tentacle.payload_gain_per_s)}"]
    for i in range(s):
        plant = ", ".join(f"{k} = {_toml_value(getattr(plants, k)[i])}" for k in sims.PlantParams._fields)
        law = tentacle.laws[i] if tentacle.laws else segment.LAWS[0]
        controller = ", ".join([f"law = {_toml_value(law)}"] + [f"{k} = {_toml_value(v[i])}" for k, v in control.items()])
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
