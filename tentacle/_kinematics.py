"""Piecewise-constant-curvature (PCC) kinematics of a tentacle of 1-DOF bending segments.

Segment ``i`` is a circular arc of length ``L_i`` whose tip tangent turns through its
bending angle ``q_i`` (the angle its curvature sensor reads and its controller tracks).
Its bending plane is turned by ``twist_i`` about the backbone tangent at its base,
relative to the previous segment's bending plane, so 1-DOF segments make 3D shapes.

Frames are homogeneous 4 x 4 transforms; the tentacle's base frame has the backbone
along +z. With ``Rz`` a rotation about the local backbone and the arc bending in the
local x-z plane::

    T_base(i+1) = T_base(i) Rz(twist_i) A(q_i, L_i)
    A(q, L) = [[Ry(q), L ((1 - cos q) / q, 0, sin q / q)], [0, 1]]

A straight segment (q = 0) is exact: near zero the two ratios come from their Taylor
series, so values and gradients stay finite there. Everything is written for one
tentacle (``q``: ``(S,)``) and batches with ``jax.vmap``; Jacobians by autodiff.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: Below this |q| [rad] the arc's ratios come from their series (exact to float64 rounding).
SERIES_BELOW_RAD = 1e-3


def _arc_ratios(q):
    """``((1 - cos q) / q, sin q / q)``, smooth through q = 0 (value and derivatives)."""
    small = jnp.abs(q) < SERIES_BELOW_RAD
    safe = jnp.where(small, 1.0, q)  # keeps the unused branch's gradient finite
    q2 = q * q
    versine = jnp.where(small, q / 2.0 - q * q2 / 24.0 + q * q2 * q2 / 720.0, (1.0 - jnp.cos(safe)) / safe)
    sine = jnp.where(small, 1.0 - q2 / 6.0 + q2 * q2 / 120.0, jnp.sin(safe) / safe)
    return versine, sine


def _rz(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.array([[c, -s, z, z], [s, c, z, z], [z, z, o, z], [z, z, z, o]])


def arc_transform(q, length):
    """The tip frame of one arc in its base frame (bending in the local x-z plane), 4 x 4."""
    versine, sine = _arc_ratios(q)
    c, s = jnp.cos(q), jnp.sin(q)
    z, o = jnp.zeros_like(q), jnp.ones_like(q)
    return jnp.array([[c, z, s, length * versine], [z, o, z, z], [-s, z, c, length * sine], [z, z, z, o]])


def segment_frames(q, lengths, twists):
    """Base frames of every segment and the tip frame: ``(S + 1, 4, 4)`` [m].

    ``q``, ``lengths`` [m], ``twists`` [rad]: ``(S,)``. Frame ``i`` is segment ``i``'s base
    after its twist (its x-axis points where it bends for ``q > 0``); the last is the tip.
    """
    def step(frame, inputs):
        qi, length, twist = inputs
        base = frame @ _rz(twist)
        return base @ arc_transform(qi, length), base

    tip, bases = jax.lax.scan(step, jnp.eye(4, dtype=jnp.result_type(q, float)), (q, lengths, twists))
    return jnp.concatenate([bases, tip[None]], axis=0)


def backbone_points(q, lengths, twists, per_segment: int = 16):
    """Points along every arc, for drawing: ``(S, per_segment + 1, 3)`` [m]."""
    frames = segment_frames(q, lengths, twists)[:-1]
    fractions = jnp.linspace(0.0, 1.0, per_segment + 1)

    def along(frame, qi, length):
        local = jax.vmap(lambda f: arc_transform(f * qi, f * length)[:3, 3])(fractions)
        return local @ frame[:3, :3].T + frame[:3, 3]

    return jax.vmap(along)(frames, q, lengths)


def tip_position(q, lengths, twists):
    """The tip's position [m], ``(3,)``."""
    return segment_frames(q, lengths, twists)[-1, :3, 3]


def tip_jacobian(q, lengths, twists):
    """``d tip / d q`` [m/rad], ``(3, S)``, by forward-mode autodiff."""
    return jax.jacfwd(tip_position)(q, lengths, twists)


def sample_workspace(key, n: int, lengths, twists, low, high):
    """Tip positions ``(n, 3)`` [m] of ``n`` configurations drawn uniformly within each
    segment's range ``[low, high]`` [rad], and those configurations ``(n, S)``."""
    q = jax.random.uniform(key, (n, lengths.shape[0]), minval=low, maxval=high)
    return jax.vmap(tip_position, in_axes=(0, None, None))(q, lengths, twists), q
