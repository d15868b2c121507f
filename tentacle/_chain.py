"""The tentacle as a chain, the pieces its two mass models share: the geometry, 3-vectors as
tuples of batch arrays, staged computation for XLA, and the unrolled Cholesky solve.

:mod:`tentacle._dynamics` (masses lumped at the tips) and :mod:`tentacle._distributed_mass` (each
segment's mass along its arc) both build on it. Shapes: every per-segment array is ``(S,) + batch``
and every operation is elementwise over the batch.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Geometry(NamedTuple):
    """What the coupled model needs, per segment ``(S,) + batch`` unless said.

    Attributes:
        lengths_m: arc lengths [m].
        cos_twist, sin_twist: the twist of each segment's bending plane about the
            backbone, relative to the previous one (as cosine and sine).
        tip_mass_kg: the mass lumped at each segment's tip [kg]: half its own mass and
            half the next segment's (each segment's mass split between its two ends), and
            the payload at the last tip.
        inertia: ``J_i = k_i / a1_i`` [kg m^2], the segment's own inertia (in the
            ``distributed`` model only the scale of its identified core: ``K = a1 J``,
            ``D = a2 J``, ``B = b J``).
        gravity: gravity in the base frame [m/s^2], ``(3,)`` or ``(3,) + batch``.
        arc_mass_kg: each segment's own mass [kg], which the ``distributed`` coupling
            spreads along its arc (the lumped models split it between its two ends, inside
            ``tip_mass_kg``); ``None`` where only the lumped models run. The
            ``distributed`` model keeps at tip ``t`` what ``tip_mass_kg`` holds beyond the
            halves of the two segments that meet there, ``tip_mass_kg[t] - (arc_mass_kg[t] +
            arc_mass_kg[t + 1]) / 2`` (0 from :func:`geometry`), and the payload at the last tip.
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

    ``tip_mass_kg = ((m_0 + m_1) / 2, ..., (m_(S-2) + m_(S-1)) / 2, m_(S-1) / 2 + payload)``
    [kg] (each segment's mass split between its two ends; the base's half does not move),
    ``inertia = stiffness / a1`` [kg m^2], the twists [rad] as cosine and sine, ``arc_mass_kg =
    masses_kg`` (for the ``distributed`` coupling); per-segment arguments ``(S,) + batch``,
    ``payload_kg`` scalar or ``batch``.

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
    tip_mass = xp.concatenate([0.5 * (masses[:-1] + masses[1:]), (0.5 * masses[-1] + payload)[None]], axis=0)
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


def _gravity_vector(g: Geometry):
    return tuple(g.gravity[k] for k in range(3))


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


def _implicit_tick(g: Geometry, m, forces, qd, qd_free, gain_v, b, dt, xp=jnp, token=None) -> list:
    """The implicit tick both coupled models share (:func:`tentacle.tick_coupling`): solve
    ``(diag(B dt / Gamma_v) + M - J) q'(n+1) = diag(B dt / Gamma_v) q'_free + (M - J) q'(n) - dt (C q' + G)``
    and return the input correction ``(q'(n+1) - q'_free) / Gamma_v`` [duty units] per segment.
    ``m``: the upper triangle of ``M - J`` (lists of S batch arrays; its diagonal is updated in
    place), ``forces``: ``C q' + G`` [N m] per segment."""
    n_seg = len(qd)
    diag = [b[i] * g.inertia[i] * dt / gain_v[i] for i in range(n_seg)]
    rhs = []
    for i in range(n_seg):
        carried = sum(((m[min(i, k)][max(i, k)]) * qd[k] for k in range(n_seg)), 0.0)
        rhs.append(diag[i] * qd_free[i] + carried - dt * forces[i])
    for i in range(n_seg):
        m[i][i] = m[i][i] + diag[i]
    rate = _cholesky_solve(m, rhs, xp, token)
    return [(rate[i] - qd_free[i]) / gain_v[i] for i in range(n_seg)]


def model_geometry(tentacle) -> Geometry:
    """The coupled model as the coordinator knows it, from a :class:`tentacle.Tentacle`: lumped
    masses, ``J = k / a1`` with the description's plants' ``a1``; float64 NumPy, no batch."""
    a1 = np.asarray(tentacle.plants.a1, float)
    g = geometry(tentacle.lengths_m, tentacle.twists_rad, tentacle.masses_kg, tentacle.tip_payload_kg,
                 tentacle.stiffness_nm_per_rad, a1, tentacle.gravity_m_s2)
    return Geometry(*(np.asarray(a, float) for a in g))
