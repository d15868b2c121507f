"""How a rollout's batch of actuators is split over devices: one shard per CPU device (core),
or over every device of every process of a ``jax.distributed`` job (:mod:`sims._distributed`).

The actuator axis is always the last axis of every leaf; it is padded to a multiple of the
shard count (a small batch first to a power of two: :func:`padded_size`) by repeating the
last actuator (the copies are dropped afterwards).
"""

from __future__ import annotations

import concurrent.futures

import jax
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from segment.internal import check_positive_int, round_up_size

from . import _distributed

#: Below this many actuators per CPU device the batch is not split (the split costs more).
MIN_ACTUATORS_PER_SHARD = 256
#: Batches of up to this many actuators run padded to a power of two (see :func:`padded_size`).
SMALL_BATCH = 64


def batch_spec(ndim: int):
    """Shard the actuator axis (always the last); 0-d leaves (tick, dt) are replicated."""
    return P() if ndim == 0 else P(*([None] * (ndim - 1)), "batch")


def batch_specs(treedef, ndims: tuple):
    """:func:`batch_spec` for every leaf of a tree (its structure and the leaves' ranks)."""
    return jax.tree.unflatten(treedef, [batch_spec(nd) for nd in ndims])


def batch_mesh(n_shards: int) -> Mesh:
    """The one-axis (``"batch"``) mesh of ``n_shards`` devices, across processes in a job."""
    return Mesh(np.array(_distributed.batch_devices(n_shards, jax.process_count() > 1)), ("batch",))


def shard_count(n: int, shards: int | None) -> int:
    """How many shards a batch of ``n`` actuators runs in: every device of a multi-process job;
    else ``shards`` (checked against the local devices), or as many devices as keep at least
    :data:`MIN_ACTUATORS_PER_SHARD` actuators each."""
    if jax.process_count() > 1:  # the job's mesh is every device of every process
        devices = len(jax.devices())
        if shards is not None and shards != devices:
            raise ValueError(f"shards must be {devices} (every device of the {jax.process_count()} processes) "
                             f"in a multi-process run, got {shards!r}")
        return devices
    devices = len(jax.local_devices())
    if shards is not None:
        shards = check_positive_int("shards", shards)
        if shards > devices:
            raise ValueError(f"shards must be an integer in 1..{devices} (the CPU devices JAX sees), got {shards!r}")
        return min(shards, n)
    return max(1, min(devices, n // MIN_ACTUATORS_PER_SHARD))


_part_workers = concurrent.futures.ThreadPoolExecutor(thread_name_prefix="batch-part")


def batch_part(tree, k: int, parts: int, min_ndim: int = 1):
    """Part ``k`` of ``parts`` equal parts of a batch: the last axis of every leaf of at least
    ``min_ndim`` dimensions sliced (with 1, every leaf but the scalars, as :func:`batch_spec`
    shards it); the others shared."""
    def take(leaf):
        if np.ndim(leaf) < min_ndim:
            return leaf
        size = np.shape(leaf)[-1] // parts
        return leaf[..., k * size:(k + 1) * size]

    return jax.tree.map(take, tree)


def threaded_parts() -> bool:
    """Whether a batch's parts run in threads (:func:`run_parts`): in one process on CPU. On an
    accelerator the threads would queue on its device, and a job of several processes runs one
    program partitioned over every process's devices."""
    return jax.process_count() == 1 and jax.default_backend() == "cpu"


def run_parts(fn, args_per_part):
    """``[fn(*args) for args in args_per_part]``, each part in its own thread (the first in
    this one), so that one single-device program runs every part at once on the cores.

    The alternative, ``shard_map`` over one CPU device per core, compiles an SPMD program:
    measured on the coupled closed loop's gradient, XLA's SPMD pipeline took 57 s of its 142 s
    compile; one single-device program was traced and compiled in 88 s against 167 s, served
    both parts, and ran each step 30 % faster (docs/benchmarks.md, 2026-12-25, eighth session).
    Where it applies: :func:`threaded_parts`."""
    running = [_part_workers.submit(fn, *args) for args in args_per_part[1:]]
    return [fn(*args_per_part[0])] + [r.result() for r in running]


def padded_size(n: int, n_shards: int) -> int:
    """The batch a rollout of ``n`` actuators in ``n_shards`` shards runs: ``n`` rounded up to a
    multiple of ``n_shards``, and a small batch (up to :data:`SMALL_BATCH`) first to a power of
    two. Small populations then share compiled programs (3 and 4 actuators run one program, 5
    to 8 another): at that size a tick costs the same whatever the batch, and a new program
    costs a compile. The padding repeats the last actuator and is dropped afterwards."""
    size = n if n > SMALL_BATCH else round_up_size(n, SMALL_BATCH)
    return -(-size // n_shards) * n_shards


def local_rows(n: int, shards: int | None = None) -> range:
    """The population indices this process simulates and records in a rollout of ``n``
    actuators: all of them in a single-process run, its own contiguous shard in a job of
    several processes (:mod:`sims._distributed`)."""
    if jax.process_count() == 1:
        return range(n)
    n_shards = shard_count(n, shards)
    per_shard = padded_size(n, n_shards) // n_shards
    devices = _distributed.batch_devices(n_shards, True)
    mine = [k for k, d in enumerate(devices) if d.process_index == jax.process_index()]
    return range(min(n, mine[0] * per_shard), min(n, (mine[-1] + 1) * per_shard))


def pad_batch(tree, n: int, n_padded: int):
    """Repeat the last actuator (the last axis of every leaf but the scalars) up to ``n_padded``
    (:func:`padded_size`), on the host: NumPy arrays."""
    def pad(leaf):
        leaf = np.asarray(leaf)
        if leaf.ndim == 0 or n_padded == n:
            return leaf
        widths = [(0, 0)] * (leaf.ndim - 1) + [(0, n_padded - n)]
        return np.pad(leaf, widths, mode="edge")

    return jax.tree.map(pad, tree)
