"""Batched rollouts (sims.rollout): vmap against a loop, gradients, adaptation, the valve limits,
determinism, chunking and decimation, recompilation, padding, the NumPy baseline, input checks,
sharding, step metrics and the recorded reference (plants and references: tests/test_sims.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import sims
from sims.internal import noise_seeds, numpy_baseline
from tests.helpers import CompileCounter


def setup(n=4, gamma=0.005, seed=1, duration=2.0):
    plants = sims.sample_population(n, seed=seed)
    ctrl = segment.controller_params(gamma_paper=np.full(n, gamma), bm=100.0)
    ref = sims.knob(seed, duration, segment.deg_to_rad(30.0), n=n)
    return plants, ctrl, ref


def single_run(ctrl_params, plant_params, x_desired, seeds):
    """One actuator, all scalars: the per-segment laws scanned over ticks."""
    controller = segment.inverse_dynamics_mrac()
    model = sims.discretize(plant_params, ctrl_params.dt_s)

    def body(carry, inputs):
        c, p = carry
        tick, x_d = inputs
        y = sims.measure(model, p, tick)
        out, c = controller.step(ctrl_params, c, segment.SegmentObs(x_d, y))
        return (c, sims.plant_step(model, p, out.duty, tick)), (y, out.theta, out.duty)

    init = (controller.init(ctrl_params), sims.plant_init(model, seeds))
    ticks = jnp.arange(x_desired.shape[0], dtype=jnp.int32)
    return jax.lax.scan(body, init, (ticks, x_desired))[1]


def test_vmap_equals_python_loop_and_batched_rollout():
    n, ticks = 3, 800
    plants, ctrl, ref = setup(n, gamma=0.02)
    x_d = ref.value(jnp.arange(ticks) * 1e-3)  # (T, n)
    seeds = noise_seeds(jnp.uint32(7), n)
    run = jax.jit(single_run)
    def take(tree, i):  # one actuator's parameters; shared (scalar) settings stay as they are
        return jax.tree.map(lambda a: a[i] if jnp.ndim(a) else a, tree)

    looped = [run(take(ctrl, i), take(plants, i), x_d[:, i], seeds[i]) for i in range(n)]
    ctrl_axes = jax.tree.map(lambda a: 0 if jnp.ndim(a) else None, ctrl)
    vmapped = jax.vmap(single_run, in_axes=(ctrl_axes, 0, 1, 0))(ctrl, plants, x_d, seeds)
    for k in range(3):
        stacked = np.stack([np.asarray(r[k]) for r in looped])
        np.testing.assert_allclose(stacked, np.asarray(vmapped[k]), rtol=2e-5, atol=1e-5)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, ticks * 1e-3, seed=7, full_rate=True)
    np.testing.assert_allclose(trace.x, np.asarray(vmapped[0]), atol=2e-5)
    np.testing.assert_allclose(trace.theta, np.asarray(vmapped[1]), atol=2e-5)


def test_jit_and_grad_are_finite_through_1000_ticks():
    plants, ctrl, ref = setup(1, gamma=0.01)
    one = jax.tree.map(lambda a: a[0], plants)
    c1 = jax.tree.map(lambda a: a[0] if jnp.ndim(a) else a, ctrl)
    x_d = ref.value(jnp.arange(1000) * 1e-3)[:, 0]

    def loss(a1, a2, b, gamma):
        p = one._replace(a1=a1, a2=a2, b=b)
        y, theta, duty = single_run(c1._replace(gamma=gamma), p, x_d, jnp.uint32(3))
        return jnp.mean((y - x_d) ** 2)

    args = (one.a1, one.a2, one.b, c1.gamma)
    value, grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))(*args)
    assert np.isfinite(float(value))
    assert all(np.isfinite(float(g)) for g in grads)
    assert float(grads[2]) != 0.0


def test_mrac_beats_no_adaptation_on_mismatched_plant_at_half_hertz():
    plants = sims.named_actuators(["1", "1", "3", "3"])
    ctrl = segment.controller_params(gamma_paper=np.array([0.0, 0.005, 0.0, 0.005]), bm=80.0)
    trace = sims.rollout(segment.mrac(), ctrl, plants, sims.sine(20.0, 0.5), 20.0, seed=2)
    rms = trace.rms_model_error
    assert rms[1] < 0.7 * rms[0] and rms[3] < 0.8 * rms[2]


def test_duty_never_leaves_valve_limits():
    n = 6
    plants = sims.sample_population(n, seed=9)
    ctrl = segment.controller_params(gamma_paper=np.array([0.0, 0.02, 0.2, 1.0, 5.0, 0.02]), bm=117.74)
    ref = sims.steps([0.0, 1.0, 2.0], np.tile(np.array([[1.5], [-1.5], [0.2]]), (1, n)))
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 3.0, full_rate=True)
    assert trace.duty.min() >= 20.0 and trace.duty.max() <= 80.0
    assert trace.duty_saturated.max() > 0.1  # the limits were actually reached
    assert np.all(np.isfinite(trace.theta))


def test_theta_diverges_when_the_actuator_cannot_follow_a_high_bm():
    weak = sims.plant_params(moment_limit=np.array([18.0, 18.0]), a1=4221.8)
    ctrl = segment.controller_params(gamma_paper=0.02, bm=np.array([117.74, 80.0]), theta_max=10.0)
    trace = sims.rollout(segment.mrac(), ctrl, weak, sims.sine(30.0, 0.25), 30.0)
    assert trace.theta_range[0, 1] >= 9.9  # ran to its guard bound
    assert trace.theta_range[1, 1] < 5.0
    assert np.all(np.isfinite(trace.theta))


def test_runs_are_deterministic_for_a_seed():
    plants, ctrl, ref = setup(4)
    a = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 1.0, seed=3)
    b = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 1.0, seed=3)
    c = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 1.0, seed=4)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)


def test_rollout_runs_in_float32_under_jax_enable_x64():
    plants, ctrl, ref = setup(4)
    a = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 0.5, seed=3)
    with jax.enable_x64(True):  # system identification users often switch x64 on globally
        plants64 = jax.tree.map(lambda leaf: np.asarray(leaf, np.float64), plants)
        b = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants64, ref, 0.5, seed=3)
    assert b.x.dtype == np.float32
    np.testing.assert_array_equal(a.x, b.x)


def test_chunked_run_equals_single_chunk():
    plants, ctrl, ref = setup(3)
    seen = []
    a = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 2.0, chunk_s=0.3,
                     progress=lambda d, t: seen.append(d))
    b = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 2.0)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.x.shape == (3, 80) and seen[-1] == pytest.approx(2.0) and len(seen) > 3


def test_exactly_the_requested_duration_is_simulated():
    plants, ctrl, ref = setup(2, duration=1.2)
    c = segment.inverse_dynamics_mrac()
    whole = sims.rollout(c, ctrl, plants, ref, 1.0)
    chunked = sims.rollout(c, ctrl, plants, ref, 1.0, chunk_s=0.3)  # 0.3 + 0.3 + 0.3 + 0.1
    np.testing.assert_array_equal(chunked.final_x, whole.final_x)
    np.testing.assert_array_equal(chunked.x, whole.x)
    odd = sims.rollout(c, ctrl, plants, ref, 1.01, full_rate=True)
    assert odd.n_ticks == 1010 and odd.x.shape == (2, 1010)
    partial = sims.rollout(c, ctrl, plants, ref, 1.01)  # 40 whole blocks and one of 10 ticks
    assert partial.x.shape == (2, 41)
    np.testing.assert_allclose(partial.final_x, odd.final_x, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(partial.x, odd.x[:, ::25], rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="shorter than one tick"):
        sims.rollout(c, ctrl, plants, ref, 0.0004)


def test_recording_is_decimated():
    plants, ctrl, ref = setup(2)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 3.0)
    assert trace.record_every == 25 and trace.x.shape == (2, 120)
    np.testing.assert_allclose(np.diff(trace.t), 0.025)
    full = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 0.5, full_rate=True)
    assert full.x.shape == (2, 500)


def test_inverse_dynamics_open_loop_equals_mrac_with_zero_gamma():
    plants, _, ref = setup(2)
    ctrl = segment.controller_params(gamma_paper=0.0, bm=100.0)
    ctrl = jax.tree.map(lambda a: jnp.broadcast_to(a, (2,)), ctrl)
    a = sims.rollout(segment.inverse_dynamics(), ctrl, plants, ref, 2.0)
    b = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 2.0)
    np.testing.assert_array_equal(a.x, b.x)
    assert np.all(a.theta == 1.0)


def test_no_recompilation_when_gamma_plant_or_amplitude_change():
    plants, ctrl, ref = setup(8)
    controller = segment.inverse_dynamics_mrac()
    sims.rollout(controller, ctrl, plants, ref, 1.0)
    # Build the changed inputs first: eager array arithmetic compiles small kernels of its own.
    faster = ctrl._replace(gamma=ctrl.gamma * 3.0, model=ctrl.model._replace(bm=ctrl.model.bm * 0.8))
    others = sims.sample_population(8, seed=99)
    stiffer = plants._replace(a1=plants.a1 * 1.1)
    smaller = ref._replace(knots=ref.knots * 0.5, limit=ref.limit * 0.5)
    with CompileCounter() as counter:
        sims.rollout(controller, faster, plants, ref, 1.0)
        sims.rollout(controller, ctrl, others, ref, 1.0)
        sims.rollout(controller, ctrl, stiffer, ref, 1.0, seed=5)
        sims.rollout(controller, ctrl, plants, smaller, 1.0)
    assert counter.count == 0
    with CompileCounter() as counter:
        sims.rollout(controller, ctrl, plants, ref, 1.0, pwm="switched")  # a structural change does compile
    assert counter.count > 0


def test_runs_of_other_lengths_reuse_the_compiled_chunk():
    plants, ctrl, ref = setup(8)
    controller = segment.inverse_dynamics_mrac()
    sims.rollout(controller, ctrl, plants, ref, 1.0)  # 40 blocks of 25 ticks: a program of 256 for 8 actuators
    for duration, samples in ((1.3, 52), (1.013, 41)):  # 52 blocks; 40 and a last one of 13 ticks
        with CompileCounter() as counter:
            trace = sims.rollout(controller, ctrl, plants, ref, duration)
        # the metrics of a new length at most (unless another test compiled them): the chunk program is reused
        assert counter.names in (["jit(_metrics)"], []), counter.names
        assert trace.n_ticks == round(duration * 1000) and trace.x.shape == (8, samples)


def test_small_batches_run_padded_to_a_power_of_two_and_share_their_programs():
    plants, ctrl, ref = setup(4)
    # The first 3 of these 4 actuators (parameters (N,), the reference's batch on its last axis).
    plants3, ctrl3 = (jax.tree.map(lambda a: a[:3] if np.ndim(a) == 1 else a, tree) for tree in (plants, ctrl))
    ref3 = jax.tree.map(lambda a: a[..., :3] if np.ndim(a) else a, ref)
    controller = segment.inverse_dynamics_mrac()
    four = sims.rollout(controller, ctrl, plants, ref, 1.0)
    with CompileCounter() as counter:  # 3 actuators run padded to 4 (the last repeated)
        small = sims.rollout(controller, ctrl3, plants3, ref3, 1.0)
    # The metrics of its 3 actuators at most (another test in this process may have compiled
    # them already): the loop's programs are those of 4.
    assert counter.names in (["jit(_metrics)"], []), counter.names
    assert small.x.shape == (3, 40) and small.theta_range.shape == (3, 2)
    for field in ("x", "x_m", "duty", "rms_model_error", "theta_range", "final_x"):  # bit for bit
        np.testing.assert_array_equal(getattr(small, field), getattr(four, field)[:3], err_msg=field)
    assert sims.internal.padded_size(3, 1) == 4 and sims.internal.padded_size(64, 2) == 64
    assert sims.internal.padded_size(65, 1) == 65 and sims.internal.padded_size(601, 2) == 602


def test_chunk_plan_covers_every_tick_with_one_capacity():
    assert [sims.internal.chunk_capacity(b) for b in (1, 3, 40, 64, 65, 256, 257, 1200)] == [
        1, 4, 64, 64, 128, 256, 512, 1280]
    assert sims.internal.chunk_plan(4013, 25, 161) == [(161, 13)]
    assert sims.internal.chunk_plan(3300, 25, 40) == [(40, 25), (40, 25), (40, 25), (12, 25)]
    assert sims.internal.chunk_plan(1005, 25, 20) == [(20, 25), (20, 25), (1, 5)]
    for n_ticks, every, chunk in ((4013, 25, 161), (3300, 25, 40), (1005, 25, 20), (7, 1, 3)):
        plan = sims.internal.chunk_plan(n_ticks, every, chunk)
        assert sum(every * (b - 1) + last for b, last in plan) == n_ticks
        assert all(b <= chunk for b, _ in plan)
    assert sims.internal.plan_capacity([(161, 13)]) == 256  # one chunk: rounded up
    # ... to at least 2^16 cells for a small population (its short runs share one program)
    assert [sims.internal.plan_capacity([(40, 25)], n) for n in (8, 1000, 8192, 100_000)] == [256, 64, 64, 64]
    assert [sims.internal.plan_capacity([(3, 25)], n) for n in (8, 1000, 8192, 100_000)] == [256, 64, 8, 4]
    assert sims.internal.plan_capacity([(40, 25), (40, 25), (12, 25)]) == 40  # several: their size


def test_numpy_baseline_matches_rollout():
    plants, ctrl, ref = setup(6, gamma=0.01, duration=1.5)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 1.5, seed=5)
    out = numpy_baseline.simulate(ctrl, plants, ref, 1500, np.asarray(noise_seeds(jnp.uint32(5), 6)))
    for key in ("x", "x_m", "theta", "duty"):
        np.testing.assert_allclose(getattr(trace, key), out[key], atol=2e-3 if key == "duty" else 2e-4)


def test_rollout_rejects_bad_input():
    plants, ctrl, ref = setup(3)
    ctrl_id = segment.inverse_dynamics_mrac()
    with pytest.raises(ValueError, match="mismatched batch sizes"):
        sims.rollout(ctrl_id, ctrl, sims.sample_population(4), ref, 1.0)
    with pytest.raises(ValueError, match="mismatched batch sizes"):
        sims.rollout(ctrl_id, ctrl, plants, sims.knob(0, 1.0, 0.5, n=5), 1.0)
    with pytest.raises(ValueError, match="finite"):
        sims.rollout(ctrl_id, ctrl, plants, ref._replace(knots=ref.knots.at[3, 1].set(jnp.nan)), 1.0)
    with pytest.raises(ValueError, match="dt must be > 0"):
        sims.rollout(ctrl_id, ctrl._replace(dt_s=jnp.zeros(3)), plants, ref, 1.0)
    with pytest.raises(ValueError, match="gamma must be >= 0"):
        sims.rollout(ctrl_id, ctrl._replace(gamma=-ctrl.gamma - 1), plants, ref, 1.0)
    with pytest.raises(ValueError, match="duration_s must be > 0"):
        sims.rollout(ctrl_id, ctrl, plants, ref, 0.0)
    with pytest.raises(ValueError, match="pwm must be one of"):
        sims.rollout(ctrl_id, ctrl, plants, ref, 1.0, pwm="bang")
    with pytest.raises(ValueError, match="unknown reference type"):
        sims.rollout(ctrl_id, ctrl, plants, np.zeros(3), 1.0)


def test_sharded_rollout_equals_single_device():
    assert len(jax.devices()) == 2  # conftest asks XLA for two CPU devices
    plants, ctrl, ref = setup(601, gamma=0.01, duration=0.6)  # odd: the split needs padding
    one = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 0.6, seed=2, shards=1)
    two = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 0.6, seed=2, shards=2)
    assert two.x.shape == one.x.shape == (601, 24)
    for field in ("x", "x_m", "theta", "duty", "rms_model_error", "rms_reference_error", "theta_range",
                  "duty_saturated", "final_x"):  # bit for bit: the split changes no actuator's arithmetic
        np.testing.assert_array_equal(getattr(two, field), getattr(one, field), err_msg=field)
    with pytest.raises(ValueError, match="shards must be an integer"):
        sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, ref, 0.6, shards=3)


def test_step_metrics_hand_computed():
    t = np.arange(4000) * 1e-3
    target = segment.deg_to_rad(20.0)
    x = np.full(4000, target)
    x[500:600] = 1.2 * target  # a 100 ms overshoot of 20 %
    x[-100:] += segment.deg_to_rad(0.1)  # a small steady-state error over the last 0.1 s
    theta = np.linspace(0.5, 1.5, 4000)
    m = sims.step_metrics(t, x, target, theta, 1e-3)
    assert m["overshoot_pct"] == pytest.approx(20.0, rel=1e-6)
    assert 0.59 <= m["settling_time_s"] <= 0.62
    logged = np.arange(3999 - 19 * 25, 4000, 25)  # the last 20 samples of a 40 Hz log
    assert m["ss_theta"] == pytest.approx(theta[logged].mean())
    assert m["ss_error_deg"] == pytest.approx(np.mean(segment.rad_to_deg(x[logged] - target)))
    never = sims.step_metrics(t, np.zeros(4000), target, theta, 1e-3)
    assert np.isnan(never["settling_time_s"])


@pytest.mark.parametrize("kind", ["sine", "steps", "knob", "samples"])
def test_rollout_records_the_reference_where_it_evaluates_it(kind):
    # Table lookups are read inside the tick, the sine once per recording block
    # (sims._rollout._chunk); either way each recorded sample is value(t) at its tick.
    n = 3
    refs = {
        "sine": sims.sine(np.array([0.1, 0.2, 0.3]), 1.5),
        "steps": sims.steps([0.0, 0.3], np.array([[0.1, 0.2, 0.3], [-0.2, 0.0, 0.25]])),
        "knob": sims.knob(5, 1.0, 0.4, knot_dt_s=0.1, n=n),
        "samples": sims.samples(np.linspace(-0.3, 0.3, 700), 1e-3),
    }
    ref = refs[kind]
    assert type(ref).per_tick is (kind != "sine")
    plants, ctrl, _ = setup(n)
    controller = segment.mrac() if kind == "sine" else segment.inverse_dynamics_mrac()
    trace = sims.rollout(controller, ctrl, plants, ref, 1.0, record_hz=200.0)
    expected = np.asarray(sims.batch_reference(ref, n).value(jnp.asarray(trace.t, jnp.float32)))
    np.testing.assert_allclose(trace.reference, expected.T, rtol=0, atol=1e-6)
