"""``tentacle tune``: per-segment gains tuned by gradient through the coupled closed loop.

The gains and the loss: :mod:`tentacle._tune_loss` (:func:`tune_problem`). Here, the descent
(optax's Adam on the log gains, each step projected onto the bounds) and what it is judged by.

Each Adam step takes a minibatch of ``batch`` training tentacles (:func:`minibatches`: a fresh
order each pass); the plateau and the kept iterate are judged on the mean loss over the last
pass's steps, not on one minibatch's.

Validation: ``validate`` tentacles of a third fabrication seed, scored by the same loss each
iteration; the iterate kept is the one of least validation loss (the pass mean without them).
Held out: ``held_out`` tentacles of :data:`tentacle.HELD_OUT_SEED` (:func:`tentacle.held_out_plants`,
as ``tentacle experiment compare`` scores them: never the nominal one, so disjoint from the
training batch, whose seed may not be that one), each simulated over the whole path as ``tentacle sim`` runs it
(:func:`tentacle.tentacle_rollout`, 40 Hz records) before and after tuning: tip RMS [mm] after
the blend from rest, median and p95; the "before" score runs in a thread while the gradient
compiles (XLA compiles on one core, the rollout on the other). The training loss runs without
the coordinator's tip-payload estimate (:mod:`tentacle._payload`: the training payload does not
change); the held-out score runs it where the description's ``payload_gain_per_s`` is above 0,
as a deployed coordinator would, and the tuned description keeps that gain.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from segment.internal import ParameterError, check_positive, check_positive_int

from . import _plan
from ._compare import HELD_OUT_SEED, held_out_plants
from ._coupled_fit import two_channel_run
from ._description import Tentacle
from ._dynamics import COUPLINGS
from ._tune_loss import _Batch, tune_problem, with_gains


class TuneResult(NamedTuple):
    """What :func:`tune` returns.

    Attributes:
        tentacle: the tuned description (the kept iterate's gains, every segment on ``law``);
            :func:`tentacle.write_tentacle` writes it.
        gains, initial_gains: ``{name: (S,)}`` SI values, tuned and at the start.
        history: per iteration ``{"iteration", "loss_mm2", "tracking_mm2", "pass_loss_mm2",
            "validation_mm2", "elapsed_s"}`` (the step's batch's loss at that iteration's gains,
            before its step; ``pass_loss_mm2``: the mean over the last pass's steps, ``None``
            before the first pass is complete).
        best_iteration: the iteration whose gains were kept; ``stop_reason``: ``"plateau"`` or
            ``"iterations"``.
        held_out: ``{"tentacles", "seed", "before": {"median_mm", "p95_mm"}, "after": ...}``.
        summary: all of the above (but the tentacle) as one JSON-able dict, with ``wall_s``.
    """

    tentacle: Tentacle
    gains: dict
    initial_gains: dict
    history: list
    best_iteration: int
    stop_reason: str
    held_out: dict
    summary: dict


class _Background:
    """``fn()`` in a daemon thread (one the process does not wait for on Ctrl-C); :meth:`result`
    waits for it and returns its value or raises its exception."""

    def __init__(self, fn):
        self._box = {}
        self._thread = threading.Thread(target=self._run, args=(fn,), name="tune-background", daemon=True)
        self._thread.start()

    def _run(self, fn):
        try:
            self._box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - raised again by result()
            self._box["error"] = exc

    def result(self):
        self._thread.join()
        if "error" in self._box:
            raise self._box["error"]
        return self._box["value"]


def minibatches(n: int, size: int, seed: int):
    """The training tentacles' indices per step, ``(size,)`` int each, for ever: each pass over
    the ``n`` tentacles in a fresh order (NumPy's generator seeded by ``seed``), ``n // size``
    steps a pass (a remainder waits for a later pass's order)."""
    rng = np.random.default_rng(seed)
    while True:
        order = rng.permutation(n)
        for k in range(max(n // size, 1)):
            yield np.sort(order[k * size:(k + 1) * size])


def take_tentacles(batch: _Batch, index) -> _Batch:
    """The tentacles ``index`` of ``batch`` (each ``(S, B)`` array on its last axis; the
    gravity vector as it is)."""
    return jax.tree.map(lambda a: a[:, index] if np.ndim(a) == 2 else a, batch)


def plateaued(losses, window: int, threshold: float) -> bool:
    """Whether the best loss of the last ``window`` values improved on the best before them by
    less than ``threshold`` (relative); ``False`` until there are more than ``window`` values."""
    losses = np.asarray(losses, float)
    if losses.size <= window:
        return False
    before, recent = np.min(losses[:-window]), np.min(losses[-window:])
    return bool((before - recent) <= threshold * abs(before))


def held_out_tip_rms(tentacle: Tentacle, plants, plan: _plan.Plan, *, duration_s: float, coupling: str,
                     seed: int) -> np.ndarray:
    """Tip RMS [mm] per tentacle ``(B,)`` of ``tentacle`` (its gains, laws and two-channel plan)
    on ``plants`` ``(S, B)`` along ``plan`` over ``duration_s``, scored as ``tentacle sim``
    scores (after the blend from rest, 40 Hz records); ``seed``: the sensor noise's."""
    trace = two_channel_run(tentacle, plants, plan.x_d, duration_s, coupling=coupling, seed=seed)
    r, s, nb = trace.q.shape
    tips = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, np.moveaxis(trace.q, 2, 1).reshape(r * nb, s))
    tips = tips.reshape(r, nb, 3).transpose(0, 2, 1)
    if np.all(np.isfinite(plan.tip_goal)):
        goal = _plan.resample(plan.t, plan.tip_goal, trace.t)
    else:
        goal = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, _plan.resample(plan.t, plan.x_d, trace.t))
    after = trace.t >= _plan.RAMP_S
    return 1e3 * np.sqrt(np.mean(np.linalg.norm(tips[after] - goal[after][:, :, None], axis=1) ** 2, axis=0))


def _stats(rms) -> dict:
    return dict(median_mm=float(np.median(rms)), p95_mm=float(np.percentile(rms, 95)))


def tune(config=None, *, law: str = "combined", train: int = 64, batch: int | None = 16, held_out: int = 256,
         validate: int = 0, iterations: int = 20, learning_rate: float = 0.08, duration_s: float = 8.0,
         path_duration_s: float = 20.0,
         trajectory: str = "figure-eight", plant: str = "full", feedforward: str = "two-channel",
         seed: int = 0, plateau: float = 0.005, window: int = 4, checkpoint_ticks: int | str | None = "auto",
         segments: int | None = None, eval_plant: str = "distributed", progress=None) -> TuneResult:
    """Tune the description's per-segment gains for ``law`` by gradient (module docstring).

    Args:
        config: the description (default: the shipped tentacle); ``segments``: resized first.
        law: :data:`segment.LAWS`; ``train``, ``validate``, ``held_out``: tentacles per batch
            (``held_out = 0``: no before/after figures).
        batch: training tentacles per step (a minibatch: the training batch is reshuffled each
            pass, :func:`minibatches`); ``None`` or ``>= train``: all of them every step. A step
            costs about ``batch / train`` of a full one; the plateau and the kept iterate are
            judged on the mean loss of the last pass's steps (``pass_loss_mm2``), not on one
            minibatch's.
        iterations: the most Adam steps; ``learning_rate``: Adam's, on the log gains (0.08: up
            to about 8 % per step); ``plateau``, ``window``: stop when the best loss of the last
            ``window`` iterations improved by less than ``plateau`` (relative) on the best before.
        duration_s: the training horizon [s] (the first part of the path planned for
            ``path_duration_s``, over which the held-out tentacles are scored).
        trajectory, plant, feedforward, seed: the path, the simulated coupling of the training
            loss, the coordinator's plan (two-channel) and the training seed (fabrication and
            sensor noise). ``plant`` defaults to the lumped model the coordinator plans on, whose
            gradient compiles in minutes (the distributed one's about 40 min: docs/tuning.md);
            ``eval_plant``: the coupling the held-out tentacles are scored on (the distributed-mass
            plant, richer than the one trained on).
        checkpoint_ticks: ticks per rematerialized block of the gradient (:func:`tune_problem`:
            ``"auto"``, a plain scan for a minibatch of 16 over 8 s, blocks of 250 ticks beyond).
        progress: called with a dict per event: ``{"stage": "compiled"|"iteration"|"held-out",
            ...}`` (an iteration's ``iteration``, ``loss_mm2``, ``validation_mm2``, ``elapsed_s``).
    """
    import optax

    t_start = time.perf_counter()
    iterations = check_positive_int("iterations", iterations)
    window = check_positive_int("window", window)
    learning_rate = float(check_positive("learning_rate", learning_rate))
    plateau = float(plateau)
    if not (math.isfinite(plateau) and plateau >= 0.0):
        raise ParameterError("plateau", f"plateau must be a finite number >= 0, got {plateau!r}")
    if eval_plant not in COUPLINGS:
        raise ParameterError("eval_plant", f"eval_plant must be one of {', '.join(COUPLINGS)}, got {eval_plant!r}")
    held_out = int(held_out)
    if held_out < 0:
        raise ParameterError("held_out", f"held_out must be >= 0, got {held_out!r}")
    train = check_positive_int("train", train)
    per_step = train if batch is None else min(check_positive_int("batch", batch), train)
    problem = tune_problem(config, law=law, train=train, validate=validate, duration_s=duration_s,
                           path_duration_s=path_duration_s, trajectory=trajectory, plant=plant,
                           feedforward=feedforward, seed=seed, checkpoint_ticks=checkpoint_ticks,
                           step_tentacles=per_step, segments=segments)
    report = progress or (lambda event: None)
    tentacle = problem.tentacle
    low = {k: jnp.asarray(np.log(b[0]), jnp.float32) for k, b in problem.bounds.items()}
    high = {k: jnp.asarray(np.log(b[1]), jnp.float32) for k, b in problem.bounds.items()}
    # z stays on the host (NumPy) between steps: a device array out of the step would be committed,
    # and a jitted function called with a committed array where it had an uncommitted one compiles again
    z = {k: np.log(v).astype(np.float32) for k, v in problem.start.items()}
    optimizer = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(learning_rate))
    opt_state = optimizer.init(z)

    @jax.jit
    def step(z, opt_state, grads):
        updates, opt_state = optimizer.update(grads, opt_state, z)
        z = optax.apply_updates(z, updates)
        return jax.tree.map(jnp.clip, z, low, high), opt_state

    result_held = dict(tentacles=held_out, seed=HELD_OUT_SEED, duration_s=path_duration_s, plant=eval_plant)
    before = None
    if held_out:
        plants = held_out_plants(tentacle, held_out, HELD_OUT_SEED)
        score = functools.partial(held_out_tip_rms, plants=plants, plan=problem.plan, duration_s=path_duration_s,
                                  coupling=eval_plant, seed=HELD_OUT_SEED)
        # Scored meanwhile: XLA compiles the gradient on one core, and the rollout compiles on the other
        before = _Background(lambda: score(tentacle))
    history, kept, best, best_it, stop = [], z, math.inf, 0, "iterations"
    steps = minibatches(problem.train.noise_seeds.shape[1], per_step, seed)
    per_pass = max(problem.train.noise_seeds.shape[1] // per_step, 1)  # steps a pass, as minibatches takes them
    host = jax.tree.map(np.asarray, problem.train)  # minibatches gathered on the host, as the whole one is given
    for it in range(iterations):
        data = problem.train if per_step == problem.train.noise_seeds.shape[1] else take_tentacles(host, next(steps))
        (loss, tracking), grads = problem.value_and_grad(z, data)
        loss, tracking = float(loss), float(tracking)
        if not math.isfinite(loss) or not all(bool(jnp.all(jnp.isfinite(g))) for g in grads.values()):
            stop = "non-finite"
            break
        val = None if problem.validation is None else float(problem.loss(z, problem.validation)[0])
        losses = [h["loss_mm2"] for h in history[-(per_pass - 1):]] if per_pass > 1 else []
        pass_loss = float(np.mean([*losses, loss])) if len(losses) == per_pass - 1 else None
        judged = val if val is not None else pass_loss
        if judged is not None and judged < best:
            best, kept, best_it = judged, z, it
        row = dict(iteration=it, loss_mm2=loss, tracking_mm2=tracking, pass_loss_mm2=pass_loss, validation_mm2=val,
                   elapsed_s=time.perf_counter() - t_start)
        history.append(row)
        report(dict(stage="iteration", iterations=iterations, **row))
        scores = [h["validation_mm2"] if val is not None else h["pass_loss_mm2"] for h in history]
        if plateaued([x for x in scores if x is not None], window, plateau):
            stop = "plateau"
            break
        z, opt_state = step(z, opt_state, grads)
        z = jax.tree.map(np.asarray, z)
    if not history:
        raise ValueError("tune: the loss or its gradient is not finite at the starting gains")
    gains = {k: np.asarray(np.exp(np.asarray(v, float)), float) for k, v in kept.items()}
    tuned = with_gains(tentacle, gains)
    if held_out:
        for name, rms in (("before", before.result()), ("after", None)):
            result_held[name] = _stats(score(tuned) if rms is None else rms)
            report(dict(stage="held-out", which=name, elapsed_s=time.perf_counter() - t_start, **result_held[name]))
    listed = lambda d: {k: [float(x) for x in v] for k, v in d.items()}  # noqa: E731
    summary = dict(law=law, tuned=list(problem.names), train=int(train), validate=int(validate),
                   duration_s=float(duration_s), path_duration_s=float(path_duration_s), trajectory=trajectory,
                   batch=int(per_step), plant=plant, feedforward=feedforward, seed=int(seed),
                   learning_rate=learning_rate,
                   iterations=len(history), best_iteration=int(best_it), stop_reason=stop, history=history,
                   initial_gains=listed(problem.start), gains=listed(gains), held_out=result_held,
                   wall_s=time.perf_counter() - t_start)
    return TuneResult(tuned, gains, problem.start, history, int(best_it), stop, result_held, summary)
