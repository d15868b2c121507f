"""Plug a user-written controller into the batched simulator through ``segment.SegmentController``.

A controller is a NamedTuple of pure functions (optax style): ``init(params) -> state`` and
``step(params, state, obs) -> (output, state)``, one tick of one segment; the rollout batches
and scans it. This one is the MIT rule with sigma-modification (a leak toward theta = 1 that
keeps theta bounded where the plant cannot follow the reference model):

    theta(n) = theta(n-1) + dt (gamma (x_m - x) x_m - sigma (theta(n-1) - 1))

Run: ``python examples/custom_controller.py [N] [DURATION_S]``.
"""

import sys

import jax.numpy as jnp

import segment
import sims

SIGMA = 0.5  # leak rate [1/s]
mrac = segment.mrac()  # the paper's MIT rule on a given u_c: reuse its state layout and init


def step(params, state, obs):
    x_m = state.model.x_m
    dt = params.dt_s
    theta = state.theta + dt * (params.gamma * (x_m - obs.x_measured) * x_m - SIGMA * (state.theta - 1.0))
    theta = jnp.clip(theta, params.theta_min, params.theta_max)
    u_c = segment.saturate_uc(obs.reference, params.model.uc_limit)
    duty = segment.mrac_duty(u_c, theta, params.duty_center, params.duty_min, params.duty_max)
    model = segment.reference_model_step(params.model, state.model, u_c, state.tick.astype(jnp.float32) * dt, dt)
    output = segment.ControllerOutput(duty=duty, u_c=u_c, x_m=x_m, theta=theta)
    return output, state._replace(model=model, theta=theta, tick=state.tick + 1)


sigma_mrac = segment.SegmentController("mit_sigma", "u_c", 0, mrac.init, step)

n = int(sys.argv[1]) if len(sys.argv) > 1 else 64
duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
plants = sims.sample_population(n, seed=1)
ctrl = segment.controller_params(gamma_paper=0.02, bm=segment.BM_SINE_PAPER)
reference = sims.sine(20.0, 0.5)  # u_c = 20 sin(2 pi 0.5 t) [duty units], shared by all (Fig. 2)
for controller in (mrac, sigma_mrac):
    trace = sims.rollout(controller, ctrl, plants, reference, duration_s)
    rms = segment.rad_to_deg(trace.rms_model_error)
    spread = trace.theta_range[:, 1] - trace.theta_range[:, 0]
    print(f"{controller.name:>9}: RMS(x - x_m) mean {rms.mean():.2f} deg, theta swing mean {spread.mean():.3f}")
