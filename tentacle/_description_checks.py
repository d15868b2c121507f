"""The description's rules: its keys and bounds, the checks, and the reader's line-numbered errors.

What :func:`tentacle.read_tentacle` accepts is listed in :mod:`tentacle._description`'s docstring;
the checks live here so that the reader stays short.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import jax
import numpy as np

import segment
import sims
from segment.internal import ParameterError, round_up_size

from ._chain import geometry
from ._kinematics import segment_frames

#: The description shipped with the package (8 heterogeneous segments).
DEFAULT_DESCRIPTION = Path(__file__).parent / "data" / "tentacle8.toml"
TOP_KEYS = {"name", "gravity_m_s2", "tip_payload_kg", "feedforward", "payload_gain_per_s", "segment"}
#: The largest ``payload_gain_per_s`` [1/s] (the coordinator's payload estimate, :mod:`tentacle._payload`):
#: a time constant of 10 ms, the coordinator's own update period.
MAX_PAYLOAD_GAIN_PER_S = 100.0
#: The coordinator's feedforwards (a description's ``feedforward``; :func:`tentacle.plan_feedforward`): the
#: paper's per-segment eq. 9-10 toward each reference model (the default), or the whole tentacle's
#: inverse dynamics through each segment's b, or both on two channels (eq. 9-10's u_c toward the
#: reference model, and u_ff = m* - u_c added past it: :func:`tentacle.two_channel_setpoints`).
FEEDFORWARDS = ("eq9-10", "inverse", "two-channel")


def check_feedforward(feedforward, setpoint_mode: str = "u_c") -> str:
    """``feedforward``, one of :data:`tentacle.FEEDFORWARDS`; anything but the paper's eq. 9-10
    plans u_c on the coordinator, so it needs ``setpoint_mode`` ``u_c``."""
    if feedforward not in FEEDFORWARDS:
        raise ParameterError("feedforward", f"feedforward must be one of {', '.join(FEEDFORWARDS)}, "
                                            f"got {feedforward!r}")
    if feedforward != FEEDFORWARDS[0] and setpoint_mode != "u_c":
        raise ParameterError("feedforward", f"feedforward {feedforward!r} sends u_c: it needs setpoint_mode "
                                            f"'u_c', got {setpoint_mode!r}")
    return feedforward
SEGMENT_KEYS = {"length_m", "twist_deg", "mass_kg", "stiffness_nm_per_rad", "range_deg", "plant", "controller"}
REQUIRED_SEGMENT_KEYS = ("length_m", "mass_kg", "range_deg")
PLANT_KEYS = set(sims.PlantParams._fields)
PLANT_SOURCE_KEYS = {"population_seed", "population_index", "fit_file", "fit_segment"}
CONTROLLER_KEYS = {"a1m", "a2m", "bm", "gamma_paper", "theta_init", "theta_min", "theta_max", "duty_min",
                   "duty_max", "hold_s", "law", *segment.AdaptiveGains._fields}
#: The largest bending range [deg]: the curvature sensor reads angles within +/- 180 deg.
MAX_RANGE_DEG = 180.0
#: Bounds of a segment's numbers (module docstring): length [m], mass and payload [kg],
#: stiffness [N m/rad], twist [deg], the norm of gravity [m/s^2].
MAX_LENGTH_M = 10.0
MAX_MASS_KG = 100.0
MAX_PAYLOAD_KG = 100.0
MAX_STIFFNESS_NM_PER_RAD = 1e6
MAX_TWIST_DEG = 3600.0
MAX_GRAVITY_M_S2 = 100.0
#: The largest ``population_index``: the draw makes ``index + 1`` actuators (2**20 of them are
#: about 100 MB of draws; 1e9 aborted XLA).
MAX_POPULATION_INDEX = 2**20 - 1
#: The most segments a description may have; more are refused before the file is parsed. Beyond
#: it only the kinematics would still run: IK plans stop at ``tentacle._plan.MAX_IK_SEGMENTS``
#: (IK's Jacobian is S passes of the S-segment chain, so its cost grows as S^2), the coupled
#: plant's program is unrolled over the segments (its mass matrix and solve have S^3 terms),
#: and a segment node's loop is per tick linear in its segments. Reading this many stays a
#: matter of seconds (the reader is linear; docs/benchmarks.md has the figures).
MAX_SEGMENTS = 4096
#: The tick [s] at which a description's reference model must be stable (the paper's 1 kHz;
#: :func:`segment.controller_params`' default, which the description keeps).
TICK_S = segment.DT_PAPER_S
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_HEADER = re.compile(r"^[ \t]*\[\[[ \t]*segment[ \t]*\]\]", re.MULTILINE)
_CONTROLLER_DEFAULTS = dict(a1m=segment.A1M_PAPER, a2m=segment.A2M_PAPER, bm=segment.BM_STEP_PAPER,
                            gamma_paper=0.005, theta_init=1.0, theta_min=0.0, theta_max=10.0,
                            duty_min=segment.DUTY_MIN, duty_max=segment.DUTY_MAX, hold_s=0.05)


class DescriptionError(ValueError):
    """A tentacle description that cannot be used; the message names the file, line, table and key."""


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _finite32(value) -> bool:
    """A TOML number that float32 holds (NaN and inf compare false; a huge int compares exactly)."""
    return abs(value) <= _FLOAT32_MAX


def _show(value) -> str:
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**20:
        return f"an integer of {len(str(abs(value)))} digits"
    return repr(value)


def _read_text(path: Path, what: str, error=ValueError) -> str:
    """A UTF-8 text file, with or without a byte-order mark (``utf-8-sig``: editors on Windows
    write one); ``error`` (naming the file) when it cannot be read."""
    try:
        return path.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read the {what} ({exc})") from None


class _Reader:
    """The file being read and its messages. Line numbers are looked up only for an error:
    the headers are found once (one pass over the text), then the key in its segment's lines."""

    def __init__(self, path: Path, text: str):
        self.path, self.text = path, text
        self._headers: list[int] | None = None

    def headers(self) -> list[int]:
        """The 0-based line of every ``[[segment]]`` header, in one pass."""
        if self._headers is None:
            self._headers, line, at = [], 0, 0
            for match in _HEADER.finditer(self.text):
                line += self.text.count("\n", at, match.start())
                at = match.start()
                self._headers.append(line)
        return self._headers

    def line(self, index: int | None, key: str) -> str:
        """``", line N"`` of ``key`` in segment ``index`` (or at the top level), where it can be found."""
        headers = self.headers()
        lines = self.text.split("\n")
        start, end = 0, len(lines)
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

    def fail(self, index: int | None, table: str, key: str, why: str):
        """Raise the one-line error: file, line, ``segment i:``, ``table.key``, why."""
        where = "" if index is None else f"segment {index}: "
        raise DescriptionError(f"{self.path}{self.line(index, key)}: {where}{table + '.' if table else ''}{key}: {why}")

    def number(self, table: dict, key: str, index, where: str = "", *, low=None, high=None, low_open=False,
               unit: str = "", default=None) -> float:
        """``table[key]`` as a float, finite and float32, within ``[low, high]`` (``(low, high]``
        with ``low_open``); ``default`` when absent (missing is an error without one)."""
        if key not in table:
            if default is None:
                self.fail(index, where, key, "missing")
            return float(default)
        value = table[key]
        if not _is_number(value):
            self.fail(index, where, key, f"must be a number, got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            self.fail(index, where, key, f"must be finite, got {value!r}")
        if low is not None and (value <= low if low_open else value < low):
            self.fail(index, where, key, f"must be {'>' if low_open else '>='} {low:g}, got {_show(value)}")
        if high is not None and value > high:
            self.fail(index, where, key, f"must be at most {high:g}{unit}, got {_show(value)}")
        if not _finite32(value):  # the keys without a bound of their own
            self.fail(index, where, key, f"must be within +/- {_FLOAT32_MAX:.3g} (the loops run in float32), got "
                                         f"{_show(value)}")
        return float(value)

    def unknown(self, table: dict, allowed: set, index, where: str = "") -> None:
        for key in table:
            if key not in allowed:
                self.fail(index, where, key, f"unknown key (known: {', '.join(sorted(allowed))})")


def _too_many(path: Path, n: int) -> str:
    return (f"{path}: {n} segments; a description has at most {MAX_SEGMENTS} (tentacle._description.MAX_SEGMENTS: "
            "beyond it only the kinematics would run)")


def _gravity(r: _Reader, gravity) -> list[float]:
    if not (isinstance(gravity, list) and len(gravity) == 3 and all(_is_number(g) and _finite32(g) for g in gravity)):
        r.fail(None, "", "gravity_m_s2", f"must be 3 finite numbers [m/s^2], got {gravity!r}")
    gravity = [float(g) for g in gravity]
    if math.hypot(*gravity) > MAX_GRAVITY_M_S2:
        r.fail(None, "", "gravity_m_s2", f"|g| = {math.hypot(*gravity):g} m/s^2 is beyond {MAX_GRAVITY_M_S2:g} "
                                         "m/s^2 (about 10 g)")
    return gravity


def _range(r: _Reader, rng, i: int) -> tuple[float, float]:
    if not (isinstance(rng, list) and len(rng) == 2 and all(_is_number(v) and _finite32(v) for v in rng)):
        r.fail(i, "", "range_deg", f"must be [low, high] in degrees, got {rng!r}")
    if not -MAX_RANGE_DEG <= rng[0] < rng[1] <= MAX_RANGE_DEG:
        r.fail(i, "", "range_deg", f"must satisfy -{MAX_RANGE_DEG:g} <= low < high <= {MAX_RANGE_DEG:g} "
                                   f"(the sensor reads at most +/- 180 deg), got {rng!r}")
    return float(rng[0]), float(rng[1])


def _int(r: _Reader, table: dict, key: str, i: int, low: int, high: int, why: str = "") -> int:
    value = table[key]
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        r.fail(i, "plant", key, f"must be an integer in {low}..{high}{why}, got {_show(value)}")
    return value


def _plant_spec(r: _Reader, table, i: int) -> tuple:
    """One segment's plant as ``(source, overrides)``: the source ``None`` (the nominal plant),
    ``("seed", seed, index)`` or ``("fit", file, fit_segment or None)``; the overrides the
    :class:`sims.PlantParams` values given. Drawn, read and checked for all segments at once
    (:func:`_plant_columns`)."""
    if not isinstance(table, dict):
        r.fail(i, "", "plant", f"must be a table, got {type(table).__name__}")
    r.unknown(table, PLANT_KEYS | PLANT_SOURCE_KEYS, i, "plant")
    if "population_seed" in table and "fit_file" in table:
        r.fail(i, "plant", "fit_file", "give population_seed or fit_file, not both")
    for needs, key in (("population_seed", "population_index"), ("fit_file", "fit_segment")):
        if key in table and needs not in table:
            r.fail(i, "plant", key, f"needs {needs} (it picks one of that source's plants)")
    source = None
    if "population_seed" in table:
        seed = _int(r, table, "population_seed", i, 0, 2**32 - 1)
        index = _int(r, table, "population_index", i, 0, MAX_POPULATION_INDEX,
                     " (the draw makes index + 1 actuators)") if "population_index" in table else 0
        source = ("seed", seed, index)
    elif "fit_file" in table:
        file = table["fit_file"]
        if not isinstance(file, str) or not file:
            r.fail(i, "plant", "fit_file", f"must be a file name (a string), got {file!r}")
        wanted = table.get("fit_segment")
        if wanted is not None and (not isinstance(wanted, int) or isinstance(wanted, bool)):
            r.fail(i, "plant", "fit_segment", f"must be a segment id (an integer), got {wanted!r}")
        file = Path(file)
        source = ("fit", file if file.is_absolute() else r.path.parent / file, wanted)
    overrides = {key: r.number(table, key, i, "plant") for key in sims.PlantParams._fields if key in table}
    return source, overrides


def _plant_columns(r: _Reader, specs: list) -> dict:
    """Every :class:`sims.PlantParams` field as an ``(S,)`` float64 column: each seed's
    population drawn once (for its largest index: a draw of n + 1 starts with the draw of n),
    each fit file read once, then the values given."""
    nominal = {k: float(np.asarray(v)) for k, v in sims.plant_params()._asdict().items()}
    columns = {k: np.full(len(specs), v) for k, v in nominal.items()}
    seeds: dict[int, list] = {}
    fits: dict[Path, list] = {}
    for i, (source, _) in enumerate(specs):
        if source is not None and source[0] == "seed":
            seeds.setdefault(source[1], []).append((i, source[2]))
        elif source is not None:
            fits.setdefault(source[1], []).append((i, source[2]))
    for seed, rows in seeds.items():
        at, index = (np.array(c) for c in zip(*rows))
        drawn = sims.sample_population(int(index.max()) + 1, seed=seed)
        for k, v in drawn._asdict().items():
            columns[k][at] = np.asarray(v, float)[index]
    for file, rows in fits.items():
        ids, fitted = _read_fit(r, file, rows[0][0])
        for i, wanted in rows:
            if wanted is None and len(ids) == 1:
                wanted = ids[0]
            if wanted not in ids:
                r.fail(i, "plant", "fit_segment", f"give one of the fitted segments {ids}, got {wanted!r}")
            for k, v in fitted.items():
                columns[k][i] = v[ids.index(wanted)]
    for i, (_, overrides) in enumerate(specs):
        for k, v in overrides.items():
            columns[k][i] = v
    return columns


def _read_fit(r: _Reader, file: Path, i: int) -> tuple[list, dict]:
    from tentacle._fit import read_segment_config

    try:
        ids, fitted, _ = read_segment_config(file)
    except ValueError as exc:
        r.fail(i, "plant", "fit_file", str(exc))
    return ids, {k: np.asarray(v, float) for k, v in fitted._asdict().items()}


def _checked_plants(r: _Reader, columns: dict) -> sims.PlantParams:
    """:func:`sims.plant_params` of every segment at once; on an error the first bad segment is
    found by bisection (log2 S more checks) and named with its message."""
    try:
        return sims.plant_params(**columns)
    except ValueError:
        pass
    lo, hi = 0, len(columns["a1"])  # a bad row lies in [lo, hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        try:
            sims.plant_params(**{k: v[lo:mid] for k, v in columns.items()})
        except ValueError:
            hi = mid
        else:
            lo = mid
    try:
        sims.plant_params(**{k: v[lo] for k, v in columns.items()})
    except ValueError as exc:
        key = exc.parameter if isinstance(exc, ParameterError) else str(exc).split(" ")[0]
        r.fail(lo, "plant", key, str(exc))
    raise AssertionError("unreachable: the plants failed as a whole but no segment alone")


def _controller(r: _Reader, table, i: int) -> dict:
    """One segment's controller settings, checked by the rules a node's config write obeys
    (:func:`segment.check_controller_config`) and the description's own (the valves' duty
    range, theta_init between its bounds)."""
    if not isinstance(table, dict):
        r.fail(i, "", "controller", f"must be a table, got {type(table).__name__}")
    r.unknown(table, CONTROLLER_KEYS, i, "controller")
    law = table.get("law", segment.LAWS[0])
    if law not in segment.LAWS:
        r.fail(i, "controller", "law", f"must be one of {', '.join(map(repr, segment.LAWS))}, got {law!r}")
    gains = segment.law_gains(law)
    defaults = dict(_CONTROLLER_DEFAULTS)
    if "gamma" in gains:  # the law replaces the MIT rule (lyapunov) unless gamma_paper is given
        defaults["gamma_paper"] = segment.gamma_to_paper(gains.pop("gamma"))
    values = {k: r.number(table, k, i, "controller", default=v) for k, v in defaults.items()}
    for key, default in gains.items():
        values[key] = r.number(table, key, i, "controller", low=0.0, default=default)
    if values["split"] not in (0.0, 1.0):
        r.fail(i, "controller", "split", f"must be 0 or 1, got {_show(values['split'])}")
    for key in ("duty_min", "duty_max"):
        if not segment.DUTY_MIN <= values[key] <= segment.DUTY_MAX:
            r.fail(i, "controller", key, f"must lie within the valves' {segment.DUTY_MIN:g}-{segment.DUTY_MAX:g} %, "
                                         f"got {values[key]:g}")
    try:
        segment.check_controller_config({k: v for k, v in values.items() if k != "theta_init"}, TICK_S)
    except ParameterError as exc:
        r.fail(i, "controller", exc.parameter, str(exc))
    if not values["theta_min"] <= values["theta_init"] <= values["theta_max"]:
        r.fail(i, "controller", "theta_init", f"must lie within [theta_min, theta_max] = [{values['theta_min']:g}, "
                                              f"{values['theta_max']:g}], got {values['theta_init']:g}")
    values["law"] = law
    return values


def static_reach_rad(plant, control):
    """The largest steady bend [rad] a segment holds (negative side, positive side), unloaded:
    its plant at the duty clamp (``b m / a1``, ``m`` through the chamber gains, bias and
    moment limit), and its reference model at the u_c limit (``b_m u_c,max / a1m``),
    whichever is less. ``plant`` and ``control`` map names to scalars or to arrays of one
    shape (every segment at once)."""
    span = segment.DUTY_MAX - segment.DUTY_CENTER
    sides = []
    model = np.asarray(control["bm"], float) * segment.UC_LIMIT / np.asarray(control["a1m"], float)
    for sign, gain, duty in ((-1.0, plant["gain_neg"], control["duty_min"]), (1.0, plant["gain_pos"],
                                                                             control["duty_max"])):
        u = np.asarray(gain, float) * np.minimum(span, np.abs(np.asarray(duty, float) - segment.DUTY_CENTER)) * sign
        u = u + np.asarray(plant["bias_duty"], float)
        # in float32, as the loop computes it
        moment = np.asarray(sims.soft_limit(np.asarray(u, np.float32), np.asarray(plant["moment_limit"], np.float32)),
                            float)
        sides.append(np.minimum(np.maximum(sign * moment, 0.0) * np.asarray(plant["b"], float)
                                / np.asarray(plant["a1"], float), model))
    return sides[0], sides[1]


def _check_reach(r: _Reader, columns: dict, control: dict, low, high) -> None:
    neg, pos = static_reach_rad(columns, control)
    beyond = np.flatnonzero((low < -neg - 1e-9) | (high > pos + 1e-9))
    if beyond.size:
        i = int(beyond[0])
        r.fail(i, "", "range_deg", f"[{math.degrees(low[i]):g}, {math.degrees(high[i]):g}] deg goes beyond what the "
                                   f"segment can hold: [{-math.degrees(neg[i]):.1f}, {math.degrees(pos[i]):.1f}] deg "
                                   "(its plant at the duty clamp, and its reference model at the u_c limit, whichever "
                                   "is less)")




@jax.jit
def _frames_at_rest(lengths, twists):
    return segment_frames(np.float32(0.0) * lengths, lengths, twists)


def _check_geometry(r: _Reader, lengths, twists, masses, payload, stiffness, a1, gravity) -> None:
    """The float32 geometry the rollouts use and the kinematics at q = 0 are finite, or the
    first segment where they are not is named."""
    with np.errstate(all="ignore"):  # a non-finite value is reported below, by segment and key
        g = geometry(lengths, twists, masses, payload, stiffness, a1, gravity)
    keys = {"lengths_m": "length_m", "cos_twist": "twist_deg", "sin_twist": "twist_deg", "tip_mass_kg": "mass_kg",
            "inertia": "stiffness_nm_per_rad"}
    for field, key in keys.items():
        bad = np.flatnonzero(~np.isfinite(getattr(g, field)))
        if bad.size:
            i = int(bad[0])
            if field == "tip_mass_kg":  # tip t holds half of segments t and t + 1: name the first bad mass
                bad_mass = np.flatnonzero(~np.isfinite(np.asarray(masses, np.float32)))
                i = int(bad_mass[0]) if bad_mass.size else len(lengths) - 1
            why = f"the float32 geometry's {field} is not finite"
            if field == "inertia":
                why += f" (stiffness {stiffness[i]:g} / plant.a1 {a1[i]:g}, in float32)"
            r.fail(i, "", key, why)
    if not np.all(np.isfinite(g.gravity)):
        r.fail(None, "", "gravity_m_s2", "not finite in float32")
    # padded with straight zero-length segments to a rounded size: one compiled program per size class
    n = len(lengths)
    size = round_up_size(n, 1024, 8)
    pad = np.zeros(size - n, np.float32)
    frames = np.asarray(_frames_at_rest(np.concatenate([g.lengths_m, pad]), np.concatenate([twists.astype(np.float32),
                                                                                            pad])))[:n + 1]
    bad = np.flatnonzero(~np.all(np.isfinite(frames.reshape(n + 1, -1)), axis=1))
    if bad.size:  # frame k follows segment k - 1's arc and segment k's twist
        r.fail(max(int(bad[0]) - 1, 0), "", "length_m", "the kinematics at q = 0 are not finite past this segment "
                                                        "(its length, or the next one's twist)")
