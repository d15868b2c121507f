"""Inverse kinematics: tip goals -> per-segment bending angles within each segment's range.

Projected damped least squares (Levenberg-Marquardt on the tip error, the angles clipped
to their ranges after each step, the damping adapted per step): for a residual ``e``
(the tip position error [m], and optionally ``w (d - z_tip)`` for a tip direction goal
``d``) with Jacobian ``J`` (autodiff, :func:`tentacle._kinematics.tip_jacobian`),

    dq = J^T (J J^T + lambda^2 I)^-1 e,   q <- clip(q + dq, low, high)

accepted when the error falls (then ``lambda`` shrinks), refused otherwise (it grows).
A tentacle is redundant and its ranges make the problem non-convex, so each goal is
solved from several starts (the warm start and random configurations within the
ranges) and the best kept, unless the warm start reaches the goal (then it is kept, so a
trajectory's poses stay on one branch). Batched over goals with ``vmap``; along a trajectory each
goal starts from the previous solution (``lax.scan``). The result says whether the goal
was reached: the residual, the angles at their limits, and ``reachable`` (residual below
``tolerance_m``), never a silently wrong pose.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._kinematics import segment_frames

#: A goal is reached when the tip is within this distance of it [m].
TOLERANCE_M = 1e-3
#: Iterations per start, and the random starts besides the warm one.
ITERATIONS = 120
RANDOM_STARTS = 7
#: Weight of a tip-direction error against a position error [m per unit of direction].
DIRECTION_WEIGHT_M = 0.05
#: A descent stops early once the tip error is below this [m].
CONVERGED_M = 1e-6
#: Along a trajectory, the warm start's steps before the random starts are tried.
WARM_ITERATIONS = 30
#: An angle within this of its bound [rad] counts as at the limit.
AT_LIMIT_RAD = 1e-6


class IKResult(NamedTuple):
    """Attributes: ``angles`` [rad] ``(..., S)``; ``residual_m`` (tip position error [m]);
    ``direction_error`` (``|d - z_tip|``, 0 without a direction goal); ``reachable``;
    ``at_low``, ``at_high``: angles at their limits ``(..., S)``."""

    angles: jnp.ndarray
    residual_m: jnp.ndarray
    direction_error: jnp.ndarray
    reachable: jnp.ndarray
    at_low: jnp.ndarray
    at_high: jnp.ndarray


def _errors(q, goal, direction, use_direction, lengths, twists):
    tip = segment_frames(q, lengths, twists)[-1]
    position = goal - tip[:3, 3]
    heading = jnp.where(use_direction, direction - tip[:3, 2], 0.0)
    return jnp.concatenate([position, DIRECTION_WEIGHT_M * heading])


def _descend(q0, goal, direction, use_direction, lengths, twists, low, high, iterations=ITERATIONS):
    """Projected damped least squares from ``q0``: at most ``iterations`` steps, stopping early
    once the error is below :data:`CONVERGED_M` (float32 rounding of the tip)."""
    residual = lambda q: _errors(q, goal, direction, use_direction, lengths, twists)  # noqa: E731

    def step(carry):
        q, e, damping, i = carry
        jac = -jax.jacfwd(residual)(q)  # d tip / d q (the residual is goal minus tip)
        lhs = jac @ jac.T + damping**2 * jnp.eye(jac.shape[0], dtype=q.dtype)
        q_new = jnp.clip(q + jac.T @ jnp.linalg.solve(lhs, e), low, high)
        e_new = residual(q_new)
        better = jnp.sum(e_new**2) < jnp.sum(e**2)
        return (jnp.where(better, q_new, q), jnp.where(better, e_new, e),
                jnp.where(better, damping * 0.5, damping * 3.0), i + 1)

    def going(carry):
        _, e, damping, i = carry
        return (i < iterations) & (jnp.sum(e**2) > CONVERGED_M**2) & (damping < 1e6)

    q_start = jnp.clip(q0, low, high)
    start = (q_start, residual(q_start), jnp.asarray(0.01, q0.dtype), jnp.int32(0))
    q, e, _, _ = jax.lax.while_loop(going, step, start)
    return q, e


def solve_ik(goal, lengths, twists, low, high, q0=None, direction=None, *, key=None,
             tolerance_m: float = TOLERANCE_M) -> IKResult:
    """Angles putting the tip at ``goal`` (3,) [m] (and its z-axis along ``direction`` (3,),
    if given), from ``q0`` (S,) [rad] and :data:`RANDOM_STARTS` random starts; one goal.
    ``vmap`` it over goals."""
    n = lengths.shape[0]
    q0 = jnp.zeros(n, jnp.result_type(lengths, float)) if q0 is None else jnp.asarray(q0)
    key = jax.random.key(0) if key is None else key
    use_direction = direction is not None
    direction = jnp.zeros(3) if direction is None else direction / jnp.linalg.norm(direction)
    starts = jnp.concatenate([q0[None], jax.random.uniform(key, (RANDOM_STARTS, n), q0.dtype, low, high)])
    qs, es = jax.vmap(_descend, in_axes=(0,) + (None,) * 7)(starts, goal, direction, use_direction, lengths,
                                                               twists, low, high)
    # The warm start wins whenever it reaches the goal: along a trajectory the pose stays on its branch.
    costs = jnp.sum(es[:, :3] ** 2, axis=1)
    best = jnp.where(costs[0] <= tolerance_m**2, 0, jnp.argmin(jnp.sum(es**2, axis=1)))
    q, e = qs[best], es[best]
    residual = jnp.linalg.norm(e[:3])
    direction_error = jnp.linalg.norm(e[3:]) / DIRECTION_WEIGHT_M
    reachable = residual <= tolerance_m
    if use_direction:
        reachable = reachable & (direction_error <= tolerance_m / DIRECTION_WEIGHT_M)
    return IKResult(q, residual, direction_error, reachable, q <= low + AT_LIMIT_RAD, q >= high - AT_LIMIT_RAD)


def solve_ik_trajectory(goals, lengths, twists, low, high, q0=None, *, key=None, valid=None) -> IKResult:
    """:func:`solve_ik` along ``goals`` (T, 3) [m], each warm-started from the previous solution.

    The warm start alone runs first (at most :data:`WARM_ITERATIONS` steps); the random
    starts are tried only for a goal it does not reach, so a smooth path costs a few
    steps per goal. ``valid`` (T,) bool, optional: goals marked False (padding to a fixed
    length) are skipped at no cost; their rows hold the previous solution, flagged reachable.
    """
    key = jax.random.key(0) if key is None else key
    direction = jnp.zeros(3, lengths.dtype)
    valid = jnp.ones(goals.shape[0], bool) if valid is None else valid

    def result_at(q, residual):
        return IKResult(q, residual, jnp.zeros((), q.dtype), residual <= TOLERANCE_M,
                        q <= low + AT_LIMIT_RAD, q >= high - AT_LIMIT_RAD)

    def solve(q, goal, k):
        q_warm, e_warm = _descend(q, goal, direction, False, lengths, twists, low, high, WARM_ITERATIONS)
        residual = jnp.linalg.norm(e_warm[:3])
        return jax.lax.cond(residual <= TOLERANCE_M, lambda _: result_at(q_warm, residual),
                            lambda _: solve_ik(goal, lengths, twists, low, high, q, key=k), None)

    def step(q, inputs):
        goal, k, use = inputs
        result = jax.lax.cond(use, lambda _: solve(q, goal, k), lambda _: result_at(q, jnp.zeros((), q.dtype)), None)
        return result.angles, result

    q_start = jnp.zeros(lengths.shape[0], jnp.result_type(lengths, float)) if q0 is None else q0
    _, results = jax.lax.scan(step, q_start, (goals, jax.random.split(key, goals.shape[0]), valid))
    return results
