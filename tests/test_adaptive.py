"""The adaptive law family (segment._adaptive): each law does what its docstring claims, on a
simulated actuator, and the paper's MIT rule is the family with its extra gains at 0."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import sims
import tentacle


@functools.partial(jax.jit, static_argnames=("controller", "n_ticks"))
def _run(controller, ctrl, plant, u_c, u_ff, *, n_ticks):
    """One actuator on a u_c signal ``(n_ticks,)``: the controller's step and the plant's, every
    tick recorded (duty, theta, theta_neg, theta_bias, x, x_m)."""
    model = sims.discretize(plant, ctrl.dt_s)

    def body(carry, inputs):
        c, p = carry
        tick, r, ff = inputs
        y = sims.measure(model, p, tick)
        out, c = controller.step(ctrl, c, segment.SegmentObs(r, y, ff))
        signals = (out.duty, c.theta, c.adaptive.theta_neg, c.adaptive.theta_bias, p.x, out.x_m)
        return (c, sims.plant_step(model, p, out.duty, tick)), signals

    init = (controller.init(ctrl), sims.plant_init(model, jnp.uint32(3)))
    ticks = jnp.arange(n_ticks, dtype=jnp.int32)
    return jax.lax.scan(body, init, (ticks, u_c, u_ff))[1]


def _actuator(name="3", **changes):
    plant = jax.tree.map(lambda a: jnp.asarray(a)[0], sims.named_actuators([name]))
    return plant._replace(**{k: jnp.float32(v) for k, v in changes.items()})


def _sine_uc(n_ticks, amplitude=20.0, freq_hz=0.5):
    t = np.arange(n_ticks) * 1e-3
    return jnp.asarray(amplitude * np.sin(2 * np.pi * freq_hz * t), jnp.float32)


def test_with_every_extra_gain_at_zero_the_family_is_the_papers_mit_rule():
    """Bit for bit per update (NumPy, as the segment node runs it, and one jitted JAX update);
    over a 6 s closed loop in one XLA program to float32 rounding (the two programs fuse the
    unchanged reference model differently: 1 ulp of duty seen)."""
    rng = np.random.default_rng(1)
    n = 10000
    theta = rng.uniform(0.5, 2.0, n).astype(np.float32)
    x, x_m, v_m, u_c = (rng.normal(0.0, s, n).astype(np.float32) for s in (0.3, 0.3, 3.0, 10.0))
    x[::97] = np.nan  # sensor faults
    f32 = np.float32
    paper = segment.mit_rule_update(theta, x, x_m, f32(16.4), f32(1e-3), f32(0.0), f32(10.0))
    gains = segment.controller_params().gains
    state = segment.AdaptiveState(theta, *(np.zeros(n, np.float32) for _ in range(3)))
    kw = dict(gamma=f32(16.4), theta_init=f32(1.0), theta_min=f32(0.0), theta_max=f32(10.0), a2m=f32(460.0),
              dt=f32(1e-3))
    for xp in (np, jnp):
        args = [xp.asarray(a) for a in (x, x_m, v_m, u_c)]
        update = jax.jit(lambda *a: segment.adaptive_update(*a, **kw)) if xp is jnp else functools.partial(
            segment.adaptive_update, **kw)
        family, new = update(xp.asarray(theta), jax.tree.map(xp.asarray, state), gains, *args)
        np.testing.assert_array_equal(np.asarray(family), paper)
        np.testing.assert_array_equal(np.asarray(new.theta_neg), paper)
        duty = segment.adaptive_duty(xp.asarray(u_c), family, new, xp.zeros(n), f32(50.0), f32(20.0), f32(80.0))
        np.testing.assert_array_equal(np.asarray(duty), segment.mrac_duty(u_c, paper))
    ticks = 6000
    ctrl = segment.controller_params(gamma_paper=0.02, bm=80.0)
    loop_paper = _run(segment.mrac(), ctrl, _actuator(), _sine_uc(ticks), jnp.zeros(ticks), n_ticks=ticks)
    loop_family = _run(segment.adaptive_mrac(), ctrl, _actuator(), _sine_uc(ticks), jnp.zeros(ticks), n_ticks=ticks)
    for a, b in zip(loop_paper[:2], loop_family[:2]):  # duty, theta
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    assert float(np.abs(np.asarray(loop_family[3])).max()) == 0.0  # no bias


def test_the_bias_term_removes_an_offset_at_rest_which_the_mit_rule_cannot():
    """Hold u_c = 0 (x_m = 0) on an actuator with a 3 % duty bias: the MIT update ~ x_m vanishes,
    so the offset stays; theta0 adapts to cancel it (Sec. VII's named flaw)."""
    n = 8000
    plant = _actuator(bias_duty=3.0, noise_std_rad=0.0)
    zeros = jnp.zeros(n, jnp.float32)
    mit = _run(segment.adaptive_mrac(), segment.controller_params(gamma_paper=0.02), plant, zeros, zeros, n_ticks=n)
    bias = _run(segment.adaptive_mrac(), segment.controller_params(gamma_paper=0.02, law="mit-bias"), plant, zeros,
                zeros, n_ticks=n)
    offset_mit = abs(float(np.asarray(mit[4])[-500:].mean()))
    offset_bias = abs(float(np.asarray(bias[4])[-500:].mean()))
    assert offset_mit > np.radians(1.0), offset_mit  # b * 3 / a1: about 4.6 deg
    assert offset_bias < 0.1 * offset_mit, (offset_bias, offset_mit)
    assert float(np.asarray(bias[3])[-1]) < -2.0  # theta0 opposes the bias (through the chamber's gain)


def test_split_gains_learn_each_chambers_strength():
    """Actuator 3's negative chamber is 20 % weaker: with split gains the weaker side's gain settles
    clearly above the other's (the MIT rule's fixed point also depends on the dead time and the
    model mismatch, so the ratio exceeds the chambers' 1.25)."""
    n = 30000
    ctrl = segment.controller_params(gamma_paper=0.02, bm=80.0, law="split")
    out = _run(segment.adaptive_mrac(), ctrl, _actuator(bias_duty=0.0), _sine_uc(n), jnp.zeros(n, jnp.float32),
               n_ticks=n)
    theta_pos, theta_neg = float(np.asarray(out[1])[-1]), float(np.asarray(out[2])[-1])
    assert theta_neg / theta_pos > 1.25, (theta_pos, theta_neg)


def test_sigma_modification_keeps_theta_bounded_when_the_actuator_cannot_follow():
    """A u_c beyond the moment limit: x never reaches x_m, and the MIT rule winds theta up to its
    guard; the sigma leakage holds it where the increment gamma e x_m balances sigma (theta - 1),
    steady and well below."""
    n = 20000
    plant = _actuator(moment_limit=10.0)
    u_c = jnp.full(n, 25.0, jnp.float32)
    zeros = jnp.zeros(n, jnp.float32)
    mit = _run(segment.adaptive_mrac(), segment.controller_params(gamma_paper=0.02, bm=100.0), plant, u_c, zeros,
               n_ticks=n)
    sigma = _run(segment.adaptive_mrac(), segment.controller_params(gamma_paper=0.02, bm=100.0, law="sigma",
                                                                      sigma=20.0), plant, u_c, zeros, n_ticks=n)
    assert float(np.asarray(mit[1])[-1]) == pytest.approx(10.0)  # at theta_max
    held = np.asarray(sigma[1])
    assert held.max() < 5.0 and np.ptp(held[-5000:]) < 0.05, (held.max(), np.ptp(held[-5000:]))


def test_the_normalized_rule_swings_less_within_a_cycle_at_a_high_gain():
    """Fig. 4's over-fitting: at the paper's gamma 0.02 theta swings within each 0.5 Hz cycle; the
    normalized increment (divided by 1 + 4 x_m^2) swings less, at the same tracking."""
    n = 12000
    u_c = _sine_uc(n, amplitude=25.0)
    zeros = jnp.zeros(n, jnp.float32)
    mit = _run(segment.adaptive_mrac(), segment.controller_params(gamma_paper=0.02, bm=80.0), _actuator(), u_c, zeros,
               n_ticks=n)
    norm = _run(segment.adaptive_mrac(), segment.controller_params(gamma_paper=0.02, bm=80.0, law="normalized"),
                _actuator(), u_c, zeros, n_ticks=n)
    swing = lambda out: float(np.ptp(np.asarray(out[1])[-4000:]))  # noqa: E731  (the last two cycles)
    assert swing(norm) < 0.8 * swing(mit), (swing(norm), swing(mit))


def test_the_lyapunov_rule_adapts_theta_toward_the_matched_gain():
    """A plant with the model's a1m, a2m (the rule's assumption) and b = bm / 1.25: theta goes to 1.25."""
    n = 30000
    plant = _actuator(a1=4000.0, a2=460.0, b=64.0, bias_duty=0.0, gain_neg=1.0, drift_gain=1.0, delay_s=0.0)
    ctrl = segment.controller_params(bm=80.0, law="lyapunov", gamma_lyapunov=2.0)
    assert float(ctrl.gamma) == 0.0  # the MIT rule is off
    out = _run(segment.adaptive_mrac(), ctrl, plant, _sine_uc(n), jnp.zeros(n, jnp.float32), n_ticks=n)
    assert float(np.asarray(out[1])[-1]) == pytest.approx(1.25, rel=0.1)


def test_the_second_channel_is_added_past_the_reference_model():
    n = 200
    ctrl = segment.controller_params(gamma_paper=0.0)
    u_c = jnp.full(n, 5.0, jnp.float32)
    out = _run(segment.adaptive_mrac(), ctrl, _actuator(), u_c, jnp.full(n, 7.0, jnp.float32), n_ticks=n)
    plain = _run(segment.adaptive_mrac(), ctrl, _actuator(), u_c, jnp.zeros(n, jnp.float32), n_ticks=n)
    np.testing.assert_allclose(np.asarray(out[0]), np.asarray(plain[0]) + 7.0, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out[5]), np.asarray(plain[5]))  # x_m sees u_c only


def test_numpy_and_jax_compute_the_same_update():
    rng = np.random.default_rng(0)
    gains = segment.AdaptiveGains(*(np.float32(v) for v in (40.0, 0.3, 4.0, 0.1, 1.0, 6.0)))
    state = segment.AdaptiveState(*(rng.normal(size=5).astype(np.float32) for _ in range(4)))
    args = [rng.normal(size=5).astype(np.float32) for _ in range(4)]
    kw = dict(gamma=np.float32(16.4), theta_init=np.float32(1.0), theta_min=np.float32(0.0),
              theta_max=np.float32(10.0), a2m=np.float32(460.0), dt=np.float32(1e-3))
    theta = rng.uniform(0.5, 2.0, 5).astype(np.float32)
    np_out = segment.adaptive_update(theta, state, gains, *args, **kw)
    jax_out = segment.adaptive_update(jnp.asarray(theta), jax.tree.map(jnp.asarray, state), gains,
                                      *map(jnp.asarray, args), **kw)
    for a, b in zip(jax.tree.leaves(np_out), jax.tree.leaves(jax_out)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    # a NaN reading adds no increment (without leakage the gains keep their values) and leaves the
    # rate filter unchanged
    args[0][2] = np.nan
    theta_new, new = segment.adaptive_update(theta, state, gains._replace(sigma=np.float32(0.0)), *args, **kw)
    assert np.isfinite(theta_new).all() and new.theta_bias[2] == state.theta_bias[2]
    assert theta_new[2] == theta[2] and new.theta_neg[2] == state.theta_neg[2]
    assert new.x_rate[2] == state.x_rate[2] and new.x_prev[2] == state.x_prev[2]


def test_the_gains_are_differentiable_through_the_loop():
    n = 2000
    u_c = _sine_uc(n)
    zeros = jnp.zeros(n, jnp.float32)
    plant = _actuator()

    def loss(log_gains):
        gains = segment.controller_params(gamma_paper=0.01, law="combined").gains
        gains = gains._replace(gamma_bias=jnp.exp(log_gains[0]), normalization=jnp.exp(log_gains[1]),
                               sigma=jnp.exp(log_gains[2]))
        ctrl = segment.controller_params(gamma_paper=0.01, law="combined")._replace(gains=gains)
        out = _run(segment.adaptive_mrac(), ctrl, plant, u_c, zeros, n_ticks=n)
        return jnp.mean((out[4] - out[5]) ** 2)

    grad = jax.grad(loss)(jnp.log(jnp.array([50.0, 4.0, 0.1])))
    assert np.isfinite(np.asarray(grad)).all() and np.all(np.asarray(grad) != 0.0), grad


def test_bad_laws_and_gains_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown law 'pid'"):
        segment.controller_params(law="pid")
    with pytest.raises(segment.ParameterError, match="gamma_bias must be >= 0"):
        segment.controller_params(law="mit-bias", gamma_bias=-1.0)
    with pytest.raises(segment.ParameterError, match="split must be 0 or 1"):
        segment.controller_params(split=0.5)
    with pytest.raises(ValueError, match="unknown law gains"):
        segment.controller_params(gamma_bais=1.0)


def test_a_description_keeps_each_segments_law_and_gains(tmp_path):
    t = tentacle.read_tentacle()
    tuned = tentacle.with_law(t, "combined", gamma_bias=np.arange(1.0, len(t.lengths_m) + 1))
    assert tuned.controller.name == "adaptive_mrac" and t.controller.name == "mrac"
    back = tentacle.read_tentacle(tentacle.write_tentacle(tuned, tmp_path / "t.toml"))
    assert back.laws == ("combined",) * len(t.lengths_m)
    for a, b in zip(jax.tree.leaves(back.controllers.gains), jax.tree.leaves(tuned.controllers.gains)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    text = (tmp_path / "t.toml").read_text().replace('law = "combined"', 'law = "pid"', 1)
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(tentacle.DescriptionError, match="segment 0: controller.law: must be one of"):
        tentacle.read_tentacle(tmp_path / "bad.toml")
    (tmp_path / "bad.toml").write_text(text.replace('law = "pid"', 'law = "mit", split = 2.0', 1))
    with pytest.raises(tentacle.DescriptionError, match="split"):
        tentacle.read_tentacle(tmp_path / "bad.toml")
