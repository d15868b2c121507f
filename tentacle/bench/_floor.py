"""The machine's own timing floor for a 1 kHz loop: :class:`segment.embedded.Scheduler` with empty ticks.

``tentacle bench link`` runs this in a child process pinned to the node's CPU, for as long
as the node runs, beside each node run. It is the node's scheduler (same busy wait, same
garbage collector settings) with no zenoh and no laws, so a tick it misses is one the machine
took away (a hypervisor that did not run the vCPU), not one the node spent.

``python -m tentacle.bench._floor DURATION_S SPIN_US [CPU]`` prints one JSON object:
``{"ticks", "missed_ticks", "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms"}``.
"""

from __future__ import annotations

import json
import os
import sys

import segment
import segment.embedded

#: The loop period [s] (the node's, 1 kHz).
PERIOD_S = 1e-3


def floor(duration_s: float, spin_s: float, cpu: int | None = None) -> dict:
    """Run empty ticks for ``duration_s`` and return the scheduler's own lateness figures."""
    segment.embedded.lower_timer_slack()
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    with segment.embedded.collector_off():  # as the node's loop runs
        sched = segment.embedded.Scheduler(PERIOD_S, spin_s=spin_s)
        for _ in range(int(round(duration_s / PERIOD_S))):
            sched.wait()
    p50, p99, top = sched.lateness_ns.summary_us((50, 99, 100))  # as the node's stats: one sort
    return {"ticks": sched.n, "missed_ticks": sched.missed, "lateness_p50_ms": p50 / 1e3,
            "lateness_p99_ms": p99 / 1e3, "lateness_max_ms": top / 1e3}


if __name__ == "__main__":
    args = sys.argv[1:]
    print(json.dumps(floor(float(args[0]), float(args[1]) * 1e-6, int(args[2]) if len(args) > 2 else None)))
