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

The ``distributed`` coupling is a plant richer than that model: each segment's mass ``m_i``
lies along its own arc (three Gauss nodes, :data:`ARC_FRACTIONS`; a node at arc fraction
``sigma`` is the tip of the sub-arc ``sigma L`` bent by ``sigma q``), the payload at the last tip,
and its inertia comes from that mass and the geometry alone: ``M = sum_p m_p J_p^T J_p`` over the
nodes, no ``diag(J)`` of its own (a straight segment's own inertia is then ``m L^2 / 20``). The
actuator keeps its identified scale: ``K = a1 J``, ``D = a2 J``, ``B = b J`` with ``J = k / a1``, so
its static gain ``b / a1`` and its slow pole (about ``a1 / a2``) are the identified ones, while its
fast pole moves from ``a2`` to about ``a2 J / M_own`` (well beyond 1 kHz where ``J >> m L^2 / 20``;
the implicit tick keeps it stable). ``M`` comes from composite bodies (the mass, first moment and
inertia tensor of everything beyond each tip, summed inward), ``C q' + G`` from the same
Newton-Euler pass over the nodes. A segment alone is then not exactly its identified model.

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

#: Coupling options: the full model (masses lumped at the tips), the gravity moment only,
#: independent segments, or the full model with each segment's mass along its arc.
COUPLINGS = ("full", "gravity", "none", "distributed")

#: Gauss-Legendre nodes per arc of the ``distributed`` model. Three integrate a polynomial of
#: degree 5 in the arc fraction exactly: the straight arc's inertia (``sigma^4``) is exact,
#: and the bent arc's (a few radians) within 1e-4 (``tests/test_dynamics.py``).
ARC_NODES = 3
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(ARC_NODES)
#: The nodes' arc fractions ``sigma_k`` in (0, 1) and weights ``w_k`` (sum 1).
ARC_FRACTIONS = tuple(float(x) for x in 0.5 * (_GAUSS_X + 1.0))
ARC_WEIGHTS = tuple(float(w) for w in 0.5 * _GAUSS_W)


class Geometry(NamedTuple):
    """What the coupled model needs, per segment ``(S,) + batch`` unless said.

    Attributes:
        lengths_m: arc lengths [m].
        cos_twist, sin_twist: the twist of each segment's bending plane about the
            backbone, relative to the previous one (as cosine and sine).
        tip_mass_kg: the mass lumped at each segment's tip [kg]: the next segment's
            mass, and the payload at the last tip.
        inertia: ``J_i = k_i / a1_i`` [kg m^2], the segment's own inertia (in the
            ``distributed`` model only the scale of its identified core: ``K = a1 J``,
            ``D = a2 J``, ``B = b J``).
        gravity: gravity in the base frame [m/s^2], ``(3,)`` or ``(3,) + batch``.
        arc_mass_kg: each segment's own mass [kg], which the ``distributed`` coupling
            spreads along its arc (the lumped models put it at the previous tip, inside
            ``tip_mass_kg``); ``None`` where only the lumped models run. The
            ``distributed`` model keeps at tip ``t`` what ``tip_mass_kg`` holds beyond the
            next segment's own mass, ``tip_mass_kg[t] - arc_mass_kg[t + 1]`` (0 from
            :func:`geometry`), and the payload ``tip_mass_kg[-1]`` at the last tip.
    """

    lengths_m: jnp.ndarray
    cos_twist: jnp.ndarray
    sin_twist: jnp.ndarray
    tip_mass_kg: jnp.ndarray
    inertia: jnp.ndarray
    gravity: jnp.ndarray
    arc_mass_kg: jnp.ndarray | None = None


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
    cosine and sine, ``arc_mass_kg = masses_kg`` (for the ``distributed`` coupling); per-segment
    arguments ``(S,) + batch``, ``payload_kg`` scalar or ``batch``.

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
    return Geometry(lengths_m, xp.cos(twists), xp.sin(twists), tip_mass, inertia, xp.asarray(gravity, dtype),
                    masses)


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
    * ``distributed``: as ``full``, with ``M``, ``C``, ``G`` of each segment's mass along its arc
      (Gauss nodes, :data:`ARC_FRACTIONS`) and no ``diag(J)`` inertia of its own.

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
    if coupling == "distributed":
        return _distributed_terms(g, q, qd, core_accel, xp)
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
    ``-G / B``; ``none``: zeros; ``distributed``: the same solve with the distributed model's
    ``M``, ``C q' + G``.
    """
    n_seg = len(q)
    if coupling == "none":
        return [xp.zeros_like(q[i]) for i in range(n_seg)]
    if coupling == "gravity":
        # -G / B: the gravity acceleration -G / J in duty units. Short enough that XLA's
        # copies cost less than a barrier would.
        accel = coupling_terms(g, q, qd, None, "gravity", xp)
        return [accel[i] / b[i] for i in range(n_seg)]
    if coupling == "distributed":
        return _distributed_tick(g, q, qd, qd_free, gain_v, b, dt, xp, token)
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


def energy(g: Geometry, q, qd, a1, coupling: str = "full"):
    """Total energy [J], ``batch``: ``1/2 q'^T M q' + 1/2 sum a1 J q^2 - sum_t mu_t g . p_t``
    (``coupling="distributed"``: its ``M`` and the potential of every node and tip mass)."""
    if coupling == "distributed":
        return _distributed_energy(g, q, qd, a1)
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


# ---- The distributed-mass model: each segment's mass at Gauss nodes along its arc.
#
# Segment i's mass m_i sits at the nodes sigma_k of its arc (ARC_FRACTIONS, masses m_i w_k), the
# rest of what tip_mass_kg holds (the payload) at the tips. A node at arc fraction sigma is the tip
# of the sub-arc of length sigma L bent by sigma q, so in the segment's base frame (c0, c2 its
# bending plane) it lies at r = sigma L (v(sigma q) c0 + s(sigma q) c2), its own Jacobian column is
# r_q = sigma^2 L (v'(sigma q) c0 + s'(sigma q) c2), and r_qq = sigma^3 L (v'' c0 + s'' c2). Nothing
# else has inertia: M = sum_p m_p J_p^T J_p over every node and tip mass (no diag(J) term); the
# segment's identified core keeps K = a1 J, D = a2 J, B = b J with J = k / a1.


class _NodePass(NamedTuple):
    """The outward pass of the distributed model: :class:`_Pass` plus each segment's arc nodes."""

    axes: list
    arcs: list
    arc_rates: list
    tips: list
    accels: list
    nodes: list  # per segment, per arc node: (r from the segment's base, own column r_q, p'' or None)


def _node_local_terms(q, xp=jnp, second: bool = True) -> list:
    """Per segment ``(sin q, cos q) + arc_terms(q)`` and then ``arc_terms(sigma_k q)`` for each arc
    node (each ``(v, s, v', s')``, plus ``(v'', s'')`` with ``second``); stacked under JAX as
    :func:`_local_terms`."""
    width = 6 if second else 4
    terms = []
    for qi in q:
        sq, cq = sin_cos(qi, xp)
        row = (sq, cq) + _arc_terms(qi, sq, cq, xp)[:width]
        for fraction in ARC_FRACTIONS:
            fq = fraction * qi
            sf, cf = sin_cos(fq, xp)
            row = row + _arc_terms(fq, sf, cf, xp)[:width]
        terms.append(row)
    if xp is not jnp:
        return terms
    stacked = jnp.stack([jnp.stack(jnp.broadcast_arrays(*t)) for t in terms])
    return [tuple(stacked[i, k] for k in range(stacked.shape[1])) for i in range(len(q))]


def _outward_nodes(g: Geometry, q, qd=None, qdd=None, xp=jnp, token=None) -> _NodePass:
    """:func:`_outward` with the arc nodes: their offsets, own columns and, given ``qd`` and
    ``qdd``, accelerations (each segment one stage with ``token``)."""
    n_seg = len(q)
    width = 6 if qd is not None else 4
    state = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), _ZERO, _ZERO, _ZERO, _ZERO)
    out = _NodePass([], [], [], [], [], [])
    local = _staged(lambda: _node_local_terms(q, xp, second=qd is not None), token)

    def segment_step(i, state):
        c0, c1, c2, origin, omega, alpha, accel = state
        ct, st = g.cos_twist[i], g.sin_twist[i]
        c0, c1 = _add(_scale(ct, c0), _scale(st, c1)), _sub(_scale(ct, c1), _scale(st, c0))
        terms = local[i]
        sq, cq = terms[0], terms[1]
        length = g.lengths_m[i]
        points = []
        for k, fraction in enumerate((1.0,) + ARC_FRACTIONS):
            v, s, dv, ds = terms[2 + k * width:6 + k * width]
            scale = length * fraction
            r = _add(_scale(scale * v, c0), _scale(scale * s, c2))
            r_q = _add(_scale(scale * fraction * dv, c0), _scale(scale * fraction * ds, c2))
            acc = None
            if qd is not None:
                ddv, dds = terms[6 + k * width:8 + k * width]
                r_qq = _add(_scale(scale * fraction * fraction * ddv, c0), _scale(scale * fraction * fraction * dds, c2))
                acc = _add(accel, _cross(alpha, r), _cross(omega, _cross(omega, r)),
                           _scale(2.0 * qd[i], _cross(omega, r_q)), _scale(qd[i] * qd[i], r_qq), _scale(qdd[i], r_q))
            points.append((r, r_q, acc))
        arc, arc_rate, tip_accel = points[0]
        origin = _add(origin, arc)
        if qd is not None:
            accel = tip_accel
            alpha = _add(alpha, _scale(qd[i], _cross(omega, c1)), _scale(qdd[i], c1))
            omega = _add(omega, _scale(qd[i], c1))
        c0, c2 = _sub(_scale(cq, c0), _scale(sq, c2)), _add(_scale(sq, c0), _scale(cq, c2))
        return (c0, c1, c2, origin, omega, alpha, accel), (arc, arc_rate, tuple(points[1:]))

    for i in range(n_seg):
        state, (arc, arc_rate, nodes) = _staged(lambda i=i, state=state: segment_step(i, state), token)
        out.axes.append(state[1])
        out.arcs.append(arc)
        out.arc_rates.append(arc_rate)
        out.tips.append(state[3])
        out.nodes.append(nodes)
        if qd is not None:
            out.accels.append(state[6])
    return out


def _point_masses(g: Geometry, n_seg: int) -> list:
    """The distributed model's mass at each tip [kg]: what ``tip_mass_kg`` holds beyond the next
    segment's own mass (which lies along that segment's arc), and the payload at the last tip."""
    if g.arc_mass_kg is None:
        raise ValueError("the distributed coupling needs Geometry.arc_mass_kg (each segment's own mass); "
                         "build the geometry with tentacle.geometry")
    return [g.tip_mass_kg[t] - g.arc_mass_kg[t + 1] for t in range(n_seg - 1)] + [g.tip_mass_kg[n_seg - 1]]


def _node_forces(g: Geometry, frames: _NodePass, point_mass, with_inertia: bool) -> list:
    """``sum_p m_p J_p^T (p'' - g)`` over every node and tip mass (Newton-Euler, inward), ``(S,)``
    list; without ``with_inertia`` the accelerations are left out: ``G(q)``."""
    gravity = _gravity_vector(g)
    n_seg = len(frames.tips)
    force, moment = _ZERO, _ZERO  # of everything beyond, about the current segment's tip
    out = [None] * n_seg
    for i in reversed(range(n_seg)):
        accel = _sub(frames.accels[i], gravity) if with_inertia else _scale(-1.0, gravity)
        force = _add(force, _scale(point_mass[i], accel))
        total = _dot(frames.arc_rates[i], force) + _dot(frames.axes[i], moment)
        moment = _add(moment, _cross(frames.arcs[i], force))  # now about the segment's base
        for k, (r, r_q, acc) in enumerate(frames.nodes[i]):
            accel = _sub(acc, gravity) if with_inertia else _scale(-1.0, gravity)
            f = _scale(g.arc_mass_kg[i] * ARC_WEIGHTS[k], accel)
            total = total + _dot(r_q, f)
            moment = _add(moment, _cross(r, f))
            force = _add(force, f)
        out[i] = total
    return out


def _shifted_inertia(inertia, first, mass, c):
    """``sum m (|d + c|^2 1 - (d + c)(d + c)^T)`` from ``inertia = sum m (|d|^2 1 - d d^T)``,
    ``first = sum m d`` and ``mass = sum m`` (parallel axes); symmetric 3 x 3 as
    ``(xx, yy, zz, xy, xz, yz)``."""
    hc = 2.0 * _dot(first, c)
    cc = _dot(c, c)
    xx, yy, zz, xy, xz, yz = inertia
    return (xx + hc - 2.0 * first[0] * c[0] + mass * (cc - c[0] * c[0]),
            yy + hc - 2.0 * first[1] * c[1] + mass * (cc - c[1] * c[1]),
            zz + hc - 2.0 * first[2] * c[2] + mass * (cc - c[2] * c[2]),
            xy - first[0] * c[1] - c[0] * first[1] - mass * c[0] * c[1],
            xz - first[0] * c[2] - c[0] * first[2] - mass * c[0] * c[2],
            yz - first[1] * c[2] - c[1] * first[2] - mass * c[1] * c[2])


def _point_inertia(mass, r):
    """``m (|r|^2 1 - r r^T)`` as ``(xx, yy, zz, xy, xz, yz)``."""
    rr = _dot(r, r)
    return (mass * (rr - r[0] * r[0]), mass * (rr - r[1] * r[1]), mass * (rr - r[2] * r[2]),
            -mass * r[0] * r[1], -mass * r[0] * r[2], -mass * r[1] * r[2])


def _inertia_times(inertia, a):
    xx, yy, zz, xy, xz, yz = inertia
    return (xx * a[0] + xy * a[1] + xz * a[2], xy * a[0] + yy * a[1] + yz * a[2], xz * a[0] + yz * a[1] + zz * a[2])


def _node_mass_matrix(g: Geometry, frames: _NodePass, point_mass, token=None):
    """``M = sum_p m_p J_p^T J_p`` of the distributed model, upper triangle as
    :func:`carried_mass_matrix`, by composite bodies (linear in the nodes, S^2 / 2 entries).

    ``B_k``, everything beyond segment ``k``'s tip (its tip mass and every point of the
    segments after it), moves with ``q_k`` rigidly: column ``k`` of a point of ``B_k`` at ``d``
    from ``tip_k`` is ``e_k + a_k x d`` (``e_k`` the arc's own rate at its tip, ``a_k`` its
    bending axis). From ``B_k``'s mass ``m``, first moment ``h`` and inertia tensor ``I`` about
    ``tip_k`` (summed from the tip inward, parallel axes) and the sums over segment ``k``'s own
    nodes (``s1 = sum m r_q``, ``s2 = sum m r x r_q``, ``s3 = sum m |r_q|^2``, ``r`` from its
    base), unit ``q_k''`` exerts at segment ``k``'s base the force ``P_k = m e_k + a_k x h + s1``
    and moment ``R_k = h x e_k + I a_k + s2 + arc_k x (m e_k + a_k x h)``, so that

        M_kk = e_k . (m e_k + a_k x h) + a_k . (h x e_k + I a_k) + s3,
        M_ik = e_i . P_k + a_i . (R_k + (base_k - tip_i) x P_k)     (i < k).

    With ``token`` the moments and the entries are one stage each (:func:`_staged`).
    """
    n_seg = len(frames.tips)

    def loads():
        out = [None] * n_seg
        mass, first, inertia = 0.0, _ZERO, (0.0,) * 6  # of B_k about tip_k
        for k in reversed(range(n_seg)):
            if k < n_seg - 1:  # B_(k+1) from tip_(k+1) to tip_k, then segment k+1's own nodes
                c = frames.arcs[k + 1]
                inertia = _shifted_inertia(inertia, first, mass, c)
                first = _add(first, _scale(mass, c))
                for w, (r, _, _) in zip(ARC_WEIGHTS, frames.nodes[k + 1]):
                    m_p = g.arc_mass_kg[k + 1] * w
                    mass = mass + m_p
                    first = _add(first, _scale(m_p, r))
                    inertia = tuple(x + y for x, y in zip(inertia, _point_inertia(m_p, r)))
            mass = mass + point_mass[k]
            e, a = frames.arc_rates[k], frames.axes[k]
            force = _add(_scale(mass, e), _cross(a, first))
            moment = _add(_cross(first, e), _inertia_times(inertia, a))
            s1, s2, s3 = _ZERO, _ZERO, 0.0
            for w, (r, r_q, _) in zip(ARC_WEIGHTS, frames.nodes[k]):
                m_p = g.arc_mass_kg[k] * w
                s1 = _add(s1, _scale(m_p, r_q))
                s2 = _add(s2, _scale(m_p, _cross(r, r_q)))
                s3 = s3 + m_p * _dot(r_q, r_q)
            diagonal = _dot(e, force) + _dot(a, moment) + s3
            out[k] = (diagonal, _add(force, s1), _add(moment, s2, _cross(frames.arcs[k], force)))
        return out

    per_segment = _staged(loads, token)

    def entries():
        m = [[None] * n_seg for _ in range(n_seg)]
        for k in range(n_seg):
            diagonal, force, moment = per_segment[k]
            m[k][k] = diagonal
            base = frames.tips[k - 1] if k else _ZERO
            for i in range(k):
                lever = _sub(base, frames.tips[i])
                m[i][k] = _dot(frames.arc_rates[i], force) + _dot(frames.axes[i], _add(moment, _cross(lever, force)))
        return m

    return _staged(entries, token)


def _distributed_terms(g: Geometry, q, qd, core_accel, xp=jnp) -> list:
    """:func:`coupling_terms` of the distributed model: ``-M^-1 (G + C q' + (M - J) a)``."""
    n_seg = len(q)
    point = _point_masses(g, n_seg)
    frames = _outward_nodes(g, q, qd, core_accel, xp=xp)
    forces = _node_forces(g, frames, point, with_inertia=True)  # M a + C q' + G
    m = _node_mass_matrix(g, frames, point)
    return _cholesky_solve(m, [g.inertia[i] * core_accel[i] - forces[i] for i in range(n_seg)], xp)


def _distributed_tick(g: Geometry, q, qd, qd_free, gain_v, b, dt, xp=jnp, token=None) -> list:
    """:func:`tick_coupling` of the distributed model: the same implicit tick with ``M - J`` from
    the nodes (``M`` has no ``diag(J)`` of its own, so ``M - J`` may be indefinite; the tick's
    matrix ``M + diag(B dt / Gamma_v - J)`` is positive definite, since ``Gamma_v < b dt``)."""
    n_seg = len(q)
    point = _point_masses(g, n_seg)
    frames = _outward_nodes(g, q, qd, [0.0] * n_seg, xp=xp, token=token)
    forces = _staged(lambda: _node_forces(g, frames, point, with_inertia=True), token)  # C q' + G
    m = _node_mass_matrix(g, frames, point, token)
    for i in range(n_seg):
        m[i][i] = m[i][i] - g.inertia[i]  # M - J
    diag = [b[i] * g.inertia[i] * dt / gain_v[i] for i in range(n_seg)]
    rhs = []
    for i in range(n_seg):
        carried = sum(((m[min(i, k)][max(i, k)]) * qd[k] for k in range(n_seg)), 0.0)
        rhs.append(diag[i] * qd_free[i] + carried - dt * forces[i])
    for i in range(n_seg):
        m[i][i] = m[i][i] + diag[i]
    rate = _cholesky_solve(m, rhs, xp, token)
    return [(rate[i] - qd_free[i]) / gain_v[i] for i in range(n_seg)]


def _distributed_energy(g: Geometry, q, qd, a1):
    n_seg = len(q)
    point = _point_masses(g, n_seg)
    frames = _outward_nodes(g, q)
    m = _node_mass_matrix(g, frames, point)
    kinetic = 0.0
    for i in range(n_seg):
        for k in range(i, n_seg):
            kinetic = kinetic + (1.0 if i == k else 2.0) * 0.5 * m[i][k] * qd[i] * qd[k]
    elastic = 0.5 * sum(a1[i] * g.inertia[i] * q[i] ** 2 for i in range(n_seg))
    gravity = _gravity_vector(g)
    potential = 0.0
    for t in range(n_seg):
        base = frames.tips[t - 1] if t else _ZERO
        potential = potential - point[t] * _dot(gravity, frames.tips[t])
        for k, (r, _, _) in enumerate(frames.nodes[t]):
            potential = potential - g.arc_mass_kg[t] * ARC_WEIGHTS[k] * _dot(gravity, _add(base, r))
    return kinetic + elastic + potential


# ---- The model's terms one by one (host-side comparisons and the coordinator's feedforward).


def mass_matrix(g: Geometry, q, coupling: str = "full", xp=jnp):
    """``M(q)`` [kg m^2], ``(S, S) + batch``: ``diag(J) + sum_t mu_t J_t^T J_t`` (``full``) or the
    distributed model's ``sum_p m_p J_p^T J_p`` (``distributed``)."""
    n_seg = len(q)
    if coupling == "distributed":
        m = _node_mass_matrix(g, _outward_nodes(g, q, xp=xp), _point_masses(g, n_seg))
    elif coupling == "full":
        m = carried_mass_matrix(g, _outward(g, q, xp=xp))
        for i in range(n_seg):
            m[i][i] = m[i][i] + g.inertia[i]
    else:
        raise ValueError(f"mass_matrix: coupling 'full' or 'distributed', got {coupling!r}")
    full = [[m[min(i, k)][max(i, k)] for k in range(n_seg)] for i in range(n_seg)]
    return xp.stack([xp.stack(xp.broadcast_arrays(*row)) for row in full])


def gravity_moments(g: Geometry, q, coupling: str = "full", xp=jnp):
    """``G(q)`` [N m], ``(S,) + batch``: the generalized gravity force (``full`` and ``gravity``:
    the lumped masses; ``distributed``: every node and tip mass)."""
    n_seg = len(q)
    if coupling == "distributed":
        forces = _node_forces(g, _outward_nodes(g, q, xp=xp), _point_masses(g, n_seg), with_inertia=False)
    elif coupling in ("full", "gravity"):
        forces = _generalized_forces(g, _outward(g, q, xp=xp), with_inertia=False)
    else:
        raise ValueError(f"gravity_moments: coupling 'full', 'gravity' or 'distributed', got {coupling!r}")
    return xp.stack(xp.broadcast_arrays(*forces))


def coupling_force(g: Geometry, q, qd, qdd, coupling: str = "full", xp=jnp) -> list:
    """The coupling force ``F_c = (M(q) - J) q'' + C(q, q') q' + G(q)`` [N m] per segment, a list
    of S batch arrays, by one Newton-Euler pass (no mass matrix, linear in S): what the tentacle
    adds to each identified core's ``J q'' + D q' + K q = B m`` at the motion ``(q, q', q'')``.
    ``gravity``: ``G``; ``none``: zeros. The coordinator's inverse dynamics
    (:mod:`tentacle._feedforward`): ``m = (q'' + a2 q' + a1 q) / b + F_c / (b J)``."""
    n_seg = len(q)
    if coupling == "none":
        return [xp.zeros_like(xp.asarray(q[i])) for i in range(n_seg)]
    if coupling == "gravity":
        return _generalized_forces(g, _outward(g, q, xp=xp), with_inertia=False)
    if coupling == "distributed":
        forces = _node_forces(g, _outward_nodes(g, q, qd, qdd, xp=xp), _point_masses(g, n_seg), with_inertia=True)
        return [forces[i] - g.inertia[i] * qdd[i] for i in range(n_seg)]
    if coupling != "full":
        raise ValueError(f"unknown coupling {coupling!r}; choose one of {', '.join(COUPLINGS)}")
    return _generalized_forces(g, _outward(g, q, qd, qdd, xp=xp), with_inertia=True)
