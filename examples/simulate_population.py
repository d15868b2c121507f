"""Simulate a heterogeneous population of soft actuators under inverse dynamics + MRAC.

Each actuator is drawn from the fabrication population (stiffness, damping, gain, dead time,
chamber asymmetry, ...); all of them follow independent knob signals in one batched
``lax.scan``. Run: ``python examples/simulate_population.py [N] [DURATION_S]``.
"""

import sys

import numpy as np

import segment
import sims

n = int(sys.argv[1]) if len(sys.argv) > 1 else 256
duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else 20.0

plants = sims.sample_population(n, seed=0)  # sims.PlantParams, every leaf (N,)
reference = sims.knob(0, duration_s, segment.deg_to_rad(30.0), n=n)  # x_d [rad], one signal per actuator
results = {}
for gamma_paper in (0.0, 0.005):  # open loop (theta held at 1) and the paper's MRAC gain
    ctrl = segment.controller_params(gamma_paper=gamma_paper, bm=segment.BM_STEP_PAPER)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, reference, duration_s, seed=0)
    results[gamma_paper] = segment.rad_to_deg(trace.rms_reference_error)  # (N,) [deg]

for gamma_paper, rms in results.items():
    print(f"gamma_paper = {gamma_paper:<5}: RMS(x - x_d) median {np.median(rms):.2f} deg, "
          f"p95 {np.percentile(rms, 95):.2f} deg over {n} actuators")
print(f"MRAC lowers the error of {np.mean(results[0.005] < results[0.0]) * 100:.0f} % of the actuators")
