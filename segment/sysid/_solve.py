"""The solver machinery: batched Levenberg-Marquardt over segments, on every CPU core.

Model-independent: it runs any :class:`~segment.sysid._interface.FitModel` (a static
argument of the compiled programs) on its data NamedTuple.

* Every segment is its own problem (its own while loop, damping and stopping rule),
  ``vmap``-ed and split over the host's devices with ``shard_map``: they never talk.
* Iterations run in float64, to SciPy's tolerances (1e-8).
* A batched while loop runs until its slowest problem is done, so the iterations
  come in rounds and only the unconverged segments continue into the next. A batch of
  more than :data:`ROUND_CHUNK` runs every round, the first too, in chunks of that
  size (the last padded): one solver program whatever the batch and the rounds, and a
  chunk's loop stops with its own slowest problem.
* A cold start compiles the solver and the covariance's two programs: the main thread
  compiles the solver while :class:`Precompiler` compiles the others on a second thread,
  so that a first fit uses both cores.

One float64 solver program, in chunks of one size, because compiling dominates a cold fit:
every further program (a float32 stage, a chunk size for the last rounds) costs a cold fit
more compile time than it saves a warm one (measured: ``docs/benchmarks.md``).
"""

from __future__ import annotations

import functools
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import fit_jit
from ._interface import FitModel, Variant
from ._lm import levenberg_marquardt

#: Iterations per round: after each round only the unconverged segments continue (chosen
#: from the iteration counts of ``tentacle bench fit``'s population, to waste few iterations
#: on converged segments; they add up to the fit's default limit of 100).
ROUND_ITERATIONS = (8, 4, 4, 8, 16, 60)
#: Batches up to this size run in one round (re-batching would cost more than it saves).
ONE_ROUND_MAX = 64
#: A batch of more than this many problems runs its rounds in chunks of this many (see
#: :func:`round_chunks`).
ROUND_CHUNK = 128
#: Chunks of a round dispatched ahead of the one being read back (each holds its gathered data).
IN_FLIGHT = 4
#: A batch is split over the devices only with at least this many problems per device.
MIN_PROBLEMS_PER_DEVICE = 16
#: Relative tolerance of the cost change and of the step (SciPy's ``least_squares`` default).
TOLERANCE = 1e-8
#: Levenberg-Marquardt's damping at the start, and where it gives up (no descent direction left).
#: (1e-2: the start that needs the fewest iterations on ``tentacle bench fit``'s step responses,
#: for the same optima; measured: ``docs/benchmarks.md``.)
DAMPING_START = 1e-2
DAMPING_GIVE_UP = 1e12


def _batch_devices(n: int) -> int:
    """How many host devices a batch of ``n`` problems is split over (small ones stay on one)."""
    count = len(jax.devices())
    return count if n >= MIN_PROBLEMS_PER_DEVICE * count else 1


def _placed(data):
    """``data`` with the leading axis already split over the devices :func:`on_devices`
    uses, so that the rounds of a fit do not copy the data to the devices every time."""
    n = jax.tree.leaves(data)[0].shape[0]
    n_dev = _batch_devices(n)
    if n_dev == 1 or n % n_dev:
        return jax.tree.map(jnp.asarray, data)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:n_dev]), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.tree.map(lambda a: jax.device_put(a, sharding), data)


def on_devices(fn, *args):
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


@fit_jit(static_argnames=("model", "variant"))
def _solve(z0, damping0, data, model: FitModel, variant: Variant, max_iter):
    def batch(z0, damping0, data):
        def one(z0, damping0, data):
            return levenberg_marquardt(None, z0, max_iter=max_iter, damping0=damping0, ftol=TOLERANCE,
                                       xtol=TOLERANCE, normal_equations=normal_equations_of(model, data, variant))
        return jax.vmap(one)(z0, damping0, data)

    return on_devices(batch, z0, damping0, data)


def round_chunks(active: np.ndarray, n: int) -> list:
    """``[(problems, batch size), ...]``: how a round of a batch of ``n`` runs its ``active``
    problems: in chunks of ``min(ROUND_CHUNK, n)``, the last padded (one program size
    whatever the rounds leave)."""
    chunk = min(ROUND_CHUNK, n)
    return [(active[i:i + chunk], chunk) for i in range(0, active.size, chunk)]


def _compile(z, data, model, variant):
    """Compile (never run anything: two threads launching multi-device programs can
    deadlock) the solver for arguments like these; JAX's cache then holds it for the
    round's call, whose ``z`` and damping are uncommitted arrays of these shapes."""
    z = jax.ShapeDtypeStruct(z.shape, z.dtype)
    damping = jax.ShapeDtypeStruct(z.shape[:1], z.dtype)
    _solve.lower(z, damping, data, model, variant, jax.ShapeDtypeStruct((), jnp.int32)).compile()


class Precompiler:
    """Compile, on a background thread, the programs a fit of this data will run besides
    its first round's (which the main thread compiles meanwhile): the stragglers' rounds
    (for ``64 < n <= 128``, gathered from the host copy), then any ``extra`` callables
    (the covariance).

    Compiling is ahead-of-time lowering on the same kinds of arguments the rounds pass,
    which fills JAX's own cache (``extra``: callables that compile likewise).
    A round that needs a program the thread has not reached yet takes it off the list
    and compiles it itself (:meth:`claim`); one being compiled is waited for. Programs
    compiled once in this process are never compiled again (the first call of each
    shape is the cold start; later fits find them all in the cache).
    """

    _done: set = set()

    def __init__(self, z0, data, model: FitModel, variant: Variant, extra=()):
        n = z0.shape[0]
        self._base = (model, variant, tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves(data)))
        self._jobs = []  # in the order the fit needs them
        if ONE_ROUND_MAX < n <= ROUND_CHUNK:  # its stragglers run at n, gathered from the host copy
            self._jobs.append((self.key(-n), functools.partial(_compile, np.asarray(z0), data, model, variant)))
        self._jobs += [(self.key("extra", i), job) for i, job in enumerate(extra)]
        self._jobs = [(k, job) for k, job in self._jobs if k not in Precompiler._done]
        self._lock = threading.Lock()
        self._running: dict = {}
        # Not a daemon: a compile still running when the interpreter exits must finish first.
        self._thread = threading.Thread(target=self._work, name="sysid-precompile", daemon=False)
        self._thread.start()

    def _work(self):
        with jax.enable_x64(True):
            while True:
                with self._lock:
                    if not self._jobs:
                        return
                    key, job = self._jobs.pop(0)
                    done = self._running[key] = threading.Event()
                try:
                    job()
                    Precompiler._done.add(key)
                except Exception:  # the round that needs it compiles it and reports any error
                    pass
                finally:
                    done.set()

    def claim(self, key) -> None:
        """Before a round runs the program ``key``: wait if the thread is compiling it, else
        take it off the thread's list (the round compiles it)."""
        with self._lock:
            self._jobs = [(k, job) for k, job in self._jobs if k != key]
            running = self._running.get(key)
        if running is not None:
            running.wait()
        Precompiler._done.add(key)

    def key(self, size, index: int = 0) -> tuple:
        """The program of a round at batch ``size`` (``-n``: ``n`` gathered), or ``"extra", i``."""
        return (*self._base, size, index)

    def drop(self) -> None:
        """Forget the programs not yet started (the one being compiled finishes)."""
        with self._lock:
            self._jobs = []


class Solution(NamedTuple):
    """What :func:`least_squares` returns per problem (NumPy, leading axis the batch).

    Attributes:
        z: the parameters at the optimum, ``(S, P)``.
        iterations: iterations taken, all rounds together, ``(S,)``.
        converged: whether a convergence criterion was met, ``(S,)``.
        jtj: ``J^T J`` at ``z``, ``(S, P, P)``: the covariance needs no second linearization.
    """

    z: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    jtj: np.ndarray


def solve_in_rounds(z0, data, model: FitModel, variant: Variant, max_iter: int, rounds=ROUND_ITERATIONS,
                    precompiler: Precompiler | None = None) -> Solution:
    """Levenberg-Marquardt over the batch, re-batching the stragglers (a :class:`Solution`).

    Most segments converge in about ten iterations and a few need fifty, so the
    iterations are given in ``rounds`` and after each round only the unconverged
    segments continue, gathered into chunks of fixed sizes (:func:`round_chunks`).
    Small batches run in one round.
    """
    n = z0.shape[0]
    # Chunks gather from a NumPy copy: gathering jax arrays would compile a program per size.
    host = jax.device_get(data)
    placed = _placed(data) if n <= ROUND_CHUNK else None  # a whole-batch round's data, on the devices
    z, damping = np.array(z0), np.full((n,), DAMPING_START, z0.dtype)
    iters, conv = np.zeros(n, np.int64), np.zeros(n, bool)
    jtj = np.zeros((n, z.shape[1], z.shape[1]), z.dtype)
    rounds = rounds if n > ONE_ROUND_MAX else (max_iter,)
    active = np.arange(n)

    def collect(part, res, budget):  # a chunk's results into the batch's; its problems to continue
        res = jax.device_get(res)
        k = part.size
        z[part], damping[part], jtj[part] = np.asarray(res.z)[:k], np.asarray(res.damping)[:k], np.asarray(res.jtj)[:k]
        iters[part] += np.asarray(res.iterations)[:k]
        conv[part] = np.asarray(res.converged)[:k]
        return part[~conv[part] & (np.asarray(res.iterations)[:k] == budget) & (damping[part] <= DAMPING_GIVE_UP)]

    for budget in rounds:
        budget = min(budget, max_iter - int(iters[active].max()) if active.size else 0)
        if active.size == 0 or budget <= 0:
            break
        left, launched = [], []
        whole = active.size == n and n <= ROUND_CHUNK
        for part, size in [(active, n)] if whole else round_chunks(active, n):
            rows = np.concatenate([part, np.repeat(part[:1], size - part.size)])
            # (a run of consecutive problems, as in the first round, is a view: no gather)
            take = slice(rows[0], rows[0] + size) if np.array_equal(rows, rows[0] + np.arange(size)) else rows
            sub = placed if part.size == n else jax.tree.map(lambda a, take=take: a[take], host)
            if precompiler is not None:
                # (all n problems run on the placed data; fewer, gathered to n, on host data)
                precompiler.claim(precompiler.key(-n if size == n and part.size < n else size))
            # The budget is traced: one compilation per batch size, whatever the rounds. Chunks
            # are dispatched up to IN_FLIGHT ahead of the one read back, so that a device whose
            # half of a chunk is done goes on to the next chunk's half.
            launched.append((part, _solve(jnp.asarray(z[rows]), jnp.asarray(damping[rows]), sub, model, variant,
                                          jnp.int32(budget))))
            if len(launched) > IN_FLIGHT:
                left.append(collect(*launched.pop(0), budget))
        left.extend(collect(*item, budget) for item in launched)
        active = np.concatenate(left)
    return Solution(z, iters, conv, jtj)


def least_squares(z0, data, model: FitModel, variant: Variant, max_iter: int, extra=()) -> Solution:
    """Levenberg-Marquardt over the batch in float64 (a :class:`Solution`). ``extra``:
    callables compiling what the caller runs next (on the :class:`Precompiler`'s thread)."""
    data = jax.device_get(data)
    z0 = np.asarray(z0, np.float64)
    pre = Precompiler(z0, data, model, variant, extra)
    try:
        solution = solve_in_rounds(z0, data, model, variant, max_iter, precompiler=pre)
        for i in range(len(extra)):
            pre.claim(pre.key("extra", i))
    finally:  # what it has not reached is not needed (or, on an error or Ctrl-C, not wanted)
        pre.drop()
    return solution
