"""``tentacle bench sim``: closed-loop throughput, JAX against plain NumPy, side by side.

Both run the same loop (full plant with noise, dead time, asymmetry, bias, moment
limit, drift, averaged PWM; inverse dynamics + MRAC; a knob reference) on the same
population, both in float32. JAX runs the whole ``duration_s``; NumPy, which steps tick by tick in
Python, runs ``numpy_duration_s`` (throughput is per actuator-step, so the shorter
horizon does not favour either side; the JSON says which horizon each used). The
two alternate, round by round, so both see the same machine.
"""

from __future__ import annotations

import json
import os
import resource
import time

import jax
import numpy as np

import segment
import sims
from segment.internal import ParameterError, as_float_array, check_positive_int, check_seed
from sims.internal import noise_seeds, numpy_baseline

from .._compile import CompileCounter
from .._rollout import check_memory, check_ticks


def _setup(n: int, duration_s: float, seed: int):
    plants = sims.sample_population(n, seed=seed)
    ctrl = segment.controller_params(gamma_paper=0.005, bm=segment.BM_STEP_PAPER)  # shared settings, heterogeneous plants
    ref = sims.knob(seed, duration_s, segment.deg_to_rad(30.0), n=n)
    return plants, ctrl, ref


def device_report() -> dict:
    """The backend, the first device's kind, and its memory where the backend tells
    (``bytes_in_use``, ``peak_bytes_in_use``, ``bytes_limit`` on a GPU; ``None`` on CPU)."""
    device = jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # some backends raise instead of returning None
        stats = None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")
    memory = {k: int(stats[k]) for k in keys if k in stats} if stats else None
    return {"backend": jax.default_backend(), "device_kind": device.device_kind, "device_memory": memory}


def bench_sim(sizes=(1, 64, 1024, 8192), duration_s: float = 30.0, numpy_duration_s: float = 3.0,
              repeats: int = 3, seed: int = 0, progress=None, processes: tuple | None = None) -> dict:
    """Measure JAX and NumPy actuator-steps per second for each population size.

    After one untimed JAX call (its ``compile_s`` is the tracing + lowering + XLA
    compile time, from JAX's own compile events), ``repeats`` rounds each time one
    NumPy run and then one JAX run, back to back. The machine is shared and its
    speed drifts over seconds, so interleaving puts both sides of every round under
    the same conditions; the rates are medians over the rounds, ``ratio`` is the
    ratio of those medians, and ``round_ratios`` lists each round's own ratio.
    ``peak_rss_mb`` is the process's peak resident set after the row.

    ``processes`` (e.g. ``(1, 2)``): measure the JAX side as jobs of that many worker
    processes instead (:mod:`tentacle.bench._worker`, each pinned to its own core, one
    ``jax.distributed`` job per count), every count in every round, in alternating order;
    one row per size and count, each with ``processes`` and, when 1 is among the counts,
    ``speedup_vs_one_process`` (ratio of medians) and ``round_speedups``.
    """
    repeats = check_positive_int("repeats", repeats)
    seed = check_seed(seed)
    sizes = tuple(check_positive_int("--sizes entries", n) for n in sizes)
    if not sizes:  # a benchmark of nothing would report nothing, and exit 0
        raise ValueError("--sizes names no population size to measure")
    for name, value in (("duration_s", duration_s), ("numpy_duration_s", numpy_duration_s)):
        value = float(as_float_array(name, value))  # finite: inf would overflow the tick count
        if not value >= 0.01:
            raise ParameterError(name, f"{name} must be at least 0.01 s (10 ticks), got {value!r}")
        check_ticks(name, value, segment.DT_PAPER_S)  # within the tick counter
    _check_memory(max(sizes), duration_s)
    if processes is not None:
        counts = tuple(check_positive_int("--processes entries", p) for p in processes)
        if len(set(counts)) != len(counts):
            raise ValueError(f"--processes lists a count twice: {','.join(map(str, counts))}")
        return _bench_processes(sizes, duration_s, numpy_duration_s, repeats, seed, progress, counts)
    controller = segment.inverse_dynamics_mrac()
    rows = []
    for n in sizes:
        setup = plants, ctrl, ref = _setup(n, duration_s, seed)
        with CompileCounter() as counter:
            sims.rollout(controller, ctrl, plants, ref, duration_s, seed=seed)
        np_rates, jax_rates, jax_times = [], [], []
        for _ in range(repeats):
            np_rates.append(_numpy_rate(n, numpy_duration_s, seed, setup))
            t0 = time.perf_counter()
            trace = sims.rollout(controller, ctrl, plants, ref, duration_s, seed=seed)
            jax_times.append(time.perf_counter() - t0)
            jax_rates.append(n * trace.n_ticks / jax_times[-1])
        jax_rate, np_rate = float(np.median(jax_rates)), float(np.median(np_rates))
        rows.append(dict(
            n_actuators=int(n),
            actuator_steps_per_s=jax_rate,
            numpy_actuator_steps_per_s=np_rate,
            ratio=jax_rate / np_rate,
            round_ratios=[j / q for j, q in zip(jax_rates, np_rates)],
            compile_s=counter.seconds,
            peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            jax_median_s=float(np.median(jax_times)),
            jax_simulated_s=float(duration_s),
            numpy_simulated_s=float(numpy_duration_s),
            numpy_dtype="float32",
            finite=bool(np.isfinite(trace.x).all()),
            processes=1,
            **device_report(),
        ))
        if progress is not None:
            progress(rows[-1])
    return _report(repeats, rows)


#: Bytes per recorded sample of one actuator: six float32 signals, on the device and on the host.
RECORD_BYTES = 2 * 4 * len(sims.TRACE_FIELDS)
#: Bytes per actuator besides its records: its parameters (float64 draws and float32 copies,
#: host and device), and the dead-time line with the rest of its state, on the device (twice:
#: the carry is donated) and in the NumPy loop.
ACTUATOR_BYTES = len(sims.PlantParams._fields) * (8 + 4 + 4) + 3 * 4 * (sims.DELAY_LINE_LEN + 32)


def _check_memory(n: int, duration_s: float) -> None:
    """``ValueError`` before the population is drawn when the largest size would not fit in memory."""
    n_ticks = sims.tick_count(duration_s, segment.DT_PAPER_S)
    records = -(-n_ticks // int(round(1.0 / (segment.RECORD_HZ_PAPER * segment.DT_PAPER_S))))
    check_memory({"records": float(RECORD_BYTES) * records * n, "population and state": float(ACTUATOR_BYTES) * n},
                 f"bench sim of {n} actuators over {duration_s:g} s", "give smaller --sizes or a shorter --duration")


def _report(repeats: int, rows: list) -> dict:
    return {"benchmark": "sim", "devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "repeats": int(repeats), "results": rows}


def _numpy_rate(n: int, numpy_duration_s: float, seed: int, setup) -> float:
    plants, ctrl, ref = setup
    np_ticks = int(round(numpy_duration_s / float(ctrl.dt_s)))
    seeds = np.asarray(noise_seeds(np.uint32(seed), n))
    t0 = time.perf_counter()
    numpy_baseline.simulate(ctrl, plants, ref, np_ticks, seeds, dtype=np.float32)  # like against like
    return n * np_ticks / (time.perf_counter() - t0)


class _Group:
    """One job of ``count`` bench workers, all simulating the same population."""

    def __init__(self, count: int, job: dict):
        import subprocess
        import sys

        from .._processes import start_workers

        self.count = count
        self.procs = start_workers([sys.executable, "-m", "tentacle.bench._worker"], count,
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        try:
            self.ready = self._ask(json.dumps(job), "the population")[0]
        except BaseException:
            self.close(failed=True)
            raise

    def _ask(self, line: str, what: str) -> list:
        from .._processes import WorkerError

        def failed():
            # the first to have exited is the cause (its peers fail after it, by heartbeat)
            gone = [(i, p.poll()) for i, p in enumerate(self.procs) if p.poll() is not None]
            i, code = gone[0] if gone else (0, None)
            return WorkerError(f"bench worker {i} of {self.count} exited (status {code}) before answering {what}; "
                               f"see its messages above")

        try:
            for proc in self.procs:
                proc.stdin.write((line + "\n").encode())
                proc.stdin.flush()
        except BrokenPipeError:
            raise failed() from None
        answers = []
        for proc in self.procs:
            text = proc.stdout.readline()
            if not text:
                time.sleep(0.5)  # let every worker that is going down be seen going
                raise failed()
            answers.append(json.loads(text))
        return answers

    def run(self) -> dict:
        answers = self._ask("run", "a timed run")
        first = answers[0]
        first["peak_rss_mb"] = max(a["peak_rss_mb"] for a in answers)
        first["finite"] = all(a["finite"] for a in answers)
        return first

    def close(self, failed: bool = False) -> None:
        """End of input ends each worker's loop; after an error or Ctrl-C, SIGTERM them."""

        from .._processes import stop_processes

        for proc in self.procs:
            try:
                proc.stdin.close()
            except OSError:
                pass
        if failed:
            stop_processes(self.procs, grace_s=5.0)
        else:
            stop_processes(self.procs, grace_s=30.0, first_signal=0)  # signal 0: only wait for them


def _bench_processes(sizes, duration_s, numpy_duration_s, repeats, seed, progress, counts) -> dict:
    rows = []
    for n in sizes:
        setup = _setup(n, duration_s, seed)
        groups, ok = [], False
        try:
            for count in counts:
                groups.append(_Group(count, {"n": n, "duration_s": duration_s, "seed": seed}))
            np_rates, rates = [], {count: [] for count in counts}
            answers = {count: [] for count in counts}
            for r in range(repeats):
                np_rates.append(_numpy_rate(n, numpy_duration_s, seed, setup))
                for group in (groups if r % 2 == 0 else groups[::-1]):  # alternate who goes first
                    answer = group.run()
                    answers[group.count].append(answer)
                    rates[group.count].append(n * answer["n_ticks"] / answer["seconds"])
            ok = True
        finally:
            for group in groups:
                group.close(failed=not ok)
        np_rate = float(np.median(np_rates))
        for group in groups:
            count, mine = group.count, rates[group.count]
            rate = float(np.median(mine))
            last = answers[count][-1]
            row = dict(n_actuators=int(n), processes=count, actuator_steps_per_s=rate,
                       numpy_actuator_steps_per_s=np_rate, ratio=rate / np_rate,
                       round_ratios=[j / q for j, q in zip(mine, np_rates)],
                       compile_s=group.ready["compile_s"], peak_rss_mb=max(a["peak_rss_mb"] for a in answers[count]),
                       jax_median_s=float(np.median([a["seconds"] for a in answers[count]])),
                       jax_simulated_s=float(duration_s), numpy_simulated_s=float(numpy_duration_s),
                       numpy_dtype="float32", finite=all(a["finite"] for a in answers[count]),
                       devices=group.ready["devices"], backend=last["backend"], device_kind=last["device_kind"],
                       device_memory=last["device_memory"])
            if 1 in rates:
                row["speedup_vs_one_process"] = rate / float(np.median(rates[1]))
                row["round_speedups"] = [a / b for a, b in zip(mine, rates[1])]
            rows.append(row)
            if progress is not None:
                progress(row)
    return _report(repeats, rows)
