"""Coupled Lagrangian dynamics of a tentacle of 1-DOF PCC segments, batch-last.

The model, for S segments with bending angles ``q`` [rad] (the kinematics of
:mod:`tentacle._kinematics`)::

    M(q) q'' + C(q, q') q' + G(q) + K q + D q' = B m

* ``m`` is each segment's effective input [duty units]: what the plant chain of
  :mod:`sims` (valves, PWM, dead time, asymmetry, moment limit, drift) makes of its duty.
* ``K = diag(a1 J)``, ``D = diag(a2 J)``, ``B = diag(b J)``, with ``J_i = k_i / a1_i`` the
  segment's own inertia about its bending [kg m^2] from its bending stiffness ``k_i``
  [N m/rad]. So ``x'' + a2 x' + a1 x = b m`` (the identified model, errata section 1) is
  the segment on the bench: its own mass and inertia are inside its identified a1, a2, b.
* What a segment carries: the mass of segment ``i + 1`` (its end caps, connector and
  valves) is lumped at the tip of segment ``i``, the tip payload at the last tip. With
  ``mu_t`` the mass at tip ``t`` and ``p_t`` its position (base frame)::

      T = 1/2 sum_i J_i q_i'^2 + 1/2 sum_t mu_t |p_t'|^2,   V = 1/2 q^T K q - sum_t mu_t g . p_t

  so ``M = diag(J) + sum_t mu_t J_t^T J_t`` (``J_t = dp_t/dq``, 3 x S), ``G = -sum_t mu_t
  J_t^T g``, and ``C q'`` are the velocity-product terms. A segment alone and unloaded
  carries nothing: M = J, C = G = 0, and it is exactly its identified model (gravity
  then does not act on it, as on the bench with gravity normal to its bending plane).

Columns of ``J_t`` are analytic (no autodiff in the loop): for ``i <= t``,

    d p_t / d q_i = R_i p'(q_i) + a_i x (p_t - p_(i+1))

the segment's own arc term plus its bending axis ``a_i`` crossed with the lever arm.
The forces ``G + C q' + (M - J) a`` come from one Newton-Euler pass (accelerations out
along the arc, forces and moments back), and ``M`` from the columns; the S x S solve is
an unrolled Cholesky over the batch.

In continuous time (:func:`coupling_acceleration`) the coupling adds ``delta = -M^-1 (G +
C q' + (M - J) a)`` to each core's acceleration ``a = b m - a1 q - a2 q'`` (exactly 0 for a
segment alone). The 1 kHz loop (:func:`tick_coupling`) integrates each core exactly
(zero-order hold, as :func:`sims.plant_step`), so the stiff pole (tau2 about 2 ms) stays
stable, and adds the coupling as an input correction, its inertial part implicit over
the tick (a test compares it with RK4 at 20 kHz).

Shapes: every per-segment array is ``(S,) + batch`` (segments first, tentacles last),
and the code is elementwise over the batch, so one call runs B tentacles at once.
``gravity`` is ``(3,) + batch`` or ``(3,)``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._arc_terms import _arc_terms, sin_cos

#: Coupling options: the full model, the gravity moment only, or independent segments.
COUPLINGS = ("full", "gravity", "none")


class Geometry(NamedTuple):
    """What the coupled model needs, per segment ``(S,) + batch`` unless said.

    Attributes:
        lengths_m: arc lengths [m].
        cos_twist, sin_twist: the twist of each segment's bending plane about the
            backbone, relative to the previous one (as cosine and sine).
        tip_mass_kg: the mass lumped at each segment's tip [kg]: the next segment's
            mass, and the payload at the last tip.
        inertia: ``J_i = k_i / a1_i`` [kg m^2], the segment's own inertia.
        gravity: gravity in the base frame [m/s^2], ``(3,)`` or ``(3,) + batch``.
    """

    lengths_m: jnp.ndarray
    cos_twist: jnp.ndarray
    sin_twist: jnp.ndarray
    tip_mass_kg: jnp.ndarray
    inertia: jnp.ndarray
    gravity: jnp.ndarray


#: The default bending stiffness holds the gravity moment of everything a segment carries,
#: straight and horizontal, this many times over (so a hanging arm bends by about 1/3 rad
#: at most under its own weight, a pose dependence MRAC can absorb).
STIFFNESS_MARGIN = 3.0


def default_stiffness(lengths_m, masses_kg, payload_kg: float, a1, gravity_m_s2) -> np.ndarray:
    """Bending stiffness per segment [N m/rad] where a description gives none.

    ``k_i = max(STIFFNESS_MARGIN |g| sum_(t >= i) mu_t (L_i + ... + L_t), a1_i m_i L_i^2 / 20)``:
    :data:`STIFFNESS_MARGIN` times the moment of the masses it carries (straight, horizontal,
    about its base), and at least the stiffness that gives its own mass (spread along the
    arc, whose inertia about the bend is ``m L^2 / 20`` when straight) its identified a1.
    """
    lengths = np.asarray(lengths_m, float)
    masses = np.asarray(masses_kg, float)
    tip_mass = np.concatenate([masses[1:], [float(payload_kg)]])
    g = float(np.linalg.norm(gravity_m_s2))
    # The moment segment i carries, sum_(t >= i) mu_t (P_(t+1) - P_i) with P the arc length up to
    # a segment's base, as two suffix sums (linear in S: descriptions of thousands of segments).
    reach = np.cumsum(lengths)  # P_(t+1)
    carried = np.cumsum((tip_mass * reach)[::-1])[::-1] - (reach - lengths) * np.cumsum(tip_mass[::-1])[::-1]
    own = np.asarray(a1, float) * masses * lengths**2 / 20.0
    return np.maximum(STIFFNESS_MARGIN * g * carried, own)


def geometry(lengths_m, twists_rad, masses_kg, payload_kg, stiffness_nm_per_rad, a1, gravity) -> Geometry:
    """The :class:`Geometry` of a tentacle from its description's numbers (any batch).

    ``tip_mass_kg = (m_1, ..., m_(S-1), payload)`` [kg] (each segment carries the next one's
    mass, the last the payload), ``inertia = stiffness / a1`` [kg m^2], the twists [rad] as
    cosine and sine; per-segment arguments ``(S,) + batch``, ``payload_kg`` scalar or ``batch``.

    NumPy in: float32 NumPy arrays (computed on the host: these are the rollouts' inputs, not
    part of the loop). Any JAX array or tracer in: ``jax.numpy``, in the arguments' precision
    (at least float32), so the result is differentiable in every argument (a payload or a mass
    under ``jax.grad``, as :func:`tentacle._closed_loop.tentacle_closed_loop` uses it).
    """
    args = (lengths_m, twists_rad, masses_kg, payload_kg, stiffness_nm_per_rad, a1, gravity)
    leaves = jax.tree.leaves(args)
    if any(isinstance(leaf, jax.Array) for leaf in leaves):
        xp, dtype = jnp, jnp.result_type(jnp.float32, *leaves)
    else:
        xp, dtype = np, np.float32
    lengths_m = xp.asarray(lengths_m, dtype)
    masses = xp.asarray(masses_kg, dtype)
    payload = xp.broadcast_to(xp.asarray(payload_kg, dtype), masses.shape[1:])
    tip_mass = xp.concatenate([masses[1:], payload[None]], axis=0)
    twists = xp.asarray(twists_rad, dtype)
    inertia = xp.asarray(stiffness_nm_per_rad, dtype) / xp.asarray(a1, dtype)
    return Geometry(lengths_m, xp.cos(twists), xp.sin(twists), tip_mass, inertia, xp.asarray(gravity, dtype))


# ---- 3-vectors as tuples of batch arrays: every operation stays elementwise over the batch.

def _add(*vs):
    return tuple(sum(c) for c in zip(*vs))


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _scale(s, a):
    return tuple(s * x for x in a)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


_ZERO = (0.0, 0.0, 0.0)


def _staged(compute, token):
    """``compute()``, evaluated inside a conditional's branch so that XLA stores each of
    its outputs once.

    XLA's CPU fusion copies a cheap elementwise producer into every consumer; along this
    unrolled chain (frames, the mass matrix, the Cholesky factor, each read many times)
    the copies multiply until compile and run times explode (measured: minutes to
    compile, and 1 s per call at 1000 tentacles). ``jax.lax.optimization_barrier`` does
    not stop it (XLA drops it before fusion); the branches of a conditional are never
    fused into their users. Computing inside the branch, rather than passing values
    already computed through it, leaves XLA nothing to copy: a branch that returns its own
    operands costs a copy per array (about 600 copies a tick for the 8-segment full
    coupling). So a stage returns only what it computes, never an input. ``token`` is a
    traced boolean that is always true (the rollout passes ``tick >= 0``); with ``None``,
    ``compute()`` is called as it is (and NumPy can run it).
    """
    if token is None:
        return compute()

    def skipped():
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(compute))

    return jax.lax.cond(token, compute, skipped)


class _Pass(NamedTuple):
    """The outward pass: per segment its bending axis, arc vectors and tip position."""

    axes: list  # a_i, the bending axis of segment i (its base frame's y) [-]
    arcs: list  # r_i = R_i p(q_i), base to tip of segment i [m]
    arc_rates: list  # R_i p'(q_i), its own Jacobian column at its tip [m/rad]
    tips: list  # p_(i+1), the tip of segment i [m]
    accels: list  # the tip's acceleration for q'' = given accelerations [m/s^2] (or None)


def _local_terms(q, xp=jnp, second: bool = True) -> list:
    """Per segment ``(sin q, cos q) + arc_terms(q)``, each segment's own nonlinear terms
    (without ``second``, the arc's second derivatives are left out: ``(sin, cos, v, s, v', s')``).

    Under JAX they are stacked into one ``(S, 6 or 8) + batch`` array: every value the
    chain of frames reads many times is then computed once. As separate arrays XLA's CPU
    fusion copied them into each consumer (the gravity moment of an 8-segment tentacle
    computed each sine 8 times, 64 in all); short expressions like these stack cheaply
    (long ones do not: see :func:`coupling_terms`).
    """
    terms = []
    for qi in q:
        sq, cq = sin_cos(qi, xp)
        terms.append(((sq, cq) + _arc_terms(qi, sq, cq, xp))[:None if second else 6])
    if xp is not jnp:
        return terms
    stacked = jnp.stack([jnp.stack(jnp.broadcast_arrays(*t)) for t in terms])
    return [tuple(stacked[i, k] for k in range(stacked.shape[1])) for i in range(len(q))]


def _outward(g: Geometry, q, qd=None, qdd=None, xp=jnp, token=None) -> _Pass:
    """Frames along the tentacle and, given ``qd`` and ``qdd``, the tips' accelerations.

    With ``token`` (see :func:`_staged`) each segment's frame, position, rates and arc
    vectors are one stage: every output (a tip, an axis, an acceleration) then reads them
    instead of redoing the whole chain of rotations from the base.
    """
    n_seg = len(q)
    # base frame columns, origin, angular velocity and acceleration, tip acceleration
    state = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), _ZERO, _ZERO, _ZERO, _ZERO)
    out = _Pass([], [], [], [], [])
    local = _staged(lambda: _local_terms(q, xp, second=qd is not None), token)

    def segment_step(i, state):
        c0, c1, c2, origin, omega, alpha, accel = state
        ct, st = g.cos_twist[i], g.sin_twist[i]
        c0, c1 = _add(_scale(ct, c0), _scale(st, c1)), _sub(_scale(ct, c1), _scale(st, c0))
        sq, cq, v, s, dv, ds = local[i][:6]
        length = g.lengths_m[i]
        arc = _add(_scale(length * v, c0), _scale(length * s, c2))
        arc_rate = _add(_scale(length * dv, c0), _scale(length * ds, c2))
        origin = _add(origin, arc)
        if qd is not None:
            # p'' of the tip: base acceleration, rotation of the base frame, and the arc's own terms.
            ddv, dds = local[i][6:]
            arc_accel = _add(_scale(length * ddv, c0), _scale(length * dds, c2))
            w_cross_arc = _cross(omega, arc)
            accel = _add(accel, _cross(alpha, arc), _cross(omega, w_cross_arc),
                         _scale(2.0 * qd[i], _cross(omega, arc_rate)),
                         _scale(qd[i] * qd[i], arc_accel), _scale(qdd[i], arc_rate))
            alpha = _add(alpha, _scale(qd[i], _cross(omega, c1)), _scale(qdd[i], c1))
            omega = _add(omega, _scale(qd[i], c1))
        c0, c2 = _sub(_scale(cq, c0), _scale(sq, c2)), _add(_scale(sq, c0), _scale(cq, c2))
        return (c0, c1, c2, origin, omega, alpha, accel), (arc, arc_rate)

    for i in range(n_seg):
        state, (arc, arc_rate) = _staged(lambda i=i, state=state: segment_step(i, state), token)
        out.axes.append(state[1])
        out.arcs.append(arc)
        out.arc_rates.append(arc_rate)
        out.tips.append(state[3])
        if qd is not None:
            out.accels.append(state[6])
    return out


def _gravity_vector(g: Geometry):
    return tuple(g.gravity[k] for k in range(3))


def _generalized_forces(g: Geometry, frames: _Pass, with_inertia: bool):
    """``sum_t mu_t J_t^T (p_t'' - g)`` by the inward pass (Newton-Euler), ``(S,)`` list.

    With ``with_inertia=False`` the accelerations are left out: ``G(q)``.
    """
    gravity = _gravity_vector(g)
    n_seg = len(frames.tips)
    force, moment = _ZERO, _ZERO  # about the current segment's tip
    out = [None] * n_seg
    for i in reversed(range(n_seg)):
        accel = _sub(frames.accels[i], gravity) if with_inertia else _scale(-1.0, gravity)
        force = _add(force, _scale(g.tip_mass_kg[i], accel))
        out[i] = _dot(frames.arc_rates[i], force) + _dot(frames.axes[i], moment)
        # Carry the force and its moment to this segment's base, the previous segment's tip.
        moment = _add(moment, _cross(frames.arcs[i], force))
    return out


def carried_mass_matrix(g: Geometry, frames: _Pass, token=None):
    """``sum_t mu_t J_t^T J_t``: the inertia of what each segment carries, S x S nested
    lists (upper triangle filled, ``[i][k]`` for ``i <= k``, the rest ``None``). With
    ``token`` every tip's Jacobian columns are one stage and the entries another
    (:func:`_staged`), so no entry recomputes a column."""
    n_seg = len(frames.tips)
    # Column i of J_t for i < t; column t is the segment's own arc rate.
    lever = _staged(lambda: [[_add(frames.arc_rates[i], _cross(frames.axes[i], _sub(frames.tips[t], frames.tips[i])))
                              for i in range(t)] for t in range(n_seg)], token)

    def entries():
        m = [[0.0] * n_seg for _ in range(n_seg)]
        for t in range(n_seg):
            cols = lever[t] + [frames.arc_rates[t]]
            for i in range(t + 1):
                weighted = _scale(g.tip_mass_kg[t], cols[i])
                for k in range(i, t + 1):
                    m[i][k] = m[i][k] + _dot(weighted, cols[k])
        return [[m[i][k] if k >= i else None for k in range(n_seg)] for i in range(n_seg)]

    return _staged(entries, token)


def _cholesky_solve(m, rhs, xp=jnp, token=None):
    """Solve ``m x = rhs`` for symmetric positive definite ``m`` (upper triangle given),
    unrolled over the S x S entries and elementwise over the batch. With ``token`` every
    two columns of the factor, and every two entries of each triangular solve, are one
    stage (:func:`_staged`)."""
    n = len(rhs)
    low = [[None] * n for _ in range(n)]  # L[i][p], p < i
    inv_diag = [None] * n  # 1 / L[j][j]
    y = [None] * n
    x = [None] * n

    def factor(cols):
        new_low, new_inv = {}, {}

        def entry(i, p):
            return new_low.get((i, p), low[i][p])

        for j in cols:
            new_inv[j] = 1.0 / xp.sqrt(m[j][j] - sum((entry(j, p) * entry(j, p) for p in range(j)), 0.0))
            for i in range(j + 1, n):
                new_low[(i, j)] = (m[j][i] - sum((entry(i, p) * entry(j, p) for p in range(j)), 0.0)) * new_inv[j]
        return new_low, new_inv

    def forward(rows):  # L y = rhs
        new = {}
        for i in rows:
            new[i] = (rhs[i] - sum((low[i][p] * new.get(p, y[p]) for p in range(i)), 0.0)) * inv_diag[i]
        return new

    def backward(rows):  # L^T x = y
        new = {}
        for i in rows:
            new[i] = (y[i] - sum((low[p][i] * new.get(p, x[p]) for p in range(i + 1, n)), 0.0)) * inv_diag[i]
        return new

    pairs = [range(k, min(k + 2, n)) for k in range(0, n, 2)]
    for cols in pairs:
        new_low, new_inv = _staged(functools.partial(factor, cols), token)
        for (i, p), value in new_low.items():
            low[i][p] = value
        for j, value in new_inv.items():
            inv_diag[j] = value
    for rows in pairs:
        for i, value in _staged(functools.partial(forward, rows), token).items():
            y[i] = value
    for rows in reversed(pairs):
        for i, value in _staged(functools.partial(backward, rows[::-1]), token).items():
            x[i] = value
    return x


def coupling_terms(g: Geometry, q, qd, core_accel, coupling: str, xp=jnp) -> list:
    """``delta`` [rad/s^2] per segment, as a list of S batch arrays: what the tentacle adds
    to each segment's identified acceleration ``core_accel = b m - a1 q - a2 q'``.

    * ``full``: ``-M(q)^-1 (G(q) + C(q, q') q' + (M(q) - J) core_accel)``.
    * ``gravity``: ``-G(q) / J``: the identified core plus the gravity moment of
      everything beyond each segment (no inertial coupling).
    * ``none``: zeros (independent actuators).

    This is the continuous-time model (the tests' RK4 reference and energy check); the
    1 kHz loop uses :func:`tick_coupling`. ``q``, ``qd``, ``core_accel``: ``(S,) + batch``
    arrays or lists of S batch arrays (lists, not stacked arrays, in a loop: XLA on CPU
    fuses a stack of these S long expressions into one loop that branches per element,
    measured 18x slower for the gravity terms at 1000 tentacles). ``xp`` is the array
    namespace (``jax.numpy``, or ``numpy``: the same equations).
    """
    n_seg = len(q)
    if coupling == "none":
        return [xp.zeros_like(q[i]) for i in range(n_seg)]
    if coupling == "gravity":
        frames = _outward(g, q, xp=xp)
        forces = _generalized_forces(g, frames, with_inertia=False)
        return [-forces[i] / g.inertia[i] for i in range(n_seg)]
    if coupling != "full":
        raise ValueError(f"unknown coupling {coupling!r}; choose one of {', '.join(COUPLINGS)}")
    frames = _outward(g, q, qd, core_accel, xp=xp)
    forces = _generalized_forces(g, frames, with_inertia=True)
    m = carried_mass_matrix(g, frames)
    for i in range(n_seg):
        m[i][i] = m[i][i] + g.inertia[i]
    return _cholesky_solve(m, [-f for f in forces], xp)


def coupling_acceleration(g: Geometry, q, qd, core_accel, coupling: str):
    """:func:`coupling_terms` stacked: ``(S,) + batch`` [rad/s^2]."""
    return jnp.stack(coupling_terms(g, q, qd, core_accel, coupling))


def tick_coupling(g: Geometry, q, qd, qd_free, gain_v, b, dt, coupling: str, xp=jnp, token=None) -> list:
    """The input correction [duty units] per segment (a list of S batch arrays) that makes
    one exact-ZOH tick of each identified core a tick of the coupled model.

    Write the model as ``J q'' + D q' + K q = B (m - F_c / B)`` with the coupling force
    ``F_c = (M - J) q'' + C q' + G``. Over a tick the cores are exact for a held input, so
    ``q'(n+1) = q'_free + Gamma_v (-F_c / B)``, with ``q'_free`` the uncoupled tick and
    ``Gamma_v = gain_v`` the ZOH input-to-rate gain. The inertial part is taken implicitly,
    on the tick's mean acceleration ``(q'(n+1) - q'(n)) / dt``, and ``C q' + G`` at the start:

        (diag(B dt / Gamma_v) + M - J) q'(n+1) = diag(B dt / Gamma_v) q'_free + (M - J) q'(n) - dt (C q' + G)

    an S x S symmetric positive definite solve (unrolled Cholesky). The correction is
    ``(q'(n+1) - q'_free) / Gamma_v``. A segment alone (nothing carried: M = J, C = G = 0)
    gets exactly 0, so it is exactly its identified model; a heavily loaded segment is
    not made artificially stiff (an explicit split on the identified core would damp its
    velocity changes by ``(1 - exp(-a2 dt)) / (a2 dt)``, about 0.8 at 1 kHz). ``gravity``:
    ``-G / B``; ``none``: zeros.
    """
    n_seg = len(q)
    if coupling == "none":
        return [xp.zeros_like(q[i]) for i in range(n_seg)]
    if coupling == "gravity":
        # -G / B: the gravity acceleration -G / J in duty units. Short enough that XLA's
        # copies cost less than a barrier would.
        accel = coupling_terms(g, q, qd, None, "gravity", xp)
        return [accel[i] / b[i] for i in range(n_seg)]
    if coupling != "full":
        raise ValueError(f"unknown coupling {coupling!r}; choose one of {', '.join(COUPLINGS)}")
    frames = _outward(g, q, qd, [0.0] * n_seg, xp=xp, token=token)
    forces = _staged(lambda: _generalized_forces(g, frames, with_inertia=True), token)  # C q' + G
    m = carried_mass_matrix(g, frames, token)
    diag = [b[i] * g.inertia[i] * dt / gain_v[i] for i in range(n_seg)]
    rhs = []
    for i in range(n_seg):
        carried = sum(((m[min(i, k)][max(i, k)]) * qd[k] for k in range(n_seg)), 0.0)
        rhs.append(diag[i] * qd_free[i] + carried - dt * forces[i])
    for i in range(n_seg):
        m[i][i] = m[i][i] + diag[i]
    rate = _cholesky_solve(m, rhs, xp, token)
    return [(rate[i] - qd_free[i]) / gain_v[i] for i in range(n_seg)]


def energy(g: Geometry, q, qd, a1):
    """Total energy [J], ``batch``: ``1/2 q'^T M q' + 1/2 sum a1 J q^2 - sum_t mu_t g . p_t``."""
    frames = _outward(g, q)
    m = carried_mass_matrix(g, frames)
    n_seg = len(q)
    kinetic = 0.5 * sum(g.inertia[i] * qd[i] ** 2 for i in range(n_seg))
    for i in range(n_seg):
        for k in range(i, n_seg):
            kinetic = kinetic + (1.0 if i == k else 2.0) * 0.5 * m[i][k] * qd[i] * qd[k]
    elastic = 0.5 * sum(a1[i] * g.inertia[i] * q[i] ** 2 for i in range(n_seg))
    gravity = _gravity_vector(g)
    potential = -sum(g.tip_mass_kg[t] * _dot(gravity, frames.tips[t]) for t in range(n_seg))
    return kinetic + elastic + potential


def tip_positions(g: Geometry, q):
    """Every segment's tip [m], ``(S, 3) + batch``."""
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*t)) for t in _outward(g, q).tips])
