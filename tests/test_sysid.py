"""System identification (segment.sysid, segment._design, segment._model)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import sims
from segment import TraceError, sysid
from tests.helpers import NOISE_LOW, CompileCounter, linear_plants, step_series

# ------------------------------------------------------------------------------ model (eq. 1-3)

def test_step_response_eq2_equals_zoh_simulation_of_eq1():
    a1, a2, b, u = 4221.8, 476.4912, 117.74, 30.0
    with jax.enable_x64(True):
        tau1, tau2 = (float(v) for v in segment.time_constants(jnp.float64(a1), a2))
        assert tau1 == pytest.approx(0.11073, abs=1e-5) and tau2 == pytest.approx(0.002139, abs=2e-6)  # errata 1
        phi, gam = segment.zoh_matrices(jnp.float64(a1), a2, b, 1e-3)
        x, v, xs = 0.0, 0.0, []
        for _ in range(400):
            xs.append(x)
            x, v = float(phi[0] * x + phi[1] * v + gam[0] * u), float(phi[2] * x + phi[3] * v + gam[1] * u)
        c0 = b * u / a1
        eq2 = np.asarray(segment.step_response(jnp.arange(400) * 1e-3, tau1, tau2, c0))
    np.testing.assert_allclose(eq2, xs, rtol=1e-9, atol=1e-12)
    assert c0 == pytest.approx(0.8366, abs=1e-4)  # the paper's C0
    c1, c2 = segment.step_coefficients(0.1107, 0.0021, 0.8366)
    assert float(c1) == pytest.approx(-0.8526, abs=1e-3) and float(c2) == pytest.approx(0.0162, abs=1e-3)
    a1_, a2_, b_ = segment.params_from_time_constants(tau1, tau2, c0, u)
    assert (a1_, a2_, b_) == pytest.approx((a1, a2, b), rel=1e-9)


def test_step_response_custom_jvp_matches_finite_differences():
    with jax.enable_x64(True):
        args = (jnp.array([-0.01, 0.001, 0.004, 0.05, 0.3]), 0.11, 0.0021, 0.8)
        for k in range(4):
            def f(p, k=k):
                a = list(args)
                a[k] = a[k] + p
                return segment.step_response(*a)
            auto = jax.jvp(f, (0.0,), (1.0,))[1]
            h = 1e-7
            np.testing.assert_allclose(auto, (f(h) - f(-h)) / (2 * h), rtol=1e-5, atol=1e-6)


def test_levenberg_marquardt_solves_a_known_problem():
    t = jnp.linspace(0.0, 1.0, 50)
    y = 2.0 * jnp.exp(-3.0 * t)
    res = segment.levenberg_marquardt(lambda z: z[0] * jnp.exp(-z[1] * t) - y, jnp.array([1.0, 1.0]))
    assert bool(res.converged)
    np.testing.assert_allclose(res.z, [2.0, 3.0], rtol=1e-5)
    # J^T J at the optimum comes with it (the least-squares fit's covariance reads it)
    jac = jnp.stack([jnp.exp(-res.z[1] * t), -res.z[0] * t * jnp.exp(-res.z[1] * t)], 1)
    np.testing.assert_allclose(res.jtj, jac.T @ jac, rtol=1e-5)


def test_the_covariance_from_the_solvers_normal_equations_is_the_relinearized_one():
    """A least-squares fit's covariance takes J^T J from the solver's last iteration, not from
    a second linearization at the optimum: the same standard errors."""
    from segment.sysid import _fit  # the uncertainty from a given J^T J, beside the relinearized one

    plants = linear_plants(noise_std_rad=NOISE_LOW)
    groups = [[s] for s in step_series(plants, seed=3, level=30.0)]
    padded = sysid.pad_series(groups)
    variant = sysid.Variant(False, True)
    model = sysid.get_model("output-error")
    with jax.enable_x64(True):
        start = model.prepare(groups, padded, variant)
        n_eff, delta = padded.mask.sum((1, 2)), np.zeros(len(groups))
        solution = sysid.least_squares(start.z0, start.data, model, variant, 100)
        given = _fit._uncertainty(solution.z, start.data, n_eff, delta, model, variant, solution.jtj)
        relinearized = _fit._uncertainty(solution.z, start.data, n_eff, delta, model, variant)
    assert solution.converged.all()
    for a, b in zip(given, relinearized):
        np.testing.assert_allclose(a, b, rtol=1e-9)


@pytest.mark.parametrize("asymmetric", [False, True])
@pytest.mark.parametrize("delay", [False, True])
def test_step_closed_form_normal_equations_match_the_forward_mode_jacobian(asymmetric, delay):

    plants = linear_plants(noise_std_rad=NOISE_LOW)
    up = step_series(plants, seed=3, level=30.0)
    down = [s._replace(experiment=1, t=s.t[:1777], u=s.u[:1777], x=s.x[:1777])  # a shorter second experiment
            for s in step_series(plants, seed=4, level=-20.0)]
    groups = [[a, b] for a, b in zip(up, down)]
    batch = sysid.pad_series(groups)
    z0, step_time, step_size = sysid.step_initial_point([[segment.step_features(s) for s in g] for g in groups],
                                                        asymmetric)
    variant = sysid.Variant(asymmetric, delay)

    @jax.jit
    def both(z, one):  # (forward-mode reference, closed form), compiled once for every segment
        residual = functools.partial(sysid.STEP.residual, data=one, variant=variant)
        return sysid.residual_normal_equations(residual, z), sysid.STEP.normal_equations(z, one, variant)

    with jax.enable_x64(True):
        data = jax.tree.map(jnp.asarray, sysid.StepData(batch.t, batch.x, batch.mask, step_time, step_size))
        for i in range(len(groups)):
            one = jax.tree.map(lambda a, i=i: a[i], data)
            z = jnp.asarray(z0[i]) + 0.02 * jnp.arange(z0.shape[1])  # off the optimum: r is not noise alone
            expected, got = both(z, one)
            for e, g in zip(expected, got):
                np.testing.assert_allclose(g, e, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(e))))


def test_padding_of_equal_series_is_the_general_padding_without_its_padded_part():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    # 640 samples: a padded length itself (sysid.padded_samples)
    groups = [[s, s._replace(experiment=1, u=-s.u, x=-s.x)] for s in step_series(plants, seed=6, duration=0.64)]
    fast = sysid.pad_series(groups)  # every cell of one length, none padded: the stacks are the arrays
    short = groups[0][1]._replace(t=groups[0][1].t[:-40], u=groups[0][1].u[:-40], x=groups[0][1].x[:-40])
    general = sysid.pad_series([[groups[0][0], short]] + groups[1:])  # one shorter cell: the general path
    assert fast.t.shape == general.t.shape == (3, 2, 640)
    whole = np.ones(fast.t.shape, bool)
    whole[0, 1, -40:] = False  # where the general padding differs: the short cell's tail
    for a, b in zip(fast, general):
        if a.ndim == 3:
            np.testing.assert_array_equal(a[whole], b[whole])
    np.testing.assert_array_equal(fast.dt, general.dt)
    np.testing.assert_array_equal(fast.mask, 1.0)
    np.testing.assert_array_equal(fast.t[..., 0], 0.0)


def test_vectorized_step_features_equal_one_series_at_a_time():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    series = step_series(plants, seed=5) + [s._replace(experiment=1, t=s.t[:900], u=-s.u[:900], x=-s.x[:900])
                                            for s in step_series(plants, seed=6)]
    many = segment.step_features_many(series)
    assert many == [segment.step_features(s) for s in series]
    assert len({f.step_size for f in many}) == 2 and many[0].delay > 0.02


def test_huber_loss_hand_values_and_lbfgs_ignores_an_outlier():

    # rho(0.5) = 0.125 (quadratic), rho(-3) = 1 * (3 - 0.5) = 2.5 (linear), delta = 1
    assert float(sysid.huber_loss(jnp.array([0.5, -3.0]), 1.0)) == pytest.approx(2.625)
    with jax.enable_x64(True):
        t = jnp.linspace(0.0, 1.0, 41)
        y = 2.0 * t + 1.0 + 0.01 * jnp.sin(37.0 * t)
        y = y.at[20].add(50.0)  # one wild sample
        res = sysid.minimize_huber(lambda z: z[0] * t + z[1] - y, jnp.array([0.0, 0.0]), 0.05)
        assert bool(res.converged)
        np.testing.assert_allclose(res.z, [2.0, 1.0], atol=0.02)  # least squares is off by ~1.2 in the offset
        scale = sysid.robust_scale(jnp.array([1.0, -1.0, 2.0, 100.0]), jnp.array([1.0, 1.0, 1.0, 0.0]))
        assert float(scale) == pytest.approx(1.4826)  # median |r| of the unmasked samples


# ------------------------------------------------------------------------------ recovery

@pytest.mark.parametrize("model", ["step", "output-error"])
def test_recovers_known_parameters_without_noise(model):
    plants = linear_plants()
    fits = segment.fit_segments(step_series(plants), model=model)
    for i, f in enumerate(fits):
        assert f.converged
        assert f.a1 == pytest.approx(float(plants.a1[i]), rel=5e-3)
        assert f.a2 == pytest.approx(float(plants.a2[i]), rel=5e-3)
        assert f.b == pytest.approx(float(plants.b[i]), rel=5e-3)
        assert abs(f.delay_s - float(plants.delay_s[i])) < 1e-3  # within one tick at 1 kHz
        assert f.warnings == ()


def test_noisy_fit_within_three_standard_errors_and_silent_at_1khz():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    fits = segment.fit_segments(step_series(plants, seed=4), model="step")
    truth = {"a1": plants.a1, "a2": plants.a2, "b": plants.b, "delay_s": plants.delay_s}
    for i, f in enumerate(fits):
        for name, values in truth.items():
            assert abs(getattr(f, name) - float(values[i])) < 3.0 * f.std[name], (i, name, getattr(f, name), f.std[name])
        assert abs(f.delay_s - float(plants.delay_s[i])) < 1e-3
        assert f.warnings == (), f.warnings
        assert f.rms == pytest.approx(NOISE_LOW, rel=0.1)


def test_identifiability_warning_fires_on_40hz_data():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    fits = segment.fit_segments(step_series(plants, seed=4, record_hz=40.0), model="step")
    for f in fits:
        assert f.sample_dt == pytest.approx(0.025, rel=1e-3)
        assert any("a1" in w and ("not identified" in w or "poorly determined" in w) for w in f.warnings), f.warnings
        true_tau1, _ = segment.time_constants(plants.a1[f.segment], plants.a2[f.segment])
        assert f.tau1 == pytest.approx(float(true_tau1), rel=0.05)  # the slow pole is still identified
        assert f.std["tau1"] < 0.05 * f.tau1


def test_fit_without_delay_holds_it_at_zero():
    fits = segment.fit_segments(step_series(linear_plants(delay_s=0.0)), model="step", estimate_delay=False)
    assert all(f.delay_s == 0.0 and f.std["delay_s"] == 0.0 for f in fits)
    assert fits[0].a1 == pytest.approx(4221.8, rel=5e-3)


@pytest.mark.slow
def test_output_error_fit_of_closed_loop_mrac_simulation_recovers_the_plant():
    plants = linear_plants(noise_std_rad=NOISE_LOW, gain_neg=[0.8, 1.1, 0.9])
    ctrl = segment.controller_params(gamma_paper=0.005, bm=80.0)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants,
                         sims.knob(2, 12.0, segment.deg_to_rad(30.0), n=3), 12.0, seed=1, full_rate=True)
    assert trace.theta.std() > 0  # the MIT rule was adapting while the data were taken
    fits = segment.fit_segments(segment.split_series(trace.to_segment_trace()), model="output-error",
                                asymmetric=True)
    for i, f in enumerate(fits):
        assert f.converged and f.rms == pytest.approx(NOISE_LOW, rel=0.1)
        tau1, _ = segment.time_constants(plants.a1[i], plants.a2[i])
        assert f.tau1 == pytest.approx(float(tau1), rel=0.01)
        k_true = float(plants.b[i] / plants.a1[i])
        assert f.dc_gain == pytest.approx(k_true, rel=0.02)
        assert f.dc_gain_neg == pytest.approx(k_true * float(plants.gain_neg[i]), rel=0.02)
        assert abs(f.delay_s - float(plants.delay_s[i])) < 1e-3
        for name, true in (("a1", plants.a1[i]), ("a2", plants.a2[i]), ("b", plants.b[i])):
            assert abs(getattr(f, name) - float(true)) < 3.0 * f.std[name]
        # The slow knob barely excites the 2 ms pole: the fit must say a1 is not pinned down.
        assert any(w.startswith("a1 is poorly determined") for w in f.warnings)


@pytest.mark.slow
def test_output_error_fit_from_a_start_far_from_the_truth():
    """Knob data determine tau1 and the DC gains, not a1, a2, b: recovered from a start a
    wrong answer cannot pass for, and honest about what stays at the start."""
    # Truths away from the fit's start (the identified plant): tau1 12 % slower, 5 % faster, 12 % slower.
    plants = linear_plants(a1=[3000.0, 5600.0, 2600.0], a2=[380.0, 600.0, 330.0], noise_std_rad=NOISE_LOW,
                           gain_neg=[0.8, 1.1, 0.9])
    start_tau1, _ = segment.time_constants(segment.A1_IDENTIFIED, segment.A2_IDENTIFIED)
    ctrl = segment.controller_params(gamma_paper=0.005, bm=80.0)
    trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants,
                         sims.knob(2, 12.0, segment.deg_to_rad(30.0), n=3), 12.0, seed=1, full_rate=True)
    fits = segment.fit_segments(segment.split_series(trace.to_segment_trace()), model="output-error",
                                asymmetric=True)
    for i, f in enumerate(fits):
        assert f.converged and f.rms == pytest.approx(NOISE_LOW, rel=0.1)
        tau1, _ = segment.time_constants(plants.a1[i], plants.a2[i])
        assert abs(float(tau1) / float(start_tau1) - 1.0) > 0.04  # the start cannot pass the next line
        assert f.tau1 == pytest.approx(float(tau1), rel=0.01)
        k_true = float(plants.b[i] / plants.a1[i])
        assert f.dc_gain == pytest.approx(k_true, rel=0.02)
        assert f.dc_gain_neg == pytest.approx(k_true * float(plants.gain_neg[i]), rel=0.02)
        # The dead time trades off against the unresolved fast pole (here by up to 1.2 ms).
        assert abs(f.delay_s - float(plants.delay_s[i])) < 2e-3
        # a1, a2, b stay near the start whatever the truth: the fit must say so, with errors
        # as large as its ignorance, and log-scale intervals that cover the truth.
        assert any(w.startswith("a1 is poorly determined") for w in f.warnings)
        for name, true in (("a1", plants.a1[i]), ("a2", plants.a2[i]), ("b", plants.b[i])):
            assert f.std[name] > 0.5 * getattr(f, name)
            low, high = f.interval(name)
            assert 0 < low < float(true) < high


def test_several_experiments_per_segment_fit_jointly():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    up = step_series(plants, seed=1, level=30.0)
    down = [s._replace(experiment=1) for s in step_series(plants, seed=2, level=-20.0)]
    fits = segment.fit_segments(up + down, model="step", asymmetric=True)
    assert [f.experiments for f in fits] == [2, 2, 2]
    for i, f in enumerate(fits):
        k_true = float(plants.b[i] / plants.a1[i])  # symmetric chambers here
        assert f.dc_gain == pytest.approx(k_true, rel=0.01) and f.dc_gain_neg == pytest.approx(k_true, rel=0.01)


def test_fits_of_one_to_four_segments_share_their_programs_and_results():
    assert [sysid.fit_batch_size(n) for n in (1, 3, 4, 5, 100, 128, 129, 1024)] == [4, 4, 4, 8, 128, 128, 256, 1024]
    series = step_series(linear_plants(noise_std_rad=NOISE_LOW), seed=3)  # three segments
    together = segment.fit_segments(series, model="step")
    with CompileCounter() as counter:
        alone = segment.fit_segments([s for s in series if s.segment == series[1].segment], model="step")
    assert counter.count == 0  # solved in the same batch shape as the three
    assert alone[0].segment == together[1].segment and alone[0].a1 == together[1].a1  # bit for bit
    assert alone[0].std == together[1].std and alone[0].iterations == together[1].iterations


def test_series_a_little_different_in_length_share_the_fits_programs():
    assert [sysid.padded_samples(n) for n in (5, 120, 792, 2900, 3000, 4210, 4570, 4609)] == [
        8, 120, 832, 3072, 3072, 4608, 4608, 5120]
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    longer = segment.fit_segments(step_series(plants, seed=4), model="step")  # 3000 samples, padded to 3072
    series = step_series(plants, seed=4, duration=2.9)
    with CompileCounter() as counter:
        shorter = segment.fit_segments(series, model="step")
    assert counter.count == 0
    assert [f.n_samples for f in shorter] == [2900] * 3 and [f.n_samples for f in longer] == [3000] * 3
    for a, b in zip(shorter, longer):  # the padding is masked: the same plant, from 100 samples fewer
        assert a.converged and abs(a.a1 / b.a1 - 1.0) < 0.01


@pytest.mark.slow
def test_population_of_300_converges_from_the_defaults():
    """Enough segments for the rounds of stragglers (more than 64), at most 3 of them unconverged."""
    plants = sims.sample_population(300, seed=11)
    ones = np.ones(300, np.float32)
    plants = plants._replace(bias_duty=0.0 * ones, drift_gain=ones, moment_limit=1000.0 * ones)
    fits = segment.fit_segments(step_series(plants, seed=11), model="step")
    converged = np.array([f.converged for f in fits])
    assert converged.mean() >= 0.99
    tau1 = np.array([f.tau1 for f in fits])
    true_tau1 = np.asarray(segment.time_constants(plants.a1, plants.a2)[0])
    assert np.median(np.abs(tau1 / true_tau1 - 1.0)) < 0.01
    delay = np.array([f.delay_s for f in fits])
    assert np.median(np.abs(delay - np.asarray(plants.delay_s))) < 2e-3


def glitched(series, fraction=0.02, size=0.3, seed=0):
    """Sensor glitches: ``fraction`` of the samples of each series jump by +/- ``size`` rad."""
    rng = np.random.default_rng(seed)
    out = []
    for s in series:
        x = s.x.copy()
        idx = rng.choice(x.size, int(x.size * fraction), replace=False)
        x[idx] += rng.choice([-1.0, 1.0], idx.size) * size
        out.append(s._replace(x=x))
    return out


@pytest.mark.parametrize("model", ["step", "output-error"])
def test_huber_loss_fit_shrugs_off_sensor_glitches(model):
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    bad = glitched(step_series(plants, seed=7))
    squared = segment.fit_segments(bad, model=model)
    robust = segment.fit_segments(bad, model=model, loss="huber")
    for i, (ls, hub) in enumerate(zip(squared, robust)):
        truth = {"a1": float(plants.a1[i]), "b": float(plants.b[i])}
        assert hub.converged and hub.loss == "huber" and hub.to_json()["loss"] == "huber"
        for name, value in truth.items():
            assert abs(getattr(hub, name) - value) <= 3.0 * hub.std[name]  # Huber's standard errors cover the truth
            # Glitches cost least squares its precision (symmetric ones leave it unbiased).
            assert hub.std[name] < 0.5 * ls.std[name]
        assert hub.std["tau1"] < 0.1 * ls.std["tau1"]  # measured ~45x
        assert abs(hub.delay_s - float(plants.delay_s[i])) <= 1e-3
        assert hub.dc_gain == pytest.approx(truth["b"] / truth["a1"], rel=0.01)
    with pytest.raises(ValueError, match="unknown loss"):
        segment.fit_segments(bad, loss="absolute")


def test_step_model_rejects_inputs_that_are_not_steps():
    t = np.arange(200) * 1e-3
    flat = segment.split_series(segment.make_trace(t, 0.0, 0.0, 0))
    with pytest.raises(TraceError, match="has no step"):
        segment.fit_segments(flat, model="step")
    sine = segment.split_series(segment.make_trace(t, 20 * np.sin(20 * t), 0.0, 0))
    with pytest.raises(TraceError, match="not a single step"):
        segment.fit_segments(sine, model="step")
    with pytest.raises(ValueError, match="unknown model"):
        segment.fit_segments(flat, model="arx")


def test_recommended_reference_model_follows_the_weakest_segment():
    fits = segment.fit_segments(step_series(linear_plants()), model="step")
    rec = segment.recommend_reference_model(fits)
    weakest = min(fits, key=lambda f: f.dc_gain)
    assert rec.limiting_segment == weakest.segment
    # The property, not the formula: the model's full scale stays within 80 % of the weakest
    # segment's, and the next multiple of 5 would not.
    reach = 0.8 * weakest.dc_gain * 30.0
    assert rec.bm % 5.0 == 0.0 and rec.bm * 30.0 / rec.a1m <= reach < (rec.bm + 5.0) * 30.0 / rec.a1m
    assert any("weakest" in r for r in rec.reasons)


# ------------------------------------------------------------------------------ honesty

def ar1(n, phi, seed=0):
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(n)
    out = np.empty(n)
    out[0] = e[0]
    for k in range(1, n):
        out[k] = phi * out[k - 1] + e[k]
    return out


def test_ljung_box_passes_white_noise_and_rejects_correlated_residuals():

    white = np.random.default_rng(3).standard_normal(3000)
    correlated = ar1(3000, 0.3)
    ljung_box = jax.jit(sysid.ljung_box, static_argnames="lags")
    q = [float(ljung_box(jnp.asarray(r), jnp.ones(r.size))) for r in (white, correlated)]
    p = sysid.ljung_box_p(q, [1.0, 1.0])
    assert p[0] > 0.01 and p[1] < 1e-10
    # By hand, lag by lag, on a short series: Q = n (n + 2) sum rho_k^2 / (n - k)
    r = ar1(60, 0.5, seed=1)
    c = r - r.mean()
    rho = [np.dot(c[k:], c[:-k]) / np.dot(c, c) for k in range(1, 6)]
    by_hand = 60 * 62 * sum(rk**2 / (60 - k) for k, rk in enumerate(rho, start=1))
    with jax.enable_x64(True):
        assert float(ljung_box(jnp.asarray(r), jnp.ones(60), lags=5)) == pytest.approx(by_hand, rel=1e-9)


def test_newey_west_variance_of_a_mean_under_ar1_noise():
    """The mean of AR(1) noise (phi = 0.8) has a long-run variance (1 + phi) / (1 - phi) = 9 times
    the white-noise formula; Newey-West finds it, Fisher does not."""

    ratios = []
    for seed in range(4):
        r = ar1(20000, 0.8, seed=seed)
        r = r - r.mean()
        jac = np.ones((r.size, 1))
        hac = sysid.newey_west_covariance(jac, r, r.size)[0, 0]
        fisher = np.dot(r, r) / (r.size - 1) / r.size
        ratios.append(hac / fisher)
    assert np.median(ratios) == pytest.approx(9.0, rel=0.25)


@pytest.mark.slow
def test_nonlinear_plant_fit_warns_and_widens_its_errors():
    """The plant of `tentacle experiment ident` (moment limit, drift, bias, asymmetry): the linear
    model does not capture it, and the fit says so in words."""
    plants = sims.named_actuators(["1", "3"])
    trace = sims.rollout(segment.mrac(), segment.controller_params(gamma_paper=0.0), plants, sims.step(30.0, 0.1),
                         3.0, full_rate=True)
    fits = segment.fit_segments(segment.split_series(trace.to_segment_trace()), model="step")
    for f in fits:
        assert f.whiteness_p < 1e-3 and f.std_kind == "newey-west"
        assert any(w.startswith("residuals are correlated") and "biased beyond their standard errors" in w
                   for w in f.warnings)
    # ...and it still finds what the data do determine: the slow pole and the dead time.
    for i, f in enumerate(fits):
        tau1, _ = segment.time_constants(plants.a1[i], plants.a2[i])
        assert f.tau1 == pytest.approx(float(tau1), rel=0.05)
        assert abs(f.delay_s - float(plants.delay_s[i])) < 3e-3


def test_log_scale_interval_stays_positive_where_the_delta_method_would_not():
    fits = segment.fit_segments(step_series(linear_plants(noise_std_rad=NOISE_LOW), seed=4, record_hz=40.0))
    f = fits[0]
    low, high = f.interval("a1")
    assert 0 < low < f.a1 < high
    assert f.a1 - 1.96 * f.std["a1"] < 0  # 40 Hz data: the symmetric interval reaches below zero
    assert high / f.a1 == pytest.approx(f.a1 / low, rel=1e-9)  # symmetric in log a1


@pytest.mark.parametrize("change, model, expected", [
    (dict(t=1000.0), "step", "is the t column in milliseconds"),
    (dict(x=-1.0), "step", "x moves against u"),
    (dict(x=0.0), "step", "the sensor never moves"),
    (dict(x=1.0 / 57.29577951308232), "step", "are the angles in radians read as degrees"),
])
def test_plausibility_warnings_name_the_likely_cause(change, model, expected):
    series = step_series(linear_plants(noise_std_rad=NOISE_LOW), seed=5)[:1]
    s = series[0]
    scaled = s._replace(t=s.t * change.get("t", 1.0), dt=s.dt * change.get("t", 1.0), x=s.x * change.get("x", 1.0))
    (f,) = segment.fit_segments([scaled], model=model)
    assert any(expected in w for w in f.warnings), f.warnings


def test_no_reference_model_is_recommended_for_a_segment_that_barely_moves():
    (f,) = segment.fit_segments(step_series(linear_plants(noise_std_rad=NOISE_LOW), seed=6)[:1])
    weak = f._replace(dc_gain=1e-6, dc_gain_neg=1e-6)
    rec = segment.recommend_reference_model([f, weak])
    assert np.isnan(rec.bm) and "no reference model can be recommended" in rec.reasons[0]
    assert segment.recommend_reference_model([f]).bm > 0
