"""The paper's numbers, defined once (SI units, errata ordering: a1 stiffness, a2 damping).

Everything else imports these; nothing restates them.
"""

#: The identified actuator of Sec. III: ``x'' + a2 x' + a1 x = b u`` (errata section 1).
A1_IDENTIFIED = 4221.8  # a1 [1/s^2]
A2_IDENTIFIED = 476.4912  # a2 [1/s]
B_IDENTIFIED = 117.74  # b [rad/(s^2 duty unit)]

#: The reference model's poles used throughout the paper (eq. 6): a1m [1/s^2], a2m [1/s].
A1M_PAPER = 4000.0
A2M_PAPER = 460.0
#: The reference-model gains of the paper's experiments: b_m [rad/(s^2 duty unit)].
BM_SINE_PAPER = 80.0  # sine and theta experiments (Fig. 2-4)
BM_STEP_PAPER = 100.0  # step and knob experiments (Fig. 5-9)
