"""The solver machinery: batched Levenberg-Marquardt over segments, on every CPU core.

Model-independent: it runs any :class:`~segment.sysid._interface.FitModel` (a static
argument of the compiled programs) on its data NamedTuple.

* Every segment is its own problem (its own while loop, damping and stopping rule),
  ``vmap``-ed and split over the host's devices with ``shard_map``: they never talk.
* Iterations run in float32 (the fit is bound by memory traffic on a CPU) to a
  relative cost change of 1e-6, then polish in float64 to SciPy's tolerances (1e-8).
* A batched while loop runs until its slowest problem is done, so the iterations
  come in rounds and only the unconverged segments continue into the next,
  gathered into a batch padded to a power of two (few shapes, few compilations).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._interface import FitModel, Variant
from ._lm import levenberg_marquardt

#: Iterations per float32 round: after each round only the unconverged segments continue
#: (chosen from the iteration counts of ``tentacle bench fit``'s population, to waste few
#: iterations on converged segments).
ROUND_ITERATIONS = (8, 4, 4, 8, 16, 60)
#: float64 iterations after the float32 ones (most segments need one or two), and their rounds.
POLISH_ITERATIONS = 70
POLISH_ROUNDS = (2, 3, 6, 19, 40)
#: Batches up to this size run in one round (re-batching would cost more than it saves).
ONE_ROUND_MAX = 64
#: The smallest batch a straggler round is padded to.
MIN_ROUND_BATCH = 16
#: A batch is split over the devices only with at least this many problems per device.
MIN_PROBLEMS_PER_DEVICE = 16
#: Relative tolerances: float32 cannot resolve a relative cost change below ~1e-7.
TOL_FLOAT32 = 1e-6
TOL_FLOAT64 = 1e-8
#: Levenberg-Marquardt's damping at the start, and where it gives up (no descent direction left).
DAMPING_START = 1e-3
DAMPING_GIVE_UP = 1e12


def _batch_devices(n: int) -> int:
    """How many host devices a batch of ``n`` problems is split over (small ones stay on one)."""
    count = len(jax.devices())
    return count if n >= MIN_PROBLEMS_PER_DEVICE * count else 1


def _placed(data):
    """``data`` with the leading axis already split over the devices :func:`_on_devices`
    uses, so that the rounds of a fit do not copy the data to the devices every time."""
    n = jax.tree.leaves(data)[0].shape[0]
    n_dev = _batch_devices(n)
    if n_dev == 1 or n % n_dev:
        return jax.tree.map(jnp.asarray, data)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:n_dev]), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.tree.map(lambda a: jax.device_put(a, sharding), data)


def _on_devices(fn, *args):
    """Run a batched ``fn`` with its leading axis split over the host's devices (one core each).

    The batch is padded with copies of its first problem to a multiple of the
    device count; small batches stay on one device.
    """
    devices = jax.devices()
    n = jax.tree.leaves(args)[0].shape[0]
    n_dev = _batch_devices(n)
    if n_dev == 1:
        return fn(*args)
    padded = -(-n // n_dev) * n_dev
    args = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], padded - n, 0)]), args)
    mesh = jax.sharding.Mesh(np.array(devices[:n_dev]), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    out = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(*args)
    return jax.tree.map(lambda a: a[:n], out)


def normal_equations_of(model: FitModel, data, variant: Variant):
    """``z -> (J^T J, J^T r, cost)`` of one segment."""
    return functools.partial(model.normal_equations, data=data, variant=variant)


@functools.partial(jax.jit, static_argnames=("model", "variant"))
def _solve(z0, damping0, data, model: FitModel, variant: Variant, max_iter):
    def batch(z0, damping0, data):
        def one(z0, damping0, data):
            tol = TOL_FLOAT32 if z0.dtype == jnp.float32 else TOL_FLOAT64
            return levenberg_marquardt(None, z0, max_iter=max_iter, damping0=damping0, ftol=tol, xtol=tol,
                                       normal_equations=normal_equations_of(model, data, variant))
        return jax.vmap(one)(z0, damping0, data)

    return _on_devices(batch, z0, damping0, data)


def solve_in_rounds(z0, data, model: FitModel, variant: Variant, max_iter: int, rounds=ROUND_ITERATIONS):
    """Levenberg-Marquardt over the batch, re-batching the stragglers: ``(z, iterations, converged)``.

    Most segments converge in about ten iterations and a few need fifty, so the
    iterations are given in ``rounds`` and after each round only the unconverged
    segments continue, gathered into a batch padded to a power of two. Small
    batches run in one round.
    """
    n = z0.shape[0]
    host, placed = data, _placed(data)  # later (smaller) rounds gather from the host copy
    z, damping = np.array(z0), np.full((n,), DAMPING_START, z0.dtype)
    iters, conv = np.zeros(n, np.int64), np.zeros(n, bool)
    rounds = rounds if n > ONE_ROUND_MAX else (max_iter,)
    active = np.arange(n)
    for budget in rounds:
        budget = min(budget, max_iter - int(iters[active].max()) if active.size else 0)
        if active.size == 0 or budget <= 0:
            break
        size = n if active.size == n else min(int(2 ** np.ceil(np.log2(max(active.size, MIN_ROUND_BATCH)))), n)
        rows = np.concatenate([active, np.repeat(active[:1], size - active.size)])
        sub = placed if size == n and active.size == n else jax.tree.map(lambda a, rows=rows: a[rows], host)
        # The budget is traced: one compilation per batch size, whatever the rounds.
        res = jax.device_get(_solve(jnp.asarray(z[rows]), jnp.asarray(damping[rows]), sub, model, variant,
                                    jnp.int32(budget)))
        k = active.size
        z[active], damping[active] = np.asarray(res.z)[:k], np.asarray(res.damping)[:k]
        iters[active] += np.asarray(res.iterations)[:k]
        conv[active] = np.asarray(res.converged)[:k]
        active = active[~conv[active] & (np.asarray(res.iterations)[:k] == budget)
                        & (damping[active] <= DAMPING_GIVE_UP)]
    return z, iters, conv


def least_squares(z0, data, model: FitModel, variant: Variant, max_iter: int):
    """Levenberg-Marquardt in float32 (half the memory traffic, which bounds this on a
    CPU), then polished in float64 (one or two iterations for most): ``(z, iterations,
    converged)``."""
    data32 = jax.tree.map(lambda a: a.astype(np.float32), data)
    z, iterations, _ = solve_in_rounds(np.asarray(z0, np.float32), data32, model, variant, max_iter)
    z, polish, converged = solve_in_rounds(np.asarray(z, np.float64), data, model, variant,
                                           POLISH_ITERATIONS, rounds=POLISH_ROUNDS)
    return z, iterations + polish, converged
