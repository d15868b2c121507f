"""Forward kinematics and inverse kinematics of the shipped 8-segment tentacle.

Piecewise constant curvature: each segment is an arc of its length, bent by its angle in a
plane turned by its twist. Run: ``python examples/kinematics_and_ik.py``.
"""

import numpy as np

import tentacle

t = tentacle.read_tentacle()  # the shipped description (tentacle/data/tentacle8.toml)
q = np.radians([10.0, 20.0, -5.0, 0.0, 15.0, 30.0, -20.0, 5.0])  # one bending angle per segment [rad]

tip = np.asarray(tentacle.tip_position(q, t.lengths_m, t.twists_rad))  # (3,) [m]
jac = np.asarray(tentacle.tip_jacobian(q, t.lengths_m, t.twists_rad))  # (3, S) [m/rad]
print("tip [mm]:", np.round(tip * 1e3, 1))
print("tip Jacobian rank:", np.linalg.matrix_rank(jac))

# Inverse kinematics back to that tip, within each segment's bending range.
low, high = t.ranges_rad[:, 0], t.ranges_rad[:, 1]
ik = tentacle.solve_ik(tip, t.lengths_m, t.twists_rad, low, high)
reached = np.asarray(tentacle.tip_position(ik.angles, t.lengths_m, t.twists_rad))
print("IK angles [deg]:", np.round(np.degrees(np.asarray(ik.angles)), 1))
print(f"IK residual: {np.linalg.norm(reached - tip) * 1e3:.3f} mm")
assert np.linalg.norm(reached - tip) < 1e-3  # within 1 mm
