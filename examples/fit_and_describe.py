"""Fit a1, a2, b and the dead time of each segment from a trace, and write a tentacle description.

The trace here is simulated (an 8 psi step, u = 30, on each of four fabricated actuators) and
written in the trace schema a deployment records; ``tentacle.fit_files`` reads any such file.
The fitted plants replace the shipped tentacle's first four, and the result is written as a
description that ``tentacle sim --config`` runs. Run: ``python examples/fit_and_describe.py [OUT_DIR]``.
"""

import sys
from pathlib import Path

import numpy as np

import segment
import sims
import tentacle

out = Path(sys.argv[1] if len(sys.argv) > 1 else "tentacle-out/fit-example")
out.mkdir(parents=True, exist_ok=True)

true = sims.sample_population(4, seed=7)
ctrl = segment.controller_params()  # gamma 0: the given input passes straight to the valves
step = sims.steps([0.1], [30.0])  # u_c = 30 duty units from t = 0.1 s
trace = sims.rollout(segment.mrac(), ctrl, true, step, 3.0, full_rate=True)
segment.write_trace(out / "steps.csv", trace.to_segment_trace())

report = tentacle.fit_files([out / "steps.csv"])  # fits of every segment, +/- standard errors
for fit, a1 in zip(report.fits, np.asarray(true.a1)):
    print(f"segment {fit.segment}: a1 = {fit.a1:.0f} (true {a1:.0f}), a2 = {fit.a2:.0f}, b = {fit.b:.1f}, "
          f"delay = {fit.delay_s * 1e3:.0f} ms")
tentacle.write_segment_config(report, out / "segments.toml")
ids, plants, _ = tentacle.read_segment_config(out / "segments.toml")

shipped = tentacle.read_tentacle()
fitted = tentacle.resize(shipped, 4)._replace(plants=plants)  # the first four segments, fitted plants
path = tentacle.write_tentacle(fitted, out / "tentacle4.toml")
again = tentacle.read_tentacle(path)
assert np.allclose(again.plants.a1, plants.a1) and np.allclose(again.lengths_m, fitted.lengths_m)
print(f"wrote {path}: run it with `tentacle sim --config {path}`")
