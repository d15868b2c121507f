import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("RERUN_ANALYTICS", "0")
