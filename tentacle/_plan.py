"""Setpoint planning, the coordinator's core without transport: trajectories -> x_d -> u_c.

1. A source gives what the tentacle should do over time, sampled at the coordinator's rate
   (100 Hz by default): a tip path (:func:`figure_eight`, :func:`circle`, :func:`waypoints`)
   or per-segment angles (:func:`knob_angles`, :func:`read_angles_csv`).
2. A tip path goes through inverse kinematics (:func:`tentacle._ik.solve_ik_trajectory`,
   warm-started along the path) to per-segment desired angles ``x_d`` ``(T_c, S)``. The
   first :data:`RAMP_S` seconds blend from rest into the path, in angle space.
3. :func:`plan_setpoints`: per segment, the inverse-dynamic law (eq. 9-10, horizon = one
   coordinator period, 10 ms at 100 Hz as in the paper) on a mirror of the segment's
   reference model (eq. 6-8, the same :func:`segment.reference_model_step` the segment
   runs), giving the u_c that the segment's MRAC loop follows until the next update.

The same :func:`plan_setpoints` serves simulation (:mod:`tentacle._rollout`) and
deployment (the coordinator, which re-syncs its mirror from telemetry).
"""

from __future__ import annotations

import csv
import functools
import math
import re
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import segment
import sims
from segment.internal import ParameterError

from ._chain import Geometry, model_geometry
from ._description import Tentacle
from ._dynamics import gravity_moments
from ._ik import solve_ik_trajectory
from ._kinematics import backbone_points, segment_frames

#: The coordinator's setpoint rate [Hz] (eq. 9's 10 ms horizon is one period).
COORDINATOR_HZ = 100.0
#: Seconds over which a plan blends from rest (straight) into its first pose.
RAMP_S = 2.0
TRAJECTORIES = ("figure-eight", "circle", "knob")


class Plan(NamedTuple):
    """A plan at the coordinator's rate.

    Attributes:
        t: times [s], ``(T_c,)``; ``dt_s``: their spacing.
        x_d: desired angles [rad], ``(T_c, S)``.
        tip_goal: the tip path [m], ``(T_c, 3)`` (NaN for angle plans).
        ik_residual_m: IK's tip error per sample [m] (0 for angle plans), ``(T_c,)``.
        unreachable: samples whose goal IK could not reach.
    """

    t: np.ndarray
    dt_s: float
    x_d: np.ndarray
    tip_goal: np.ndarray
    ik_residual_m: np.ndarray
    unreachable: int


def _times(duration_s: float, rate_hz: float) -> np.ndarray:
    n = int(round(float(duration_s) * float(rate_hz)))
    if n < 2:
        raise ValueError(f"a plan of {duration_s:g} s at {rate_hz:g} Hz has fewer than two samples")
    return np.arange(n) / float(rate_hz)


def figure_eight(t, center, width_m: float, height_m: float, period_s: float) -> np.ndarray:
    """A lemniscate of Gerono about ``center`` (3,) in the base frame's x-y plane [m], ``(T, 3)``:
    ``x = w/2 sin(w t)``, ``y = h/2 sin(2 w t) / 2``... one figure-eight per ``period_s``."""
    phase = 2.0 * np.pi * np.asarray(t) / period_s
    out = np.tile(np.asarray(center, float), (len(phase), 1))
    out[:, 0] += 0.5 * width_m * np.sin(phase)
    out[:, 1] += 0.5 * height_m * np.sin(2.0 * phase)
    return out


def circle(t, center, radius_m: float, period_s: float) -> np.ndarray:
    """A circle of ``radius_m`` about ``center`` in the x-y plane, one turn per ``period_s``."""
    phase = 2.0 * np.pi * np.asarray(t) / period_s
    out = np.tile(np.asarray(center, float), (len(phase), 1))
    out[:, 0] += radius_m * np.cos(phase)
    out[:, 1] += radius_m * np.sin(phase)
    return out


def waypoints(t, times_s, points) -> np.ndarray:
    """Timed tip waypoints ``points`` (K, 3) at ``times_s`` (K,), joined by smoothstep blends
    (zero velocity at each waypoint), held after the last; ``(T, 3)``."""
    times_s, points = np.asarray(times_s, float), np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3 or times_s.shape != (points.shape[0],):
        raise ValueError(f"waypoints need K times and K x 3 points, got {times_s.shape} and {points.shape}")
    if np.any(np.diff(times_s) <= 0):
        raise ValueError("waypoint times must increase")
    t = np.clip(np.asarray(t, float), times_s[0], times_s[-1])
    k = np.clip(np.searchsorted(times_s, t, side="right") - 1, 0, len(times_s) - 2)
    f = (t - times_s[k]) / (times_s[k + 1] - times_s[k])
    f = f * f * (3.0 - 2.0 * f)
    return points[k] + f[:, None] * (points[k + 1] - points[k])


def knob_angles(seed: int, t, ranges_rad) -> np.ndarray:
    """Smooth random angles within 80 % of each segment's range (``sims.knob``), ``(T, S)``."""
    ranges_rad = np.asarray(ranges_rad, float)
    center = ranges_rad.mean(axis=1)
    half = 0.8 * 0.5 * (ranges_rad[:, 1] - ranges_rad[:, 0])
    ref = sims.knob(seed, float(t[-1]) + 1e-3, half, n=ranges_rad.shape[0])
    return center + np.asarray(_reference_values(ref, jnp.asarray(t, jnp.float32)), float)


@jax.jit
def _reference_values(ref, t):
    """``ref.value`` at every time of ``t`` ``(T,)``: one program (eagerly, each of its
    operations compiled one of its own)."""
    return jax.vmap(ref.value)(t)


def _read_table(path, what: str, header_hint: str) -> tuple[list[str], np.ndarray]:
    """A CSV with a header row and rows of finite numbers: ``(names, table (K, columns))``.

    UTF-8 with or without a byte-order mark (``utf-8-sig``: spreadsheets on Windows write
    one); header names are stripped of spaces and lowercased; blank lines are skipped; a
    ``t`` column [s] must be there, once, and increase.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = [(line, row) for line, row in enumerate(csv.reader(f), start=1) if any(v.strip() for v in row)]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: cannot read the {what} ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty; expected a header '{header_hint}' and at least two rows")
    names = [v.strip().lower() for v in rows[0][1]]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"{path}, line {rows[0][0]}: the header names {', '.join(map(repr, repeated))} more than once")
    if "t" not in names:
        raise ValueError(f"{path}, line {rows[0][0]}: no 't' column in the header {rows[0][1]!r}; expected a header "
                         f"'{header_hint}'")
    if len(rows) < 3:
        raise ValueError(f"{path}: expected a header '{header_hint}' and at least two rows")
    values = []
    for line, row in rows[1:]:
        if len(row) != len(names):
            raise ValueError(f"{path}, line {line}: {len(row)} fields, the header has {len(names)}")
        try:
            numbers = [float(v) for v in row]
        except ValueError:
            raise ValueError(f"{path}, line {line}: not a number in {row!r}") from None
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError(f"{path}, line {line}: NaN or inf in {row!r}")
        values.append(numbers)
    table = np.asarray(values)
    if np.any(np.diff(table[:, names.index("t")]) <= 0):
        raise ValueError(f"{path}: the t column must increase")
    return names, table


_NUMBERED = re.compile(r"(\d+)\D*$")


def _segment_order(names: list[str]) -> list[int]:
    """The order of the segment columns ``names`` (all but ``t``): by the number in each name
    (its last run of digits: ``s0``, ``q_3``, ``segment2_deg``) when every name has one and the
    numbers are 0..S-1 or 1..S; otherwise as they stand in the file, base to tip."""
    numbers = [_NUMBERED.search(n) for n in names]
    if all(numbers):
        ids = [int(m.group(1)) for m in numbers]
        for first in (0, 1):
            if sorted(ids) == list(range(first, first + len(ids))):
                return sorted(range(len(ids)), key=ids.__getitem__)
    return list(range(len(names)))


def read_angles_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """A CSV of ``t`` [s] and one column per segment in degrees -> ``(t, angles_rad (T, S))``.

    Columns are found by their header names, in any order: ``t`` (once), and every other
    column is a segment. Segment columns named with a number (``s0,s1,...``, ``q1..qS``,
    ``segment_2_deg``: the last run of digits in the name, numbered 0..S-1 or 1..S) are put
    in that order, wherever they stand; other names are taken in file order, base to tip.
    Rows must have increasing times and finite numbers; UTF-8, a byte-order mark allowed.
    """
    names, table = _read_table(path, "angle trajectory", "t,s0,s1,... (angles in degrees)")
    time = names.index("t")
    segments = [k for k in range(len(names)) if k != time]
    if not segments:
        raise ValueError(f"{path}: no segment columns besides t (one per segment, in degrees)")
    order = [segments[k] for k in _segment_order([names[k] for k in segments])]
    return table[:, time], np.radians(table[:, order])


#: The columns of a waypoint file: time [s] and the tip's position [m] in the base frame.
WAYPOINT_COLUMNS = ("t", "x", "y", "z")


def read_waypoints_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """Timed tip waypoints: a CSV with the columns ``t,x,y,z`` ([s], [m] in the base frame), in
    any order, found by their header names -> ``(times, points (K, 3))``. A missing or an
    unknown column is an error; UTF-8, a byte-order mark allowed."""
    names, table = _read_table(path, "waypoints", "t,x,y,z")
    missing = [c for c in WAYPOINT_COLUMNS if c not in names]
    unknown = [n for n in names if n not in WAYPOINT_COLUMNS]
    if missing or unknown:
        raise ValueError(f"{path}: waypoints need the columns t,x,y,z (seconds, metres)"
                         + (f"; missing {', '.join(missing)}" if missing else "")
                         + (f"; unknown {', '.join(map(repr, unknown))}" if unknown else ""))
    return table[:, names.index("t")], table[:, [names.index(c) for c in "xyz"]]


def resample(t_src, values, t) -> np.ndarray:
    """``values`` (T_src, S) sampled at ``t_src``, linearly interpolated at ``t`` (held at the ends)."""
    values = np.asarray(values, float)
    return np.stack([np.interp(t, t_src, values[:, i]) for i in range(values.shape[1])], axis=1)


def _ramp_in(t, x_d):
    """Blend from rest (0) into ``x_d`` over :data:`RAMP_S` (smoothstep in time)."""
    f = np.clip(np.asarray(t) / RAMP_S, 0.0, 1.0)
    return (f * f * (3.0 - 2.0 * f))[:, None] * x_d


#: Goals per IK call: every path is solved in blocks of this many (the last one padded, the
#: padding skipped), so the scale search on a sparse path and the full path share one
#: compiled program (IK is slow to compile; one shape per path length would redo it).
IK_BLOCK = 128


class PoseDemand(NamedTuple):
    """What holding a pose asks of each segment, as the coordinator's model knows it: the
    static part of the inverse dynamics (1), ``m_s(q) = (a1 q + G(q) / J) / b`` [duty units],
    against ``room``, the duty each side of the centre (30 between the 20-80 % clamps).

    Attributes: ``model`` (the lumped :class:`tentacle.Geometry`); ``a1`` [1/s^2], ``b``
    [rad/(s^2 duty unit)] (S,); ``room`` [duty units].
    """

    model: Geometry
    a1: jnp.ndarray
    b: jnp.ndarray
    room: jnp.ndarray

    def lean(self, q):
        """``m_s(q) / room`` (S,): 1 where a segment's hold takes the whole duty room."""
        g = gravity_moments(self.model, q, "full", xp=jnp)
        return (self.a1 * q + g / self.model.inertia) / (self.b * self.room)


def pose_demand(tentacle: Tentacle) -> PoseDemand:
    """:class:`PoseDemand` of the description's tentacle (its lumped model and nominal plants), float32."""
    f32 = lambda a: jnp.asarray(np.asarray(a, float), jnp.float32)  # noqa: E731
    return PoseDemand(jax.tree.map(f32, model_geometry(tentacle)), f32(tentacle.plants.a1), f32(tentacle.plants.b),
                  f32(segment.DUTY_MAX - segment.DUTY_CENTER))


@functools.partial(jax.jit, static_argnames=("balance",))
def _ik_block(goals, lengths, twists, low, high, q0, block, count, demand, balance):
    key = jax.random.fold_in(jax.random.key(0), block)  # the random restarts' draws, per block
    valid = jnp.arange(goals.shape[0]) < count
    result = solve_ik_trajectory(goals, lengths, twists, low, high, q0, key=key, valid=valid, balance=balance,
                                 lean=None if demand is None else demand.lean)
    return result, result.angles[-1]


def plan_tip_path(t, goals, lengths, twists, ranges_rad, demand: PoseDemand | None = None,
                  balance: bool = True) -> Plan:
    """IK along a tip path ``goals`` (T, 3) [m] at times ``t``, warm-started from block to
    block, then the blend from rest. With ``balance`` (default) each pose is the one (of the many
    that reach its goal) that leans least on the segments' ranges and, given ``demand``
    (:func:`pose_demand`), on their duty room (:func:`tentacle.solve_ik_trajectory`'s balancing)."""
    ranges_rad = np.asarray(ranges_rad, float)
    goals = np.asarray(goals, float)
    n = len(goals)
    padded = np.concatenate([goals, np.repeat(goals[-1:], -n % IK_BLOCK, axis=0)]).astype(np.float32)
    args = (_f32(lengths), _f32(twists), _f32(ranges_rad[:, 0]), _f32(ranges_rad[:, 1]))
    q = np.zeros(len(lengths), np.float32)
    blocks = []
    for start in range(0, len(padded), IK_BLOCK):
        result, q = _ik_block(padded[start:start + IK_BLOCK], *args, q, np.int32(start // IK_BLOCK),
                              np.int32(n - start), demand, bool(balance))
        blocks.append(jax.tree.map(np.asarray, result))
    result = jax.tree.map(lambda *parts: np.concatenate(parts)[:n], *blocks)
    angles = np.asarray(result.angles, float)
    residual = np.asarray(result.residual_m, float)
    return Plan(np.asarray(t), float(t[1] - t[0]), _ramp_in(t, angles), goals, residual,
                int(np.sum(~np.asarray(result.reachable))))


def rebalance_plan(plan: Plan, tentacle: Tentacle) -> Plan:
    """``plan``'s tip path with its poses balanced on ``tentacle``'s own duty demand
    (:func:`pose_demand`: its lumped model and plants, e.g. an identified tentacle's), the
    same goals, times and blend from rest; an angle plan (no tip path) is returned as it is.

    Why: a pose's hold asks each segment for a duty set by that segment's a1 and b. Poses
    balanced on the description's nominal plants put a weaker fabricated segment at its clamp;
    balanced on its own fit they spread the load over the others (measured on 8 held-out
    tentacles, shipped figure-eight: tentacles with a segment clamped 10 % of the run or more
    0.25 -> 0.12, tip RMS p95 7.2 -> 5.8 mm; docs/benchmarks.md)."""
    if not np.all(np.isfinite(plan.tip_goal)):
        return plan
    return plan_tip_path(plan.t, plan.tip_goal, tentacle.lengths_m, tentacle.twists_rad, tentacle.ranges_rad,
                         demand=pose_demand(tentacle))


def plan_angles(t, angles) -> Plan:
    """A plan straight from per-segment angles (T, S) [rad], blended in from rest."""
    angles = np.asarray(angles, float)
    nan = np.full((len(t), 3), np.nan)
    return Plan(np.asarray(t), float(t[1] - t[0]), _ramp_in(t, angles), nan, np.zeros(len(t)), 0)


def default_path(kind: str, t, lengths, duration_s: float, scale: float = 1.0) -> np.ndarray:
    """The built-in tip paths for a tentacle hanging along +z: a figure-eight or a circle
    below the base, sized to its length (times ``scale``), two loops over the run (at least
    5 s per loop). The center sits where the tip of a tentacle bent by the path's size is."""
    total = float(np.sum(lengths))
    center = (0.0, 0.0, total * (1.0 - 0.15 * scale))
    total = total * scale
    period = max(5.0, (float(duration_s) - RAMP_S) / 2.0)
    if kind == "figure-eight":
        return figure_eight(t, center, 0.5 * total, 0.3 * total, period)
    if kind == "circle":
        return circle(t, center, 0.2 * total, period)
    raise ValueError(f"unknown trajectory {kind!r}; choose one of {', '.join(TRAJECTORIES)}")


@functools.partial(jax.jit, static_argnames=("every",))
def _mirror(model: segment.ReferenceModelParams, targets, every: int, dt):
    def coordinator_tick(carry, target):
        state, x_m_past, tick = carry
        u_c = segment.inverse_dynamics_uc(model, target, state.x_m, state.v_m, x_m_past, every * dt)

        def one(i, st):
            return segment.reference_model_step(model, st, u_c, (tick + i).astype(jnp.float32) * dt, dt)

        nxt = jax.lax.fori_loop(0, every, one, state)
        return (nxt, state.x_m, tick + every), (u_c, state.x_m)

    zero = jnp.zeros_like(targets[0])
    start = (segment.ReferenceModelState(zero, zero), zero, jnp.int32(0))
    _, (u_c, x_m) = jax.lax.scan(coordinator_tick, start, targets)
    return u_c, x_m


def plan_setpoints(model: segment.ReferenceModelParams, x_d, every: int, dt: float):
    """The coordinator's u_c per update from desired angles, eq. (9)-(10) on a mirrored
    reference model.

    Row ``c`` of ``x_d`` (``(T_c, S)`` [rad], or any batch after the time axis) is the
    desired angle at update ``c`` (tick ``c * every``). The setpoint sent at update ``c``
    aims the reference model at ``x_d[c + 1]`` one horizon (``every`` ticks) ahead:
    ``a_R = (x_d[c+1] - 2 x_m(n) + x_m(n - k)) / (k dt)^2``, ``u_c = (a_R + a1m x_m + a2m
    v_m) / b_m`` (saturated), and the mirror then runs the segment's own reference model
    for ``k`` ticks on that u_c, as the segment will.

    Returns:
        ``(u_c, x_m)``: the setpoints [duty units] and the mirrored x_m at each update
        [rad], both shaped like ``x_d``.
    """
    x_d = jnp.asarray(x_d, jnp.float32)
    targets = jnp.concatenate([x_d[1:], x_d[-1:]], axis=0)
    model = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), model)
    u_c, x_m = _mirror(model, targets, int(every), jnp.float32(dt))
    return np.asarray(u_c), np.asarray(x_m)


@jax.jit
def _tips(lengths, twists, q):
    frames = jax.vmap(segment_frames, in_axes=(0, None, None))(q, lengths, twists)
    return frames[:, -1, :3, 3]


_backbones = jax.jit(jax.vmap(backbone_points, in_axes=(0, None, None)))


def _f32(a) -> np.ndarray:
    return np.asarray(a, np.float32)


def tip_path(lengths, twists, q):
    """The tip [m] of configurations ``q`` (T, S) [rad], ``(T, 3)``."""
    return np.asarray(_tips(_f32(lengths), _f32(twists), _f32(q)), float)


def backbone_path(lengths, twists, q):
    """Points along every arc [m] of configurations ``q`` (T, S) [rad], for drawing:
    ``(T, S, 17, 3)`` (:func:`tentacle._kinematics.backbone_points` per row)."""
    return np.asarray(_backbones(_f32(q), _f32(lengths), _f32(twists)))


#: Sizes tried for a built-in path, largest first, until inverse kinematics reaches all of it.
PATH_SCALES = (1.0, 0.8, 0.64, 0.5, 0.4, 0.3)
#: The most segments a tip path is planned for. IK's Jacobian is S forward passes of the
#: S-segment chain, so a plan's cost grows as S^2: from seconds at 8 and 32 segments to minutes
#: at this size, and about half an hour at 1024 (docs/benchmarks.md). Per-segment angles
#: (``angles_csv``, the knob trajectory) need no IK and have no such limit.
MAX_IK_SEGMENTS = 256


#: How a tip path's IK poses are chosen among those that reach each goal (:func:`plan_path`):
#: ``duty``, off the ranges' edges and the duty room (:func:`pose_demand`); ``range``, off the
#: ranges' edges only; ``none``, the pose damped least squares finds from the previous one.
BALANCES = ("duty", "range", "none")


def default_balance(feedforward: str) -> str:
    """The balancing a plan for ``feedforward`` gets by default: ``duty`` for the two-channel
    feedforward, ``none`` for eq9-10 and the open-loop inverse.

    Measured on the shipped figure-eight (docs/compare.md): balanced poses keep held-out segments
    off their duty clamp, which the two-channel loop turns into accuracy (held-out p50 10.5 ->
    8.5 mm, p95 18.8 -> 12.2); the poses spread the bending over more segments, and a loop that
    does not feed the coupling forward (eq9-10) or does not close it (inverse) tracks them worse
    (nominal 19.2 -> 25.6 mm, 9.0 -> 10.2)."""
    return "duty" if feedforward == "two-channel" else "none"


def check_balance(balance: str | None, feedforward: str) -> str:
    """``balance`` (:data:`BALANCES`), or :func:`default_balance` of ``feedforward`` for None;
    :class:`segment.ParameterError` naming ``balance`` for another value."""
    balance = default_balance(feedforward) if balance is None else balance
    if balance not in BALANCES:
        raise ParameterError("balance", f"balance must be one of {', '.join(BALANCES)}, got {balance!r}")
    return balance


def plan_path(tentacle: Tentacle, trajectory: str, duration_s: float, seed: int = 0, angles_csv=None,
              waypoints_csv=None, knob_if_unreachable: bool = False, balance: str | None = None):
    """The plan at the coordinator's rate from a built-in path, ``--angles-csv`` or ``--waypoints``
    (simulation and deployment share it); returns ``(plan, trajectory name, path scale)``.

    ``balance`` (:data:`BALANCES`; default :func:`default_balance` of the description's
    feedforward): how a tip path's poses are chosen (angle paths are taken as given).

    ``knob_if_unreachable`` (deployment): a built-in tip path that the tentacle cannot reach
    at any scale (a tentacle of one or two segments) becomes the knob trajectory in angle
    space, instead of a path IK can only approximate."""
    balance = check_balance(balance, tentacle.feedforward)
    how = dict(balance=balance != "none", demand=pose_demand(tentacle) if balance == "duty" else None)
    t = _times(duration_s, COORDINATOR_HZ)
    scale = None
    if angles_csv is not None and waypoints_csv is not None:
        raise ParameterError("angles_csv", "angles_csv and waypoints: give one, not both")
    if angles_csv is not None:
        t_src, angles = read_angles_csv(angles_csv)
        if angles.shape[1] != len(tentacle.lengths_m):
            raise ValueError(f"{angles_csv}: {angles.shape[1]} angle columns for {len(tentacle.lengths_m)} segments")
        low, high = tentacle.ranges_rad[:, 0], tentacle.ranges_rad[:, 1]
        if np.any(angles < low - 1e-9) or np.any(angles > high + 1e-9):
            raise ValueError(f"{angles_csv}: angles outside the segments' ranges")
        plan = plan_angles(t, resample(t_src, angles, t))
        trajectory = "csv"
    elif (waypoints_csv is not None or trajectory != "knob") and len(tentacle.lengths_m) > MAX_IK_SEGMENTS:
        raise ValueError(f"a tip path for {len(tentacle.lengths_m)} segments: inverse kinematics plans one for at "
                         f"most {MAX_IK_SEGMENTS} (its cost grows as the square of the segments); give per-segment "
                         "angles instead (an angle CSV, or the knob trajectory)")
    elif waypoints_csv is not None:
        times, points = read_waypoints_csv(waypoints_csv)
        goals = waypoints(t, times, points)
        plan = plan_tip_path(t, goals, tentacle.lengths_m, tentacle.twists_rad, tentacle.ranges_rad, **how)
        trajectory = "waypoints"
    elif trajectory == "knob":
        plan = plan_angles(t, knob_angles(seed, t, tentacle.ranges_rad))
    else:
        # The built-in shapes are sized to the tentacle's length; one that its ranges cannot
        # reach (a short or stiff-ranged tentacle) is shrunk until IK reaches all of it.
        # Each scale is tried on every 20th sample first (IK on a path it cannot reach runs to
        # its iteration limit on every sample); the full path is solved once, at the chosen scale.
        args = (tentacle.lengths_m, tentacle.twists_rad, tentacle.ranges_rad)
        for scale in PATH_SCALES:
            goals = default_path(trajectory, t, tentacle.lengths_m, duration_s, scale)
            if plan_tip_path(t[::20], goals[::20], *args, **how).unreachable == 0:
                break
        else:
            if knob_if_unreachable:
                return plan_angles(t, knob_angles(seed, t, tentacle.ranges_rad)), "knob", None
        plan = plan_tip_path(t, goals, *args, **how)
    return plan, trajectory, scale
