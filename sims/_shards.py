"""How a rollout's batch of actuators is split over devices: one shard per CPU device (core),
or over every device of every process of a ``jax.distributed`` job (:mod:`sims._distributed`).

The actuator axis is always the last axis of every leaf; it is padded to a multiple of the
shard count (a small batch first to a power of two: :func:`padded_size`) by repeating the
last actuator (the copies are dropped afterwards).
"""

from __future__ import annotations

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
