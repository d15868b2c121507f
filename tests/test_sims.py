"""Plants, populations, their random draws, references and the node's simulated hardware
(the batched rollouts: tests/test_rollout.py)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import sims
from sims._random import draw, split_draws  # the population's draws, one program against one each
from sims.internal import numpy_baseline
from tests.helpers import CompileCounter


def quiet(plants, **kw):
    return plants._replace(noise_std_rad=jnp.zeros_like(plants.noise_std_rad), **kw)


# --- plant --------------------------------------------------------------------------

@functools.partial(jax.jit, static_argnames="n_ticks")
def _settle(model, duty, n_ticks):
    def tick(state, n):
        return sims.plant_step(model, state, duty, n), None

    state, _ = jax.lax.scan(tick, sims.plant_init(model, 1), jnp.arange(n_ticks))
    return state.x


def settled_angle(model, duty, n_ticks=3000) -> float:
    """The plant's angle [rad] after ``n_ticks`` at a constant ``duty`` [%], from rest (one scan)."""
    return float(_settle(model, duty, n_ticks))


def test_plant_dc_gain_and_exact_discretization():
    model = sims.discretize(sims.plant_params(delay_s=0.0, noise_std_rad=0.0), 1e-3)
    # b u / a1 with u = 65 - 50: a1 is the stiffness (errata section 1)
    assert settled_angle(model, 65.0) == pytest.approx(segment.B_IDENTIFIED * 15.0 / segment.A1_IDENTIFIED, rel=2e-3)


def test_discretize_on_host_is_the_exact_discretization_rounded_to_float32():
    plants = sims.sample_population(500, seed=4)._replace(delay_s=jnp.linspace(0.0, 0.1265, 500))
    traced, host = sims.discretize(plants, 1e-3), sims.discretize_on_host(plants, 1e-3)
    np.testing.assert_array_equal(host.delay_ticks, traced.delay_ticks)  # the same dead time, tick for tick
    a1, a2, b = (np.asarray(v, np.float64) for v in (plants.a1, plants.a2, plants.b))
    exact = numpy_baseline.discretize(a1, a2, b, np.float64(np.float32(1e-3)))  # SciPy's expm, float64
    for name, reference in zip(("phi", "gam"), exact, strict=True):
        got, got_traced = np.asarray(getattr(host, name)), np.asarray(getattr(traced, name))
        assert got.dtype == got_traced.dtype == np.float32 and got.shape == got_traced.shape == reference.shape
        # within float32's half unit: the host's are the exact values rounded once ...
        np.testing.assert_allclose(got, reference, rtol=6e-8, atol=0, err_msg=name)
        # ... where a float32 matrix exponential is off by up to 2.4e-4 (Gamma_x, about b dt^2 / 2)
        np.testing.assert_allclose(got_traced, reference, rtol=5e-4, atol=0, err_msg=name)
    np.testing.assert_allclose(np.asarray(host.drift_alpha), np.asarray(traced.drift_alpha), rtol=1e-6)


def test_dead_time_is_exact_in_ticks():
    p = sims.plant_params(delay_s=0.037, noise_std_rad=0.0)
    model = sims.discretize(p, 1e-3)
    state = sims.plant_init(model, 1)
    xs = []
    for tick in range(60):
        state = sims.plant_step(model, state, 80.0 if tick == 0 else 50.0, tick)
        xs.append(float(state.x))
    moved = np.nonzero(np.abs(xs) > 0)[0]
    assert moved[0] == 37  # the input of tick 0 acts during tick 37


def test_delay_line_per_actuator():
    line = jnp.zeros((sims.DELAY_LINE_LEN, 3))
    delays = jnp.array([0, 5, 127])
    outs = []
    for tick in range(200):
        out, line = sims.delay(line, jnp.full(3, float(tick + 1)), delays, tick)
        outs.append(np.asarray(out))
    outs = np.array(outs)
    ticks = np.arange(200)
    for j, d in enumerate([0, 5, 127]):
        expected = np.where(ticks >= d, ticks - d + 1, 0.0)
        np.testing.assert_array_equal(outs[:, j], expected)


def test_switched_pwm_has_the_averaged_mean_and_ripple():
    dt, hz = 1e-3, 60.0
    for duty in (20.0, 35.0, 50.0, 80.0):
        ticks = np.arange(3000)  # 3 s = 180 whole PWM periods
        u = np.asarray(sims.valve_input(jnp.full(3000, duty), ticks * dt, hz, dt, True))
        assert u.mean() == pytest.approx(duty - 50.0, abs=1e-3)
        assert u.min() >= -50.0 - 1e-4 and u.max() <= 50.0 + 1e-4
        if duty not in (0.0, 100.0):
            assert u.std() > 5.0  # the ripple is there
    assert float(sims.valve_input(65.0, 0.0, hz, dt, False)) == 15.0


def test_chamber_asymmetry_and_bias():
    p = sims.plant_params(delay_s=0.0, noise_std_rad=0.0, gain_neg=0.5, bias_duty=0.0)
    model = sims.discretize(p, 1e-3)
    finals = [settled_angle(model, duty) for duty in (60.0, 40.0)]
    assert finals[1] == pytest.approx(-0.5 * finals[0], rel=1e-3)
    biased = sims.discretize(sims.plant_params(delay_s=0.0, bias_duty=-2.0), 1e-3)
    assert settled_angle(biased, 50.0) < -0.05  # not at rest at 50 % duty


def test_soft_limit_is_linear_below_knee_and_bounded():
    u = jnp.linspace(-200, 200, 4001)
    out = np.asarray(sims.soft_limit(u, 30.0))
    inside = np.abs(np.asarray(u)) <= 24.0
    np.testing.assert_allclose(out[inside], np.asarray(u)[inside], rtol=0, atol=1e-5)
    assert np.all(np.abs(out) < 30.0) and np.all(np.diff(out) >= -1e-6)
    np.testing.assert_allclose(np.asarray(sims.soft_limit(-u, 30.0)), -out, atol=1e-6)  # odd
    slope = jax.grad(lambda v: sims.soft_limit(v, 30.0))
    assert float(slope(24.0 - 1e-3)) == pytest.approx(1.0) and float(slope(24.0 + 1e-3)) == pytest.approx(1.0, abs=1e-3)


def test_valve_inverse_gives_the_duty_whose_chambers_deliver_a_moment():
    """sims.valve_inverse is the plant chain's inverse: the duty it gives, through
    sims.plant_actuate (chamber asymmetry, bias, moment limit; no dead time, no drift), delivers
    the moment asked, on either side, inside and beyond the knee; a moment beyond the limit gets
    a duty past the clamp (the most the valves give)."""
    drawn = sims.sample_population(64, seed=3)
    params = drawn._replace(delay_s=jnp.zeros(64), drift_gain=jnp.ones(64))
    limit = np.asarray(params.moment_limit, float)
    model = sims.discretize(params, 1e-3)
    state = sims.plant_init(model, jnp.zeros(64, jnp.uint32))
    for fraction in (-0.97, -0.85, -0.5, -0.01, 0.0, 0.3, 0.79, 0.9, 0.97):
        moment = fraction * limit
        duty = segment.DUTY_CENTER + sims.valve_inverse(params, moment)
        assert np.all((duty > segment.DUTY_MIN - 200) & np.isfinite(duty))
        inside = (duty >= segment.DUTY_MIN) & (duty <= segment.DUTY_MAX)
        if abs(fraction) == 0.85:  # past the knee (0.8 of the limit) and still within the clamp for many
            assert inside.sum() >= 10
        got = np.asarray(sims.plant_actuate(model, state, jnp.asarray(duty, jnp.float32), 0)[0], float)
        np.testing.assert_allclose(got[inside], moment[inside], atol=2e-3 * limit.max())
    beyond = sims.valve_inverse(params, 1.2 * limit)
    assert np.all(beyond > segment.DUTY_MAX - segment.DUTY_CENTER)
    assert np.all(sims.valve_inverse(params, -1.2 * limit) < segment.DUTY_MIN - segment.DUTY_CENTER)


def test_sensor_noise_is_unit_variance_and_deterministic():
    seeds = jnp.asarray(np.arange(4096, dtype=np.uint32))
    n = np.asarray(jax.vmap(lambda k: sims.sensor_noise(seeds, k))(jnp.arange(100)))
    assert abs(n.mean()) < 0.01 and n.std() == pytest.approx(1.0, abs=0.01)
    np.testing.assert_array_equal(n[3], np.asarray(sims.sensor_noise(seeds, 3)))
    np.testing.assert_allclose(n[7], numpy_baseline.sensor_noise(np.arange(4096, dtype=np.uint32), 7), atol=1e-6)


# --- populations --------------------------------------------------------------------

def test_population_is_reproducible_and_heterogeneous():
    a, b, c = sims.sample_population(256, seed=4), sims.sample_population(256, seed=4), sims.sample_population(256, 5)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(np.asarray(fa), np.asarray(fb))
    assert not np.array_equal(np.asarray(a.a1), np.asarray(c.a1))
    assert np.median(np.asarray(a.a1)) == pytest.approx(segment.A1_IDENTIFIED, rel=0.05)
    delays = np.asarray(a.delay_s)
    assert delays.min() >= 0.02 and delays.max() <= 0.08 and np.ptp(delays) > 0.04
    assert np.ptp(np.asarray(a.gain_neg) / np.asarray(a.gain_pos)) > 0.2


def test_named_actuators_are_distinct_and_unknown_names_rejected():
    named = sims.named_actuators(["1", "2", "3"])
    assert len({float(v) for v in named.a1}) == 3
    assert float(named.gain_neg[2]) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="unknown actuator '4'"):
        sims.named_actuators(["1", "4"])


@pytest.mark.parametrize("kwargs, message", [
    (dict(a1=-1.0), "a1 must be > 0"),
    (dict(delay_s=0.5), "delay_s must lie in"),
    (dict(noise_std_rad=float("nan")), "must be finite"),
    (dict(stiffness=1.0), "unknown plant parameter"),
])
def test_plant_params_reject_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        sims.plant_params(**kwargs)


# --- references ---------------------------------------------------------------------

def test_references_values():
    # evaluated as a rollout does, inside one compiled program (eagerly, each of a
    # reference's operations compiles its own small program for every shape)
    value = jax.jit(lambda ref, t: ref.value(t))
    t = jnp.array([0.0, 0.25, 1.0])
    np.testing.assert_allclose(np.asarray(value(sims.sine(2.0, 1.0), t)), [0.0, 2.0, 0.0], atol=1e-5)
    st = sims.steps([0.5, 1.0], [3.0, -1.0])
    np.testing.assert_allclose(np.asarray(value(st, jnp.array([0.0, 0.5, 0.9, 1.0, 5.0]))), [0, 3, 3, -1, -1])
    kn = sims.knob(1, 5.0, 0.5)
    vals = np.asarray(value(kn, jnp.linspace(0, 5, 501)))
    assert np.all(np.abs(vals) <= 0.5) and vals[0] == 0.0 and np.ptp(vals) > 0.2
    knots = jnp.array([0.4 * 5, 100.0])
    through, held = np.asarray(value(kn, knots))
    np.testing.assert_allclose(through, float(kn.knots[5 + 1]), atol=1e-6)  # passes through knots
    np.testing.assert_allclose(held, float(kn.knots[-1]), atol=1e-6)  # holds the last knot
    last = (kn.knots.shape[0] - 4) * 0.4  # the time of the last real knot
    after = np.asarray(value(kn, jnp.linspace(last, last + 2.0, 41)))
    np.testing.assert_allclose(after, float(kn.knots[-1]), atol=1e-6)  # no bump past the end
    times = jnp.linspace(0, 6, 97)
    np.testing.assert_allclose(np.asarray(value(kn, times)), [float(value(kn, t)) for t in times], atol=1e-6)
    sm = sims.samples([1.0, 2.0, 3.0], 0.1)
    np.testing.assert_allclose(np.asarray(value(sm, jnp.array([0.0, 0.1, 0.15, 9.0]))), [1, 2, 2, 3])


def test_reference_rejects_nan_and_bad_shapes():
    with pytest.raises(ValueError, match="finite"):
        sims.samples([0.0, float("nan")], 1e-3)
    with pytest.raises(ValueError, match="finite"):
        sims.sine(float("nan"), 1.0)
    with pytest.raises(ValueError, match="ascending"):
        sims.steps([1.0, 0.5], [1.0, 2.0])
    with pytest.raises(ValueError, match="freq_hz must be > 0"):
        sims.sine(1.0, 0.0)


# --- random draws -------------------------------------------------------------------

def test_random_draws_are_the_shapes_own_values_and_share_their_programs():

    key = jax.random.key(11)
    for shape in ((1,), (7,), (300,), (53, 17), (70_001,)):
        for sampler, kwargs in ((jax.random.normal, {}), (jax.random.uniform, dict(minval=0.2, maxval=0.9))):
            np.testing.assert_array_equal(draw(sampler, key, shape, **kwargs), np.asarray(sampler(key, shape, **kwargs)))
    sims.sample_population(3, seed=1)
    sims.knob(1, 2.0, 10.0, n=90)  # 8 knots x 90: a draw of 1024
    with CompileCounter() as counter:  # other sizes, seeds and lengths reuse the draws' programs
        for n in (5, 64, 200):
            sims.sample_population(n, seed=n)  # draws of 256
        for seed, duration, n in ((2, 3.0, 50), (3, 4.0, 60), (4, 2.0, 80)):  # 550, 780 and 640 values
            sims.knob(seed, duration, 10.0, n=n)
    assert counter.count == 0


def test_split_draws_are_the_draws_of_the_split_keys_in_one_program():

    key = jax.random.key(5)
    kinds = ("normal", (0.02, 0.08), "normal", (-3.0, 7.5))
    keys = jax.random.split(key, len(kinds))
    for size in (7, 300):  # flat lengths of 256 and 512
        got = split_draws(key, size, kinds)
        for i, kind in enumerate(kinds):
            want = (draw(jax.random.normal, keys[i], (size,)) if kind == "normal" else
                    draw(jax.random.uniform, keys[i], (size,), minval=kind[0], maxval=kind[1]))
            np.testing.assert_array_equal(got[i], want)
    with CompileCounter() as counter:  # other bounds and sizes of the same flat length: no new program
        split_draws(key, 200, ("normal", (1.0, 2.0), "normal", (0.0, 0.1)))
    assert counter.count == 0


# --- the node's simulated hardware --------------------------------------------------

def test_simulated_hardware_reads_the_noise_of_each_tick_across_its_noise_blocks():
    """The node's plant draws sensor noise a block of ticks at a time: the same readings, bit
    for bit, as the plant's own one-tick ``measure``, across a block boundary and after a jump."""
    plants = sims.plant_params(a1=np.array([4221.8, 4750.0, 3900.0]), a2=np.array([476.49, 520.0, 450.0]),
                               b=np.array([117.74, 122.0, 108.0]), noise_std_rad=float(np.deg2rad(0.2)))
    hardware = sims.SimulatedHardware(plants, 0.001, seed=7)
    block = hardware.noise_block_ticks
    for tick in (*range(block - 3, block + 3), 5 * block + 17):
        got = hardware.read_sensor(tick)
        np.testing.assert_array_equal(got, hardware.plant.measure(tick), err_msg=str(tick))
        hardware.write_duty(tick, np.full(3, 60.0, np.float32))
    assert np.all(hardware.x != 0.0)  # the plant moved: x(n) plus its noise, not the noise alone
