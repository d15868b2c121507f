#!/usr/bin/env bash
# The test suite beside CPU hogs (issue 34: a suite that passes on a loaded machine).
#
#   bash scripts/suite-under-load.sh [RUNS] [HOGS] [-- PYTEST ARGS]
#
# Starts HOGS busy processes (`yes > /dev/null`, default 2), runs `python -m pytest` RUNS times
# (default 3) beside them, and stops the hogs by their own PIDs on every exit path. Prints one line
# per run (exit status, wall time, the summary line) and exits non-zero if any run failed.
set -uo pipefail
runs=${1:-3}
hogs=${2:-2}
shift $(( $# >= 2 ? 2 : $# ))
[ "${1:-}" = "--" ] && shift
python=${PYTHON:-.venv/bin/python}
pids=()
stop_hogs() {
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null; done
  pids=()
}
trap stop_hogs EXIT
trap 'stop_hogs; exit 130' INT TERM
for _ in $(seq "$hogs"); do
  yes > /dev/null &
  pids+=($!)
done
echo "suite-under-load: $hogs hogs (PIDs ${pids[*]}), $runs runs, on $(nproc) CPUs"
failed=0
for run in $(seq "$runs"); do
  log=$(mktemp)
  start=$(date +%s)
  "$python" -m pytest -q -p no:cacheprovider "$@" >"$log" 2>&1
  status=$?
  summary=$(grep -E "passed|failed|error" "$log" | tail -1)
  echo "run $run: exit $status in $(( $(date +%s) - start )) s: $summary"
  if [ "$status" != 0 ]; then
    failed=$((failed + 1))
    grep -E "^(FAILED|ERROR)" "$log" | head -20
    kept=${TMPDIR:-/tmp}/suite-under-load-run$run.log
    mv "$log" "$kept"
    echo "  (the whole output: $kept)"
  else
    rm -f "$log"
  fi
done
echo "suite-under-load: $failed of $runs runs failed"
[ "$failed" = 0 ]
