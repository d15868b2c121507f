"""Helpers shared by the tests: plants, step series, and the compile counter."""

import os
import subprocess
import sys

import numpy as np

import segment
import sims
from tentacle.internal import CompileCounter

__all__ = ["NOISE_LOW", "CompileCounter", "linear_plants", "run", "step_series"]

#: A good encoder's noise [rad]: the fast pole is resolvable at 1 kHz.
NOISE_LOW = float(np.deg2rad(0.05))


def linear_plants(n=None, **overrides):
    """Plants with no bias, drift or moment limit: eq. 1 plus dead time, asymmetry and noise."""
    values = dict(a1=[4221.8, 4750.0, 3900.0], a2=[476.49, 520.0, 450.0],
                  b=[117.74, 122.0, 108.0], delay_s=[0.05, 0.04, 0.062], moment_limit=1000.0,
                  noise_std_rad=0.0)
    values.update(overrides)
    return sims.plant_params(**{k: np.asarray(v, np.float64) for k, v in values.items()})


def step_series(plants, *, seed=0, level=30.0, duration=3.0, record_hz=None):
    """Open-loop step responses (u = ``level`` from 0.1 s) of ``plants``, as fit-ready series."""
    trace = sims.rollout(segment.mrac(), segment.controller_params(gamma_paper=0.0), plants, sims.step(level, 0.1),
                         duration, seed=seed, full_rate=record_hz is None, record_hz=record_hz or 40.0)
    return segment.split_series(trace.to_segment_trace())


def run(*args, timeout=300, env=None):
    """The command as a user runs it: a fresh process."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0", **(env or {}))
    return subprocess.run([sys.executable, "-m", "tentacle", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)
