"""``tentacle sim``: the main job: a heterogeneous population under inverse dynamics + MRAC."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

import segment
import sims


class SimResult(NamedTuple):
    """The trace, the population it ran on, and one summary row per actuator."""

    trace: sims.Trace
    plants: sims.PlantParams
    rows: list
    parameters: dict


def run_sim(n: int = 64, duration_s: float = 60.0, gamma_paper: float = 0.005, bm: float = 100.0,
            seed: int = 0, limit_deg: float = 30.0, pwm: str = "averaged", progress=None, on_chunk=None) -> SimResult:
    """Simulate ``n`` actuators drawn from ``seed`` following independent knob signals.

    Rows: actuator index, its dead time, RMS(x - x_m) and RMS(x - x_d) [deg], theta's
    recorded range, and the fraction of samples with the duty at a clamp. The run is
    chunked (5 s) so that ``progress`` and ``on_chunk`` (see :func:`sims.rollout`)
    are called as it goes.
    """
    plants = sims.sample_population(n, seed=seed)
    ctrl = segment.controller_params(gamma_paper=gamma_paper, bm=bm)
    ref = sims.knob(seed, duration_s, segment.deg_to_rad(limit_deg), n=n)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, duration_s, seed=seed, pwm=pwm,
                         chunk_s=min(5.0, duration_s), progress=progress, on_chunk=on_chunk)
    delay = np.asarray(plants.delay_s)
    rows = [dict(actuator=i, delay_ms=float(delay[i] * 1e3),
                 rms_model_deg=float(segment.rad_to_deg(trace.rms_model_error[i])),
                 rms_reference_deg=float(segment.rad_to_deg(trace.rms_reference_error[i])),
                 theta_min=float(trace.theta_range[i, 0]), theta_max=float(trace.theta_range[i, 1]),
                 duty_saturated=float(trace.duty_saturated[i]))
            for i in range(n)]
    params = dict(n=int(n), duration_s=float(duration_s), gamma_paper=float(gamma_paper), bm=float(bm),
                  seed=int(seed), limit_deg=float(limit_deg), pwm=pwm, controller="inverse_dynamics_mrac")
    return SimResult(trace, plants, rows, params)
