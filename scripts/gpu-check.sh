#!/usr/bin/env bash
# On a machine with an NVIDIA GPU: install the CUDA extra into a fresh virtual environment,
# show that JAX sees the GPU, run the simulation benchmark at sizes that fill it, and run the
# tests that exercise the rollout and the fit on that backend. Meant to finish in < 5 minutes.
#
#   bash scripts/gpu-check.sh [OUT_DIR]      (figures land in OUT_DIR, default gpu-check-out)
#
# Nothing here changes code paths: the same rollout runs on whatever backend JAX picks.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-gpu-check-out}
mkdir -p "$out"
if ! command -v nvidia-smi >/dev/null; then
  echo "gpu-check: no nvidia-smi here; this script is for a machine with an NVIDIA GPU" >&2
  exit 1
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/nvidia-smi.csv"
venv=${GPU_CHECK_VENV:-.venv-gpu}
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q -e '.[cuda,test]'
py="$venv/bin/python"
# The tests force CPU (tests/conftest.py sets JAX_PLATFORMS=cpu unless it is set): ask for the GPU.
export JAX_PLATFORMS=cuda
"$py" -c "import jax; d = jax.devices(); print('jax', jax.__version__, d); assert d[0].platform == 'gpu', d"
# Throughput at sizes that fill the device (the NumPy side stays short: it is the CPU reference).
timeout 240 "$py" -m tentacle bench sim --sizes 8192,65536,1048576 --duration 5 --numpy-duration 0.05 \
  --repeats 3 --json | tee "$out/bench-sim.json"
"$py" - "$out/bench-sim.json" <<'PY'
import json, sys
rows = json.load(open(sys.argv[1]))["results"]
for r in rows:
    mem = r.get("device_memory") or {}
    print(f"N={r['n_actuators']:>8}: {r['actuator_steps_per_s'] / 1e9:6.2f} G actuator-steps/s on {r['device_kind']}"
          f" (peak {mem.get('peak_bytes_in_use', 0) / 2**30:.2f} GiB of {mem.get('bytes_limit', 0) / 2**30:.1f})")
big = [r for r in rows if r["n_actuators"] == 1 << 20]
if big and big[0]["actuator_steps_per_s"] < 20e9:
    print("gpu-check: below the 20 G actuator-steps/s target at N = 2^20", file=sys.stderr)
PY
# The rollout, the tentacle and the fit on this backend (the CPU-only process tests are skipped).
timeout 240 "$py" -m pytest -p no:cacheprovider -n 0 -q -m "not slow" tests/test_sims.py tests/test_rollout.py tests/test_closed_loop.py tests/test_sysid.py \
  tests/test_dynamics.py -k "not sharded and not host_devices" 2>&1 | tee "$out/tests.txt"
echo "gpu-check: done; figures in $out/"
