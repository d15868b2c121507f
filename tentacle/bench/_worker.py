"""One worker of ``tentacle bench sim --processes``: ``python -m tentacle.bench._worker``.

Started by :func:`tentacle.bench._sim.bench_sim` as one process of a job of P (the
``TENTACLE_*`` job variables name it; P = 1 is a plain process on every core). Line
protocol, one JSON object per line: it reads ``{"n", "duration_s", "seed"}`` on stdin,
builds the bench population, runs one untimed rollout (the compile), and answers
``{"ready", "compile_s"}``; then each ``run`` line starts a timed rollout, begun by all
processes together (a barrier) and ended when the gathered metrics arrive, answered with
``{"seconds", "finite", "peak_rss_mb", ...}``; ``exit`` (or end of input) ends it.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time


def main() -> int:
    from .._processes import pin_to_core, result_stream

    pin_to_core()
    answers = result_stream()  # gloo's chatter on fd 1 must not reach the protocol
    import sims

    sims.configure_host_devices()
    group = sims.process_group()
    if group is not None:
        sims.initialize_processes(group)
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    import segment

    from .._compile import CompileCounter
    from ._sim import _setup, device_report

    job = json.loads(sys.stdin.readline())
    n, duration_s, seed = int(job["n"]), float(job["duration_s"]), int(job["seed"])
    plants, ctrl, ref = _setup(n, duration_s, seed)
    controller = segment.inverse_dynamics_mrac()

    def run():
        # Each process keeps its own records (gather=False): the job's cost is the simulation,
        # as in one process, plus gathering the metrics.
        return sims.rollout(controller, ctrl, plants, ref, duration_s, seed=seed, gather=False)

    with CompileCounter() as counter:
        run()
    answers.write(json.dumps({"ready": True, "compile_s": counter.seconds, "devices": jax.device_count(),
                              "process_count": jax.process_count(),
                              "cores": sorted(os.sched_getaffinity(0))}) + "\n")
    for line in sys.stdin:
        if line.strip() != "run":
            break
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices("bench-sim-start")
        t0 = time.perf_counter()
        trace = run()
        seconds = time.perf_counter() - t0
        answers.write(json.dumps({
            "seconds": seconds, "n_ticks": trace.n_ticks,
            "finite": bool(np.isfinite(trace.x).all() and np.isfinite(trace.rms_model_error).all()),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            **device_report()}) + "\n")
    return 0


if __name__ == "__main__":
    from .._processes import finish_worker

    try:
        code = main()
    except BaseException:  # a failed worker of a job must not wait in JAX's shutdown for its peers
        import traceback

        traceback.print_exc()
        code = 1
    sys.exit(finish_worker(code))
