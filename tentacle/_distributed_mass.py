"""The distributed-mass model: each segment's mass at Gauss nodes along its own arc.

A plant richer than the coordinator's lumped model (:mod:`tentacle._dynamics`, which states the
model and its equations): segment i's mass ``m_i`` sits at the nodes ``sigma_k`` of its arc
(:data:`ARC_FRACTIONS`, masses ``m_i w_k``), the rest of what ``tip_mass_kg`` holds (the payload)
at the tips. A node at arc fraction ``sigma`` is the tip of the sub-arc of length ``sigma L`` bent
by ``sigma q``, so in the segment's base frame (``c0``, ``c2`` its bending plane) it lies at
``r = sigma L (v(sigma q) c0 + s(sigma q) c2)``, its own Jacobian column is ``r_q = sigma^2 L
(v'(sigma q) c0 + s'(sigma q) c2)``, and ``r_qq = sigma^3 L (v'' c0 + s'' c2)``. Nothing else has
inertia: ``M = sum_p m_p J_p^T J_p`` over every node and tip mass (no ``diag(J)`` term); the
segment's identified core keeps ``K = a1 J``, ``D = a2 J``, ``B = b J`` with ``J = k / a1``.

Shapes: per-segment arrays ``(S,) + batch``, lists of S batch arrays in the loop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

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

#: Gauss-Legendre nodes per arc of the ``distributed`` model. Three integrate a polynomial of
#: degree 5 in the arc fraction exactly: the straight arc's inertia (``sigma^4``) is exact,
#: and the bent arc's (a few radians) within 1e-4 (``tests/test_dynamics.py``).
ARC_NODES = 3
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(ARC_NODES)
#: The nodes' arc fractions ``sigma_k`` in (0, 1) and weights ``w_k`` (sum 1).
ARC_FRACTIONS = tuple(float(x) for x in 0.5 * (_GAUSS_X + 1.0))
ARC_WEIGHTS = tuple(float(w) for w in 0.5 * _GAUSS_W)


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
    arcs = g.arc_mass_kg
    return ([g.tip_mass_kg[t] - 0.5 * (arcs[t] + arcs[t + 1]) for t in range(n_seg - 1)]
            + [g.tip_mass_kg[n_seg - 1] - 0.5 * arcs[n_seg - 1]])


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
    return _implicit_tick(g, m, forces, qd, qd_free, gain_v, b, dt, xp, token)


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
