import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("RERUN_ANALYTICS", "0")
# Two host devices, as the CLI configures on a 2-core machine, so the tests exercise the
# sharded rollout path (batches of >= 512 actuators) as well as the single-device one.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
# Compiled programs cached for the CLI subprocesses of this test session only (not in ~/.cache).
os.environ.setdefault("TENTACLE_JAX_CACHE", tempfile.mkdtemp(prefix="tentacle-jax-cache-"))
