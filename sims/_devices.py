"""Use every CPU core: one XLA host device per core, set before JAX starts its backend."""

from __future__ import annotations

import os
import re

_FLAG = "--xla_force_host_platform_device_count"
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"


def configure_host_devices(count: int | None = None) -> int:
    """Ask XLA for ``count`` CPU devices (default: one per core) via ``XLA_FLAGS``.

    :func:`sims.rollout` splits a large batch over these devices, one independent
    shard per core; on one device XLA runs the loop on a single core. It only takes
    effect if called before JAX initializes its backend (the ``tentacle`` CLI does
    it first thing); an explicit device count already in ``XLA_FLAGS`` wins.
    Returns the count requested.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    existing = re.search(_FLAG + r"=(\d+)", flags)
    if existing:
        return int(existing.group(1))
    count = count or os.cpu_count() or 1
    extra = f"{_FLAG}={int(count)}"
    if count > 1 and _EIGEN_FLAG not in flags:
        # One shard per core already fills the cores; Eigen's own pool would only contend.
        extra += f" {_EIGEN_FLAG}=false"
    os.environ["XLA_FLAGS"] = f"{flags} {extra}".strip()
    return count
