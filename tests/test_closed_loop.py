"""The differentiable closed loops: ``sims.closed_loop`` (independent segments) and
``tentacle_closed_loop`` (the coupled tentacle).

The gradient tests run in float64 (``jax.enable_x64`` inside each test, so the flag never
leaks into the other tests of a worker) over 2 s at 1 kHz, long enough for theta to adapt,
and compare ``jax.grad`` with central differences of relative step 1e-5. The loss is smooth
in the parameters there except where a clamp switches (the duty's 20..80 %, theta's bounds)
or the chamber asymmetry's sign of u flips; each test's operating point keeps the duty and
theta off their bounds on every tick (asserted), so within the step no clamp switches. The
agreement seen is 1e-8 relative or better; the tolerance is 1e-6.
"""

import doctest
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import sims
import tentacle
from sims.internal import noise_seeds
from tentacle import COORDINATOR_HZ, knob_angles, plan_angles, plan_setpoints, tentacle_closed_loop
from tests.helpers import CompileCounter

CONTROLLER = segment.inverse_dynamics_mrac()
GRAD_TICKS = 2000  # 2 s at 1 kHz
FD_STEP = 1e-5  # relative step of the central differences
GRAD_RTOL = 1e-6


def f32(tree):
    return jax.tree.map(lambda a: np.asarray(a, np.float32), tree)


def f64(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tree)


def segments(n=3):
    plants = f32(sims.sample_population(n, seed=1))
    return plants, segment.controller_params(gamma_paper=0.02, bm=segment.BM_SINE_PAPER)


def host_models(plants, shape):
    """The plants as :func:`sims.rollout` discretizes them (on the host, float32)."""
    return sims.discretize_on_host(plants, np.full(shape, 1e-3, np.float32))


def central_difference(f, p, key, i=None):
    v = p[key]
    h = FD_STEP * float(abs(v if i is None else v[i]))
    up, down = (v + h, v - h) if i is None else (v.at[i].add(h), v.at[i].add(-h))
    return float((f({**p, key: up}) - f({**p, key: down})) / (2.0 * h))


def assert_gradient_matches(f, grads, p, keys):
    for key in keys:
        for i in (None,) if jnp.ndim(p[key]) == 0 else range(p[key].shape[0]):
            g = float(grads[key] if i is None else grads[key][i])
            assert g != 0.0, key
            assert central_difference(f, p, key, i) == pytest.approx(g, rel=GRAD_RTOL), (key, i)


def assert_off_the_clamps(out, ctrl):
    """Every tick's duty and theta strictly inside their bounds: no clamp switches under a small step."""
    assert float(out.duty.min()) > np.max(ctrl.duty_min) + 1.0 and float(out.duty.max()) < np.min(ctrl.duty_max) - 1.0
    assert float(out.theta.min()) > np.max(ctrl.theta_min) and float(out.theta.max()) < np.min(ctrl.theta_max)


# --- independent segments, float32: the rollout's tick ------------------------------------

def test_closed_loop_is_the_rollouts_tick_bit_for_bit():
    """Given the rollout's own (host-discretized) plants, every recorded sample is bitwise
    :func:`sims.rollout`'s: the same tick function, noise and reference values; at full rate
    through checkpointed blocks, and decimated (40 Hz, a partial last block) in one scan.

    Decimated, a table reference (steps): the rollout evaluates a sine once per recording
    block for all its ticks, and under XLA's older CPU fusion emitters (the suite's flags,
    tests/conftest.py) that vectorized sine can differ from the per-tick one by an ulp, which
    the loop then carries (1e-7 rad after 1 s); with XLA's default emitters it is bitwise too."""
    plants, ctrl = segments()
    ref = sims.sine(0.2, 0.5)
    models = host_models(plants, (3,))
    full = sims.rollout(CONTROLLER, ctrl, plants, ref, 1.0, seed=3, full_rate=True)
    out = sims.closed_loop(CONTROLLER, ctrl, models, ref, 1000, seed=3)
    for field in sims.TRACE_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(out, field)).T, getattr(full, field), err_msg=field)
    np.testing.assert_allclose(out.t, full.t, rtol=1e-6)
    ref = sims.steps([0.0, 0.3, 0.6], [0.1, 0.25, -0.1])
    logged = sims.rollout(CONTROLLER, ctrl, plants, ref, 0.99, seed=3)  # 40 blocks of 25 ticks, the last of 15
    out = sims.closed_loop(CONTROLLER, ctrl, models, ref, 990, seed=3, record_every=25, checkpoint_ticks=None)
    assert out.x.shape == (40, 3) and out.x.dtype == jnp.float32
    for field in sims.TRACE_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(out, field)).T, getattr(logged, field), err_msg=field)


def test_parameters_are_traced_and_the_traced_discretization_agrees():
    """Changing gamma, b_m, a1, the reference or the seed does not recompile; the traced
    float32 matrix exponential (off by up to 2.4e-4 relative in Gamma_x) moves the angle by
    far less than the sensor noise."""
    plants, ctrl = segments()
    ref = sims.sine(0.2, 0.5)
    out = sims.closed_loop(CONTROLLER, ctrl, plants, ref, 1000, seed=3)
    exact = sims.closed_loop(CONTROLLER, ctrl, host_models(plants, (3,)), ref, 1000, seed=3)
    np.testing.assert_allclose(out.x, exact.x, atol=5e-5)
    with CompileCounter() as counter:
        changed = [
            sims.closed_loop(CONTROLLER, ctrl._replace(gamma=np.float32(30.0)), plants, ref, 1000, seed=3),
            sims.closed_loop(CONTROLLER, ctrl._replace(model=ctrl.model._replace(bm=np.float32(90.0))), plants,
                             ref, 1000, seed=3),
            sims.closed_loop(CONTROLLER, ctrl, plants._replace(a1=plants.a1 * np.float32(1.1)), ref, 1000, seed=3),
            sims.closed_loop(CONTROLLER, ctrl, plants, sims.sine(0.1, 0.7), 1000, seed=4),
        ]
    assert counter.count == 0, counter.names
    assert all(not np.array_equal(c.x, out.x) for c in changed)


def test_vmap_over_single_segments_equals_the_batched_call():
    plants, ctrl = segments()
    ref = sims.sine(0.2, 0.5)
    batched = sims.closed_loop(CONTROLLER, ctrl, plants, ref, 1000, seed=3)
    seeds = noise_seeds(jnp.uint32(3), 3)
    single = jax.vmap(lambda p, s: sims.closed_loop(CONTROLLER, ctrl, p, ref, 1000, noise_seeds=s))(plants, seeds)
    for field in sims.TRACE_FIELDS:  # (3, R) from vmap, (R, 3) batched
        np.testing.assert_allclose(np.asarray(getattr(single, field)).T, getattr(batched, field), rtol=1e-6,
                                   atol=1e-7, err_msg=field)


def test_checkpointing_bounds_the_gradients_memory():
    """Reverse mode through checkpointed blocks keeps the residuals of one block and a carry
    per block: XLA's buffers for 8 s of 2 segments are a fraction of the plain scan's."""
    plants, ctrl = segments(2)
    ref = sims.sine(0.2, 0.5)

    def temp_bytes(checkpoint_ticks):
        def loss(gamma):
            out = sims.closed_loop(segment.mrac(), ctrl._replace(gamma=gamma), plants, ref, 8000,
                                   checkpoint_ticks=checkpoint_ticks, record_every=10)
            return jnp.mean((out.x - out.x_m) ** 2)
        return jax.jit(jax.grad(loss)).lower(ctrl.gamma).compile().memory_analysis().temp_size_in_bytes

    blocked, plain = temp_bytes(200), temp_bytes(None)
    assert blocked * 5 < plain, (blocked, plain)


def test_docstring_example_runs():
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in doctest.DocTestFinder(recurse=False).find(sims.closed_loop, "closed_loop", globs={}):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0 and result.failed == 0


# --- independent segments, float64: gradients -------------------------------------------

@functools.partial(jax.jit, static_argnames="pwm")
def _segment_loss(p, reference, pwm="averaged"):
    """mean (x - x_m)^2 over 2 s [rad^2] of 2 segments, and the trace."""
    plants, ctrl = p["plants"], p["ctrl"]
    ctrl = ctrl._replace(gamma=p["gamma"], theta_init=p["theta_init"], model=ctrl.model._replace(bm=p["bm"]))
    plants = plants._replace(a1=p["a1"], delay_s=p["delay_s"], moment_limit=p["moment_limit"])
    out = sims.closed_loop(CONTROLLER, ctrl, plants, reference, GRAD_TICKS, seed=0, pwm=pwm)
    return jnp.mean((out.x - out.x_m) ** 2), out


_segment_grad = jax.jit(jax.grad(lambda p, reference, pwm="averaged": _segment_loss(p, reference, pwm)[0]),
                        static_argnames="pwm")


def _segment_point(**overrides):
    plants, ctrl = f64(segments(2))
    p = dict(plants=plants, ctrl=ctrl, gamma=ctrl.gamma, bm=ctrl.model.bm, theta_init=ctrl.theta_init,
             a1=plants.a1, delay_s=plants.delay_s, moment_limit=plants.moment_limit)
    p.update({k: jnp.asarray(v, jnp.float64) for k, v in overrides.items()})
    return p


def _sine(amplitude, offset=0.0):
    return sims.Sine(*(jnp.float64(v) for v in (amplitude, 0.5, 0.0, offset)))


def test_gradient_wrt_gamma_bm_a1_matches_central_differences():
    """d/d gamma, b_m and each a1 of the model-tracking loss, against central differences;
    the dead time is rounded to ticks, so its gradient is exactly 0."""
    with jax.enable_x64(True):
        p, ref = _segment_point(), _sine(np.deg2rad(15.0))
        loss, out = _segment_loss(p, ref)
        assert out.x.dtype == jnp.float64 and out.x.shape == (GRAD_TICKS, 2)
        assert_off_the_clamps(out, p["ctrl"])
        assert float(out.theta.min()) < 0.9  # theta adapts well away from 1 within the run
        grads = _segment_grad(p, ref)
        assert_gradient_matches(lambda q: _segment_loss(q, ref)[0], grads, p, ("gamma", "bm", "a1"))
        assert np.all(np.asarray(grads["delay_s"]) == 0.0)
        assert np.all(np.asarray(grads["moment_limit"]) == 0.0)  # the input stays below the knee


def test_saturated_duty_has_zero_gradient_upstream():
    """A duty held at its 80 % clamp on every tick does not move with gamma or theta_init:
    their gradients are exactly 0. b_m still acts through the reference model's x_m."""
    with jax.enable_x64(True):
        # u_c at its limit (30) times theta = 3 (held: gamma = 0): 140 % asked, 80 % given
        p, ref = _segment_point(theta_init=3.0, gamma=0.0), _sine(0.0, offset=3.0)
        loss, out = _segment_loss(p, ref)
        assert np.all(np.asarray(out.duty) == 80.0)
        grads = _segment_grad(p, ref)
        assert float(grads["gamma"]) == 0.0 and float(grads["theta_init"]) == 0.0
        assert central_difference(lambda q: _segment_loss(q, ref)[0], p, "bm") == pytest.approx(
            float(grads["bm"]), rel=GRAD_RTOL)


def test_moment_limit_knee_is_c1_with_a_finite_gradient():
    """Above 0.8 moment_limit the soft limit's slope is 1 / (1 + z)^2: the gradients through
    it (and with respect to the limit itself) are finite, nonzero and match differences. At
    the two tie points JAX's conventions give 0.75 at the knee (1 on both sides) and 0 at
    u = 0 (``sign``)."""
    slope = jax.grad(sims.soft_limit)
    assert float(slope(28.0, 30.0)) == pytest.approx(1.0 / (1.0 + 4.0 / 6.0) ** 2)
    assert float(slope(24.0 - 1e-3, 30.0)) == 1.0 and float(slope(24.0 + 1e-3, 30.0)) == pytest.approx(1.0, abs=1e-3)
    assert float(slope(24.0, 30.0)) == 0.75 and float(slope(0.0, 30.0)) == 0.0
    with jax.enable_x64(True):
        p, ref = _segment_point(moment_limit=[12.0, 12.0]), _sine(np.deg2rad(15.0))
        loss, out = _segment_loss(p, ref)
        assert_off_the_clamps(out, p["ctrl"])
        assert float(jnp.abs(out.duty - 50.0).max()) > 0.8 * 12.0 * 1.1  # well into the knee
        grads = _segment_grad(p, ref)
        assert_gradient_matches(lambda q: _segment_loss(q, ref)[0], grads, p, ("moment_limit", "gamma"))


def test_switched_pwm_gradient_is_the_exact_piecewise_linear_one():
    """Switched PWM: the tick's mean of the square wave is piecewise linear in the duty, with
    slope 0 on ticks where the valve stays open or shut and 1 / (pwm_hz dt) on the tick of its
    falling edge (1 on average over whole periods); its gradient is exact almost everywhere
    and matches central differences through the closed loop."""
    per_tick = jax.vmap(jax.grad(lambda duty, t: sims.valve_input(duty, t, 60.0, 1e-3, True)), in_axes=(None, 0))
    slopes = np.asarray(per_tick(47.0, jnp.arange(50) * 1e-3))  # 3 whole periods
    np.testing.assert_allclose(np.unique(np.round(slopes, 3)), [0.0, 1.0 / 0.06], rtol=1e-4)
    assert slopes.mean() == pytest.approx(1.0, rel=1e-5)
    with jax.enable_x64(True):
        p, ref = _segment_point(), _sine(np.deg2rad(15.0))
        loss, out = _segment_loss(p, ref, "switched")
        assert_off_the_clamps(out, p["ctrl"])
        grads = _segment_grad(p, ref, "switched")
        assert_gradient_matches(lambda q: _segment_loss(q, ref, "switched")[0], grads, p, ("gamma", "bm", "a1"))


# --- the coupled tentacle -------------------------------------------------------------------

N_SEG, N_TENTACLES, EVERY = 2, 2, 10


@functools.cache
def _tentacle_setup():
    """A 2-segment tentacle on a knob of angles: the description, setpoints (T_c, S), x_d."""
    description = tentacle.resize(tentacle.read_tentacle(), N_SEG)
    t = np.arange(int(round((GRAD_TICKS * 1e-3 + 0.05) * COORDINATOR_HZ))) / COORDINATOR_HZ  # the coordinator's updates
    x_d = plan_angles(t, knob_angles(0, t, description.ranges_rad)).x_d
    setpoints, _ = plan_setpoints(description.controllers.model, x_d, EVERY, 1e-3)
    return description, setpoints, x_d


def _geometry(description, a1, payload_kg):
    d = description
    lead = (slice(None),) + (None,) * (np.ndim(a1) - 1)  # (S,) or (S, B)
    return tentacle.geometry(d.lengths_m[lead], d.twists_rad[lead], d.masses_kg[lead], payload_kg,
                             d.stiffness_nm_per_rad[lead], a1, d.gravity_m_s2)


def test_tentacle_closed_loop_is_the_rollouts_tick():
    """Given the rollout's plants, angles, x_m, u_c, duty and theta are bitwise
    :func:`tentacle.tentacle_rollout`'s. The recorded measurement ``y = q + sigma noise``
    is within float32 rounding (2 ulp): the rollout's program records it from a select
    that XLA recomputes (and contracts) on its own, while the y its controllers read is
    the same bits (theta is bitwise equal)."""
    description, setpoints, _ = _tentacle_setup()
    plants = tentacle.batch_plants(description, N_TENTACLES, 0)
    ctrl = tentacle.segment_columns(description.controllers)
    geo = _geometry(description, np.asarray(plants.a1), description.tip_payload_kg)
    trace = tentacle.tentacle_rollout(ctrl, plants, geo, setpoints, EVERY, 1.0, seed=2, record_hz=1000.0)
    full = (N_SEG, N_TENTACLES)
    models, _ = sims.internal.prepare(segment.mrac(), f32(jax.tree.map(lambda a: np.broadcast_to(a, full), ctrl)),
                                      f32(plants), np.uint32(2))
    out = tentacle_closed_loop(ctrl, models, geo, setpoints, EVERY, 1000, seed=2)
    for field in ("q", "x_m", "u_c", "duty", "theta"):
        np.testing.assert_array_equal(getattr(out, field), getattr(trace, field), err_msg=field)
    np.testing.assert_allclose(out.x, trace.x, rtol=0, atol=3e-8)
    with jax.enable_x64(True):  # the kinematics' tip in float64 (its float32 (1 - cos q) / q loses digits near 0)
        tip = functools.partial(tentacle.tip_position, lengths=jnp.asarray(description.lengths_m, jnp.float64),
                                twists=jnp.asarray(description.twists_rad, jnp.float64))
        tips = jax.vmap(tip)(jnp.asarray(np.moveaxis(trace.q, 2, 1).reshape(-1, N_SEG), jnp.float64))
    np.testing.assert_allclose(np.moveaxis(out.tip, 2, 1).reshape(-1, 3), tips, atol=5e-7)


def test_tentacle_vmap_equals_python_loop_and_batch_last():
    description, setpoints, _ = _tentacle_setup()
    plants = f32(tentacle.batch_plants(description, N_TENTACLES, 0))
    ctrl = f32(description.controllers)  # (S,) leaves, shared by the tentacles
    seeds = noise_seeds(jnp.uint32(5), N_SEG * N_TENTACLES).reshape(N_SEG, N_TENTACLES)
    geo = _geometry(description, plants.a1, description.tip_payload_kg)
    geo = jax.tree.map(lambda a: np.broadcast_to(a, (N_SEG, N_TENTACLES)) if np.ndim(a) == 2 else a, geo)

    def one(plant, geometry, seed):  # leaves (S,): one tentacle
        return tentacle_closed_loop(ctrl, plant, geometry, setpoints, EVERY, 300, noise_seeds=seed)

    column = lambda tree, b: jax.tree.map(lambda a: a[:, b] if np.ndim(a) == 2 else a, tree)
    looped = [one(column(plants, b), column(geo, b), seeds[:, b]) for b in range(N_TENTACLES)]
    mapped = jax.vmap(one, in_axes=(1, 1, 1), out_axes=-1)(plants, geo._replace(gravity=jnp.broadcast_to(
        jnp.asarray(geo.gravity)[:, None], (3, N_TENTACLES))), seeds)
    batched = tentacle_closed_loop(ctrl, plants, geo, setpoints, EVERY, 300, seed=5)
    for field in ("x", "q", "x_m", "duty", "theta", "tip"):
        loop = np.stack([getattr(r, field) for r in looped], axis=-1)
        np.testing.assert_allclose(getattr(mapped, field), loop, rtol=1e-6, atol=1e-7, err_msg=field)
        np.testing.assert_allclose(getattr(batched, field), loop, rtol=1e-6, atol=1e-7, err_msg=field)
    assert batched.tip.shape == (300, 3, N_TENTACLES)


def test_tentacle_gradient_wrt_payload_gamma_bm_a1_matches_central_differences():
    """d/d payload [kg], gamma, b_m and a1 of the mean squared tip error [m^2] over 2 s, full
    coupling, the geometry built inside the loss (:func:`tentacle.geometry` on traced values:
    the payload, and the inertia ``J = k / a1``)."""
    description, setpoints, x_d = _tentacle_setup()
    with jax.enable_x64(True):
        plants = f64(jax.tree.map(lambda a: a[:, 0], tentacle.batch_plants(description, 1, 0)))
        ctrl = f64(description.controllers)
        rows = GRAD_TICKS // EVERY
        goal = jnp.moveaxis(tentacle.tip_positions(_geometry(description, plants.a1, 0.0),
                                                   [jnp.asarray(x_d[:rows, i]) for i in range(N_SEG)])[-1], 0, 1)

        @jax.jit
        def run(p):
            geo = _geometry(description, p["a1"], p["payload"])
            c = ctrl._replace(gamma=p["gamma"], model=ctrl.model._replace(bm=p["bm"]))
            out = tentacle_closed_loop(c, plants._replace(a1=p["a1"]), geo, setpoints, EVERY, GRAD_TICKS,
                                       record_every=EVERY, seed=1)
            return jnp.mean(jnp.sum((out.tip - goal) ** 2, axis=1)), out

        p = {"payload": jnp.float64(description.tip_payload_kg + 0.05), "gamma": ctrl.gamma, "bm": ctrl.model.bm,
             "a1": plants.a1}
        loss, out = run(p)
        assert out.tip.dtype == jnp.float64 and out.tip.shape == (rows, 3)
        assert_off_the_clamps(out, ctrl)
        grads = jax.jit(jax.grad(lambda q: run(q)[0]))(p)
        assert_gradient_matches(lambda q: run(q)[0], grads, p, ("payload", "gamma", "bm", "a1"))
