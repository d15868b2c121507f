"""Identify tentacles through their coupled model from a first run, then plan each on its own fit.

    python examples/identify_coupled.py [TENTACLES] [IDENT_S] [ITERATIONS] [SEGMENTS] [TRAJECTORY]

Held-out tentacles (fabrication variance) on the distributed-mass plant: a first ``IDENT_S``
seconds of the figure-eight on the description's nominal plan, recorded at 1 kHz; each segment's
a1, a2, b and duty bias fitted through the lumped coupled model (``tentacle.identify_tentacles``,
``tentacle.fit_coupled``); then
the whole 20 s path planned on each tentacle's own fit (its poses balanced on its own duty demand,
``tentacle.rebalance_plan``, and its inputs on its own lumped model), scored against the nominal plan.
Defaults: 8 tentacles, 5 s, 60 iterations, the shipped 8 segments, the figure-eight.
"""

import sys

import jax
import numpy as np

import tentacle

n = int(sys.argv[1]) if len(sys.argv) > 1 else 8
ident_s = float(sys.argv[2]) if len(sys.argv) > 2 else 5.0
iterations = int(sys.argv[3]) if len(sys.argv) > 3 else 60
segments = int(sys.argv[4]) if len(sys.argv) > 4 else 8
trajectory = sys.argv[5] if len(sys.argv) > 5 else "figure-eight"

desc = tentacle.resize(tentacle.read_tentacle(), segments, 0)
desc = tentacle.with_law(desc, "combined")._replace(feedforward="two-channel")
plan, _, _ = tentacle.plan_path(desc, trajectory, 20.0, 0)
plants = tentacle.held_out_plants(desc, n)
fit = tentacle.identify_tentacles(desc, plants, plan.x_d, ident_s=ident_s, iterations=iterations, seed=123)
print(f"fit of {n} tentacles x {segments} segments from {ident_s:g} s: model RMS {np.median(fit.start_rms_deg):.2f} -> "
      f"{np.median(fit.rms_deg):.2f} deg (median)")


def score(description, which, poses):
    return tentacle.held_out_tip_rms(description, which, poses, duration_s=20.0, coupling="distributed",
                                     seed=tentacle.HELD_OUT_SEED)


nominal = score(desc, plants, plan)
own = np.array([score(t, jax.tree.map(lambda a, b=b: np.asarray(a)[:, b:b + 1], plants), tentacle.rebalance_plan(plan, t))[0]
                for b, t in enumerate(fit.tentacles)])
for name, rms in (("nominal plan", nominal), ("each on its own fit", own)):
    print(f"{name}: tip RMS median {np.median(rms):.2f} mm, p95 {np.percentile(rms, 95):.2f} mm, "
          f"max {np.max(rms):.2f} mm")
