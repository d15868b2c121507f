"""Coupled Lagrangian dynamics of a tentacle of 1-DOF PCC segments, batch-last.

The model, for S segments with bending angles ``q`` [rad] (the kinematics of
:mod:`tentacle._kinematics`)::

    M(q) q'' + C(q, q') q' + G(q) + K q + D q' = B m

* ``m`` is each segment's effective input [duty units]: what the plant chain of
  :mod:`sims` (valves, PWM, dead time, asymmetry, moment limit, drift) makes of its duty.
* ``K = diag(a1 J)``, ``D = diag(a2 J)``, ``B = diag(b J)``, with ``J_i = k_i / a1_i`` the
  segment's own inertia about its bending [kg m^2] from its bending stiffness ``k_i``
  [N m/rad]. So ``x'' + a2 x' + a1 x = b m`` (the identified model, errata section 1) is
  the segment on the bench: its own inertia is inside its identified a1, a2, b (the half of
  its mass the chain puts at its tip adds to it; see below).
* What a segment carries: each segment's mass is split between its two ends (the lumped-mass
  convention of finite elements: it keeps a straight segment's first moment about the joints
  below it, m L / 2 along its chord, and overstates the moment that bends the segment itself,
  m L / 4 against a uniform arc's m L / 6 at small angles), so tip ``t`` holds
  ``(m_t + m_(t+1)) / 2``, the last tip ``m_(S-1) / 2`` and the tip payload; the base's half
  does not move. (Lumping all of segment ``i + 1``'s mass at the
  tip of segment ``i``, as a model of connector-borne mass, put the lever arms half a segment
  short of mass along the arcs: ``M`` 20 % and the gravity moments 10-100 % below the
  distributed model's, and the shipped figure-eight 4.3-4.5 mm instead of 1.7 mm at the tip on
  known plants; docs/benchmarks.md, 2026-12-24 sixth session.) With
  ``mu_t`` the mass at tip ``t`` and ``p_t`` its position (base frame)::

      T = 1/2 sum_i J_i q_i'^2 + 1/2 sum_t mu_t |p_t'|^2,   V = 1/2 q^T K q - sum_t mu_t g . p_t

  so ``M = diag(J) + sum_t mu_t J_t^T J_t`` (``J_t = dp_t/dq``, 3 x S), ``G = -sum_t mu_t
  J_t^T g``, and ``C q'`` are the velocity-product terms. A segment alone carries half its
  own mass at its tip: on the bench (gravity normal to its bending plane) G = 0 and its
  inertia grows by ``m |dp/dq|^2 / 2`` (about ``m L^2 / 8``: on the shipped segments 16 %
  of ``J`` at the base, 2.5 ``J`` at the tip), which leaves its slow pole (``~ K / D``, what a slow path feels) where the
  identification put it and lowers the fast one; massless, it is exactly its identified model.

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
lies along its own arc (three Gauss nodes, :data:`tentacle.ARC_FRACTIONS`; a node at arc fraction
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

from typing import NamedTuple

import jax.numpy as jnp

from ._arc_terms import _arc_terms, sin_cos
from ._chain import (
    _ZERO,
    Geometry,
    _add,
    _cholesky_solve,
    _cross,
    _dot,
    _gravity_vector,
    _implicit_tick,
    _scale,
    _staged,
    _sub,
)
from ._distributed_mass import (
    _distributed_energy,
    _distributed_terms,
    _distributed_tick,
    _node_forces,
    _node_mass_matrix,
    _outward_nodes,
    _point_masses,
)

#: Coupling options: the full model (masses lumped at the tips), the gravity moment only,
#: independent segments, or the full model with each segment's mass along its arc.
COUPLINGS = ("full", "gravity", "none", "distributed")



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

    With ``token`` (see :func:`tentacle._chain._staged`) each segment's frame, position, rates and arc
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
    (:func:`tentacle._chain._staged`), so no entry recomputes a column."""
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


def coupling_terms(g: Geometry, q, qd, core_accel, coupling: str, xp=jnp) -> list:
    """``delta`` [rad/s^2] per segment, as a list of S batch arrays: what the tentacle adds
    to each segment's identified acceleration ``core_accel = b m - a1 q - a2 q'``.

    * ``full``: ``-M(q)^-1 (G(q) + C(q, q') q' + (M(q) - J) core_accel)``.
    * ``gravity``: ``-G(q) / J``: the identified core plus the gravity moment of
      everything beyond each segment (no inertial coupling).
    * ``none``: zeros (independent actuators).
    * ``distributed``: as ``full``, with ``M``, ``C``, ``G`` of each segment's mass along its arc
      (Gauss nodes, :data:`tentacle.ARC_FRACTIONS`) and no ``diag(J)`` inertia of its own.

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
    return _implicit_tick(g, m, forces, qd, qd_free, gain_v, b, dt, xp, token)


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
