"""Tune the MIT rule's gain gamma by gradient descent (optax) through the differentiable closed loop.

The loss is the mean squared tracking error (x - x_d)^2 of a training population under
inverse dynamics + MRAC; ``jax.grad`` goes through every 1 kHz tick of ``sims.closed_loop``
(plants, valves, dead time, reference model, MIT rule). gamma is tuned in log space, so it
stays positive. The tuned gain is then checked on actuators it never saw.
Run: ``python examples/tune_gamma.py [N] [DURATION_S] [STEPS]``.
"""

import sys

import jax
import jax.numpy as jnp
import optax

import segment
import sims

n = int(sys.argv[1]) if len(sys.argv) > 1 else 16
duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else 4.0
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 30

controller = segment.inverse_dynamics_mrac()
ctrl = segment.controller_params(gamma_paper=0.0005, bm=segment.BM_STEP_PAPER)  # a timid start
reference = sims.sine(segment.deg_to_rad(20.0), 0.5)  # x_d [rad], shared by every actuator
train, held_out = sims.sample_population(n, seed=0), sims.sample_population(n, seed=1)
n_ticks = round(duration_s / float(ctrl.dt_s))


def loss(log_gamma, plants):
    out = sims.closed_loop(controller, ctrl._replace(gamma=jnp.exp(log_gamma)), plants, reference, n_ticks,
                           record_every=10)
    return jnp.mean(jnp.square(out.x - out.reference))  # [rad^2]


value_and_grad = jax.jit(jax.value_and_grad(loss))
optimizer = optax.adam(0.2)
log_gamma = jnp.log(ctrl.gamma)
state = optimizer.init(log_gamma)
start = log_gamma
for i in range(steps):
    value, grad = value_and_grad(log_gamma, train)
    updates, state = optimizer.update(grad, state)
    log_gamma = optax.apply_updates(log_gamma, updates)
    if i % 5 == 0 or i == steps - 1:
        print(f"step {i:3d}: train RMS {segment.rad_to_deg(float(jnp.sqrt(value))):.3f} deg, "
              f"gamma_paper {segment.gamma_to_paper(float(jnp.exp(log_gamma))):.4f}")

before, after = (float(jnp.sqrt(jax.jit(loss)(g, held_out))) for g in (start, log_gamma))
print(f"held-out RMS(x - x_d): {segment.rad_to_deg(before):.3f} deg at the start, "
      f"{segment.rad_to_deg(after):.3f} deg tuned")
assert after < before
