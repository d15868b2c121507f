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
goal starts from the previous solution (``lax.scan``), then moves along the tip's null space
to the reaching pose that leans least on the ranges (and on any other limit the caller
weighs: the planner weighs the duty a pose's hold asks, :func:`tentacle.pose_demand`), so no
segment sits at its range's edge where another pose would do. The result says whether the goal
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
#: The range balancing (:func:`_balance`): the power of its load, its largest step [rad], its
#: pseudo-inverse's damping, and its steps per goal along a trajectory (each goal starts from
#: the previous one's balanced pose, so a few steps follow the path).
BALANCE_POWER = 8
BALANCE_STEP_RAD = 0.02
BALANCE_DAMPING = 1e-3
BALANCE_ITERATIONS = 12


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


def range_lean(q, low, high):
    """``(q - c) / w`` (S,): each angle's lean on its range, ``c`` and ``w`` the range's centre
    and half-width [rad] (+-1 at its edges)."""
    return (q - 0.5 * (low + high)) / (0.5 * (high - low))


def pose_load(leans):
    """``sum(lean^p)`` over a pose's leans (each +-1 at its limit), ``p`` = :data:`BALANCE_POWER`:
    a smooth stand-in for the largest ``|lean|``."""
    return jnp.sum(leans ** BALANCE_POWER)


def _balance(q0, goal, lengths, twists, low, high, iterations, lean=None):
    """Moves ``q0`` along the tip's null space to lower the load ``h`` = :func:`pose_load` of its
    :func:`range_lean` (and of ``lean(q)``, if given: any other leans, 1 at their limits), keeping the tip on
    ``goal`` (a gradient projection, Liegeois 1977): with ``J+ = J^T (J J^T + lambda^2 I)^-1``,

        dq = -s (I - J+ J) grad h / max|(I - J+ J) grad h| + J+ e,   q <- clip(q + dq, low, high)

    at most ``s`` [rad] a step, accepted when the load falls and the tip stays within
    :data:`TOLERANCE_M` / 2 (and ``s`` grows), refused otherwise (``s`` shrinks). A redundant
    tentacle reaches most goals with many poses; the least loaded keeps every segment off its
    range's edge, where a weaker actuator than the nominal one saturates."""
    tip_error = lambda q: goal - segment_frames(q, lengths, twists)[-1][:3, 3]  # noqa: E731

    def load(q):
        leans = range_lean(q, low, high)
        return pose_load(leans if lean is None else jnp.concatenate([leans, lean(q)]))

    load_gradient = jax.grad(load)

    def step(_, carry):
        q, size = carry
        jac = -jax.jacfwd(tip_error)(q)
        pinv = jac.T @ jnp.linalg.inv(jac @ jac.T + BALANCE_DAMPING**2 * jnp.eye(3, dtype=q.dtype))
        grad = load_gradient(q)
        null = grad - pinv @ (jac @ grad)
        move = -size * null / (jnp.max(jnp.abs(null)) + 1e-12)
        q_new = jnp.clip(q + move + pinv @ tip_error(q), low, high)
        better = (load(q_new) < load(q)) & \
            (jnp.linalg.norm(tip_error(q_new)) <= 0.5 * TOLERANCE_M)
        return jnp.where(better, q_new, q), jnp.where(better, jnp.minimum(size * 1.5, BALANCE_STEP_RAD), size * 0.5)

    q, _ = jax.lax.fori_loop(0, iterations, step, (q0, jnp.asarray(BALANCE_STEP_RAD, q0.dtype)))
    return q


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


def solve_ik_trajectory(goals, lengths, twists, low, high, q0=None, *, key=None, valid=None,
                        balance: bool = True, lean=None) -> IKResult:
    """:func:`solve_ik` along ``goals`` (T, 3) [m], each warm-started from the previous solution.

    The warm start alone runs first (at most :data:`WARM_ITERATIONS` steps); the random
    starts are tried only for a goal it does not reach, so a smooth path costs a few
    steps per goal. ``valid`` (T,) bool, optional: goals marked False (padding to a fixed
    length) are skipped at no cost; their rows hold the previous solution, flagged reachable.
    ``balance`` (default): each reached pose then moves along the tip's null space to the one
    that leans least on the ranges (:func:`_balance`), the tip staying on its goal; ``lean``
    (optional, ``q (S,) -> (K,)``, traceable): further leans it weighs, 1 at their limits.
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
        result = jax.lax.cond(residual <= TOLERANCE_M, lambda _: result_at(q_warm, residual),
                              lambda _: solve_ik(goal, lengths, twists, low, high, q, key=k), None)
        if not balance:
            return result
        q_bal = _balance(result.angles, goal, lengths, twists, low, high, BALANCE_ITERATIONS, lean)
        residual = jnp.linalg.norm(goal - segment_frames(q_bal, lengths, twists)[-1][:3, 3])
        return jax.lax.cond(result.reachable, lambda _: result_at(q_bal, residual), lambda _: result, None)

    def step(q, inputs):
        goal, k, use = inputs
        result = jax.lax.cond(use, lambda _: solve(q, goal, k), lambda _: result_at(q, jnp.zeros((), q.dtype)), None)
        return result.angles, result

    q_start = jnp.zeros(lengths.shape[0], jnp.result_type(lengths, float)) if q0 is None else q0
    _, results = jax.lax.scan(step, q_start, (goals, jax.random.split(key, goals.shape[0]), valid))
    return results
