"""``tentacle bench grad``: the memory and time of a gradient through the coupled closed loop.

The problem: B tentacles of the shipped description (its S segments, or ``segments`` as
``tentacle sim --segments`` resizes it), fabrication variance per tentacle as ``tentacle sim``
draws it, on a knob of per-segment angles planned into the coordinator's setpoints (100 Hz).
The loss is the mean over samples and tentacles of ``|p_tip - p_goal|^2`` [m^2], with ``p_goal``
the tip the planned angles give, recorded every ``record_every`` ticks; its gradient is taken
with respect to gamma, b_m and a1 (per segment and tentacle, ``(S, B)``) and the tip payload
(per tentacle, ``(B,)``), the geometry built inside the loss (``J = k / a1``, the payload
traced) by :func:`tentacle.geometry`, through
:func:`tentacle.tentacle_closed_loop` (batch-last, one program for all B).

Each variant (checkpointed blocks of ``checkpoint_ticks``; ``None``: one plain scan) is
measured in a fresh Python process, so that its peak resident memory (``ru_maxrss``: Python,
JAX, XLA's compiler and the buffers) is its own. XLA's own account of the gradient program's
buffers (arguments, outputs, temporaries: ``compiled.memory_analysis()``) comes with it. A
variant whose buffers would take more than ``max_memory_fraction`` of the memory available is
compiled (for its figures) but not run.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from segment.internal import ParameterError, check_positive, check_positive_int
from sims.internal import CHECKPOINT_TICKS

from .._chain import geometry
from .._closed_loop import tentacle_closed_loop
from .._description import batch_plants, read_tentacle, resize
from .._plan import COORDINATOR_HZ, knob_angles, plan_angles, plan_setpoints, resample, tip_path
from .._rollout import segment_columns

SETPOINT_EVERY = 10  # ticks per coordinator update (100 Hz at 1 kHz)


class GradProblem(NamedTuple):
    """A loss of the parameters ``params`` (a dict of arrays) and the values to take it at."""

    loss: object
    params: dict
    n_ticks: int
    n_segments: int


def grad_problem(batch: int = 64, duration_s: float = 20.0, segments: int | None = None, *,
                 checkpoint_ticks: int | None = CHECKPOINT_TICKS, record_every: int = 10, coupling: str = "full",
                 seed: int = 0) -> GradProblem:
    """The tip-tracking loss of the module docstring, in the precision JAX runs in (float64
    under ``jax.enable_x64``)."""
    description = read_tentacle() if segments is None else resize(read_tentacle(), segments, seed)
    dt = float(np.asarray(description.controllers.dt_s).reshape(-1)[0])
    n_ticks = int(round(duration_s / dt))
    t = np.arange(int(round((duration_s + 0.05) * COORDINATOR_HZ))) / COORDINATOR_HZ  # the coordinator's updates
    x_d = plan_angles(t, knob_angles(seed, t, description.ranges_rad)).x_d
    setpoints, _ = plan_setpoints(description.controllers.model, x_d, SETPOINT_EVERY, dt)
    t_rec = np.arange(-(-n_ticks // record_every)) * record_every * dt
    goal = tip_path(description.lengths_m, description.twists_rad, resample(t, x_d, t_rec))  # (R, 3)
    dtype = jnp.result_type(float)
    as_jax = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, dtype), tree)
    plants = as_jax(batch_plants(description, batch, seed))  # (S, B)
    ctrl = as_jax(segment_columns(description.controllers))  # (S, 1)
    shape = plants.a1.shape
    column = lambda a: jnp.asarray(a, dtype)[:, None]
    lengths, twists, stiffness = (column(a) for a in (description.lengths_m, description.twists_rad,
                                                      description.stiffness_nm_per_rad))
    masses = jnp.broadcast_to(column(description.masses_kg), shape)  # a payload per tentacle: masses (S, B)
    gravity = jnp.asarray(description.gravity_m_s2, dtype)
    goal = jnp.asarray(goal, dtype)[:, :, None]  # (R, 3, 1): every tentacle aims at it

    def loss(p):
        geo = geometry(lengths, twists, masses, p["payload_kg"], stiffness, p["a1"], gravity)
        c = ctrl._replace(gamma=p["gamma"], model=ctrl.model._replace(bm=p["bm"]))
        out = tentacle_closed_loop(c, plants._replace(a1=p["a1"]), geo, setpoints, SETPOINT_EVERY, n_ticks,
                                   coupling=coupling, record_every=record_every, seed=seed,
                                   checkpoint_ticks=checkpoint_ticks)
        return jnp.mean(jnp.sum((out.tip - goal) ** 2, axis=1))

    params = dict(gamma=jnp.broadcast_to(ctrl.gamma, shape), bm=jnp.broadcast_to(ctrl.model.bm, shape), a1=plants.a1,
                  payload_kg=jnp.full(shape[1:], description.tip_payload_kg, dtype))
    return GradProblem(loss, params, n_ticks, shape[0])


def _memory(compiled) -> dict:
    stats = compiled.memory_analysis()
    if stats is None:
        return {}
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes")
    out = {f: int(getattr(stats, f)) for f in fields}
    out["buffers_bytes"] = (out["argument_size_in_bytes"] + out["output_size_in_bytes"] + out["temp_size_in_bytes"]
                            - out["alias_size_in_bytes"])
    return out


def _timed(fn, *args, repeats: int):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def _available_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def measure(batch: int, duration_s: float, segments: int | None, checkpoint_ticks: int | None, record_every: int,
            coupling: str, x64: bool, seed: int, repeats: int, max_memory_fraction: float) -> dict:
    """One variant in this process: compile and time the loss and its gradient, XLA's buffers,
    and this process's peak resident memory [bytes]."""
    with jax.enable_x64(x64):
        problem = grad_problem(batch, duration_s, segments, checkpoint_ticks=checkpoint_ticks,
                               record_every=record_every, coupling=coupling, seed=seed)
        t0 = time.perf_counter()
        forward = jax.jit(problem.loss).lower(problem.params).compile()
        forward_compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        gradient = jax.jit(jax.value_and_grad(problem.loss)).lower(problem.params).compile()
        gradient_compile_s = time.perf_counter() - t0
        memory = _memory(gradient)
        compiled_rss = _peak_rss_bytes()  # XLA's compiler needs memory of its own: the peak so far
        row = dict(checkpoint_ticks=checkpoint_ticks, n_tentacles=int(batch), n_segments=problem.n_segments,
                   n_ticks=problem.n_ticks, record_every=int(record_every), coupling=coupling,
                   dtype="float64" if x64 else "float32", forward_compile_s=forward_compile_s,
                   gradient_compile_s=gradient_compile_s, gradient_xla_memory=memory,
                   forward_xla_memory=_memory(forward), peak_rss_compiling_bytes=compiled_rss)
        have = _available_bytes()
        row["ran"] = not (have is not None and memory and memory["buffers_bytes"] > max_memory_fraction * have)
        if row["ran"]:
            row["forward_s"], value = _timed(forward, problem.params, repeats=repeats)
            row["gradient_s"], (value_again, grads) = _timed(gradient, problem.params, repeats=repeats)
            row["loss_m2"] = float(value)
            row["finite"] = bool(np.isfinite(float(value_again)) and all(
                bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads)))
            row["grad_norms"] = {k: float(jnp.linalg.norm(g)) for k, g in grads.items()}
    row["peak_rss_bytes"] = _peak_rss_bytes()
    return row


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def bench_grad(batch: int = 64, duration_s: float = 20.0, segments: int | None = None,
               checkpoint_ticks=(CHECKPOINT_TICKS, None), record_every: int = 10, coupling: str = "full",
               x64: bool = False, seed: int = 0, repeats: int = 1, max_memory_fraction: float = 0.5,
               progress=None) -> dict:
    """The gradient's memory and time for each of ``checkpoint_ticks`` (``None``: no
    checkpointing), each variant in a fresh process (see the module docstring).

    Rows: ``forward_s`` and ``gradient_s`` (medians of ``repeats`` runs after compiling; the
    gradient is ``jax.value_and_grad``), their compile times, ``gradient_xla_memory`` (XLA's
    buffers of the gradient program [bytes]: ``buffers_bytes`` = arguments + outputs +
    temporaries - aliased), ``peak_rss_compiling_bytes`` and ``peak_rss_bytes`` (the process's
    peak resident memory once both programs are compiled, and at the end: above the first, the
    runs set the peak) and ``ran`` (``False``: compiled only, its buffers above
    ``max_memory_fraction`` of the memory available).
    """
    batch = check_positive_int("batch", batch)
    duration_s = float(check_positive("duration_s", duration_s))
    record_every = check_positive_int("record_every", record_every)
    repeats = check_positive_int("repeats", repeats)
    if segments is not None:
        segments = check_positive_int("segments", segments)
    checkpoint_ticks = tuple(None if c is None else check_positive_int("checkpoint_ticks", c) for c in checkpoint_ticks)
    if not checkpoint_ticks:
        raise ParameterError("checkpoint_ticks", "checkpoint_ticks names no variant")
    root = Path(sys.modules[__name__.split(".")[0]].__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")])))
    code = f"import json, sys; from {__name__} import measure; print(json.dumps(measure(**json.loads(sys.argv[1]))))"
    rows = []
    for ticks in checkpoint_ticks:
        args = dict(batch=int(batch), duration_s=float(duration_s), segments=segments, checkpoint_ticks=ticks,
                    record_every=int(record_every), coupling=coupling, x64=bool(x64), seed=int(seed),
                    repeats=int(repeats), max_memory_fraction=float(max_memory_fraction))
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True, env=env)
        if done.returncode != 0:
            lines = [line for line in done.stderr.splitlines() if line.strip() and not line.startswith("For simplicity")
                     and set(line.strip()) != {"-"}]
            row = dict(checkpoint_ticks=ticks, error=lines[-1] if lines else f"exit status {done.returncode}")
        else:
            row = json.loads(done.stdout.strip().splitlines()[-1])
        row["process_s"] = time.perf_counter() - t0
        rows.append(row)
        if progress is not None:
            progress(row)
    memory = [r.get("gradient_xla_memory", {}).get("buffers_bytes") for r in rows]
    ratio = memory[-1] / memory[0] if len(rows) > 1 and all(memory) else None
    return {"benchmark": "grad", "devices": [str(d) for d in jax.devices()],
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "results": rows,
            "memory_ratio_last_to_first": ratio}
