"""Independent actuators (``tentacle sim --actuators N``): a heterogeneous population under inverse dynamics + MRAC."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

import segment
from segment.internal import ParameterError, check_positive_int

from ._plant import DELAY_LINE_LEN, PWM_MODES, PlantParams
from ._population import sample_population
from ._references import Knob, knob
from ._rollout import RECORD_BYTES, Trace, available_memory_bytes, check_trace_memory, rollout, tick_count
from ._shards import local_rows


class SimResult(NamedTuple):
    """The trace, the population it ran on, and one summary row per actuator."""

    trace: Trace
    plants: PlantParams
    rows: list
    parameters: dict


class SimPlan(NamedTuple):
    """A validated ``tentacle sim`` run, built before any output is opened."""

    plants: PlantParams
    ctrl: segment.ControllerParams
    reference: Knob
    parameters: dict


#: Bytes per actuator besides its records: its parameters (float64 draws, float32 copies, on the
#: host and on the device) and its state with the dead-time line on the device (the carry twice).
ACTUATOR_BYTES = len(PlantParams._fields) * (8 + 4 + 4) + 2 * 4 * (DELAY_LINE_LEN + 32)
#: Bytes per knot of an actuator's knob signal (one every 0.4 s): the walk's float64 steps.
KNOT_BYTES = 6 * 8


def _check_population_memory(n: int, rows: int, records: int, duration_s: float) -> None:
    """``ValueError`` before the population is drawn when it, its knob signals and the records
    of ``rows`` of them need more memory than the machine has available."""
    knots = int(duration_s / 0.4) + 6
    need = RECORD_BYTES * rows * records + (ACTUATOR_BYTES + KNOT_BYTES * knots) * n
    have = available_memory_bytes()
    if have is not None and need > have:
        raise ValueError(f"simulating {n} actuators over {duration_s:g} s needs about {need / 2**30:.3g} GiB, and this "
                         f"machine has {have / 2**30:.3g} GiB available: simulate fewer actuators or a shorter run")


def plan_sim(n: int = 64, duration_s: float = 60.0, gamma_paper: float = 0.005, bm: float = segment.BM_STEP_PAPER,
             seed: int = 0, limit_deg: float = 30.0, pwm: str = PWM_MODES[0]) -> SimPlan:
    """Check every argument and draw the population and references; ``ValueError`` for bad ones."""
    n = check_positive_int("population size", n)
    if pwm not in PWM_MODES:
        raise ValueError(f"unknown PWM mode {pwm!r}; choose from {', '.join(PWM_MODES)}")
    ctrl = segment.controller_params(gamma_paper=gamma_paper, bm=bm)
    try:
        n_ticks = tick_count(duration_s, float(ctrl.dt_s))
    except ValueError as exc:  # named as the parameter, which the command line names by its flag
        raise ParameterError("duration_s", str(exc)) from None
    records = -(-n_ticks // round(1.0 / (segment.RECORD_HZ_PAPER * float(ctrl.dt_s))))
    check_trace_memory(len(local_rows(n)), records)  # a job's process records its own actuators
    _check_population_memory(n, len(local_rows(n)), records, duration_s)
    plants = sample_population(n, seed=seed)
    ref = knob(seed, duration_s, segment.deg_to_rad(limit_deg), n=n)
    params = dict(n=int(n), duration_s=float(duration_s), gamma_paper=float(gamma_paper), bm=float(bm),
                  seed=int(seed), limit_deg=float(limit_deg), pwm=pwm, controller="inverse_dynamics_mrac")
    return SimPlan(plants, ctrl, ref, params)


def run_sim(n: int = 64, duration_s: float = 60.0, gamma_paper: float = 0.005, bm: float = segment.BM_STEP_PAPER,
            seed: int = 0, limit_deg: float = 30.0, pwm: str = PWM_MODES[0], progress=None,
            on_chunk=None, plan: SimPlan | None = None) -> SimResult:
    """Simulate ``n`` actuators drawn from ``seed`` following independent knob signals.

    Rows: actuator index, its dead time, RMS(x - x_m) and RMS(x - x_d) [deg], theta's
    recorded range, and the fraction of samples with the duty at a clamp. The run is
    chunked (5 s) so that ``progress`` and ``on_chunk`` (see :func:`sims.rollout`)
    are called as it goes. ``plan`` (from :func:`plan_sim`) replaces the other arguments.
    """
    if plan is None:
        plan = plan_sim(n, duration_s, gamma_paper, bm, seed, limit_deg, pwm)
    plants, ctrl, ref, params = plan
    n, duration_s, seed, pwm = params["n"], params["duration_s"], params["seed"], params["pwm"]
    # In a job of several processes the trace holds this process's actuators (``trace.actuators``)
    # and the metrics of all of them: the rows below cover the whole population.
    trace = rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, duration_s, seed=seed, pwm=pwm,
                         chunk_s=min(5.0, duration_s), progress=progress, on_chunk=on_chunk, gather=False)
    delay = np.asarray(plants.delay_s)
    rows = [dict(actuator=i, delay_ms=float(delay[i] * 1e3),
                 rms_model_deg=float(segment.rad_to_deg(trace.rms_model_error[i])),
                 rms_reference_deg=float(segment.rad_to_deg(trace.rms_reference_error[i])),
                 theta_min=float(trace.theta_range[i, 0]), theta_max=float(trace.theta_range[i, 1]),
                 duty_saturated=float(trace.duty_saturated[i]))
            for i in range(n)]
    return SimResult(trace, plants, rows, params)
