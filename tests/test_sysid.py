"""System identification (segment.sysid, segment._model) and the trace schema (segment._trace)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import sims
from segment import TraceError, sysid
from tests.helpers import NOISE_LOW, linear_plants, step_series

# ------------------------------------------------------------------------------ trace schema

def write_csv(path, text):
    path.write_text(text)
    return path


def simple_trace(n=50, dt=1e-3):
    t = np.arange(n) * dt
    return segment.make_trace(t, np.where(t > 0.01, 30.0, 0.0), 0.1 * (t > 0.02), 7)


def test_trace_csv_and_npz_round_trip(tmp_path):
    trace = simple_trace()
    for name in ("a.csv", "a.npz"):
        back = segment.read_trace(segment.write_trace(tmp_path / name, trace))
        for a, b in zip(trace, back, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-8)
    assert not list(tmp_path.glob("*.part"))


def test_trace_minimal_csv_columns_fit_as_they_are(tmp_path):
    lines = ["t,u,x,segment"] + [f"{k * 1e-3},{30.0 if k > 10 else 0.0},{0.01 * (k > 20)},3" for k in range(40)]
    trace = segment.read_trace(write_csv(tmp_path / "m.csv", "\n".join(lines)))
    (s,) = segment.split_series(trace)
    assert s.segment == 3 and s.experiment == 0 and s.dt == pytest.approx(1e-3)


def test_trace_duty_column_is_shifted_and_degrees_option_converts(tmp_path):
    lines = ["segment,t,duty,x"] + [f"1,{k * 1e-3},80,{10.0}" for k in range(30)]
    trace = segment.read_trace(write_csv(tmp_path / "d.csv", "\n".join(lines)), angle_unit="deg")
    assert np.all(trace.u == 30.0) and np.allclose(trace.x, np.deg2rad(10.0))


@pytest.mark.parametrize("text, message", [
    ("t,x,segment\n0,0,1\n", "missing column"),
    ("t,u,segment\n0,0,1\n", "missing column(s) x"),
    ("t,u,x,segment\n0,0,nan,1\n", "not finite"),
    ("t,u,x,segment\n0,0,,1\n", "empty value in column 'x'"),
    ("t,u,x,segment\n0,0,abc,1\n", "not a number"),
    ("", "the file is empty"),
    ("t,u,x,segment\n", "no samples"),
    ("t,u,x,segment\n0,0,45,1\n", "look like degrees"),
    ("t,u,x,segment\n0,20,0,1\n0.001,80,0,1\n", "looks like duty in %"),
    ("t,u,x,segment\n0,0,0,1.5\n", "integer ids"),
])
def test_trace_bad_files_get_clear_errors(tmp_path, text, message):
    with pytest.raises(TraceError, match=message.replace("(", r"\(").replace(")", r"\)")):
        segment.read_trace(write_csv(tmp_path / "bad.csv", text))


def test_trace_series_checks_time_and_length():
    t = np.arange(40) * 1e-3
    with pytest.raises(TraceError, match="not strictly increasing"):
        segment.split_series(segment.make_trace(np.r_[t[:20], t[19], t[21:]], 0.0, 0.0, 1))
    with pytest.raises(TraceError, match="irregular sampling"):
        segment.split_series(segment.make_trace(np.r_[t[:20], t[20:] + 5e-4], 0.0, 0.0, 1))
    few = segment.make_trace(np.r_[t, t[:3]], 0.0, 0.0, np.r_[np.ones(40), 2 * np.ones(3)])
    with pytest.raises(TraceError, match="segment 2, experiment 0 has 3 samples"):
        segment.split_series(few)


def test_trace_unknown_format_and_missing_file(tmp_path):
    with pytest.raises(TraceError, match="unknown trace format"):
        segment.read_trace(write_csv(tmp_path / "a.txt", "t,u,x,segment\n"))
    with pytest.raises(TraceError, match="no such file"):
        segment.read_trace(tmp_path / "none.csv")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(TraceError, match="not a readable NPZ"):
        segment.read_trace(tmp_path / "broken.npz")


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


@pytest.mark.parametrize("asymmetric", [False, True])
@pytest.mark.parametrize("delay", [False, True])
def test_step_closed_form_normal_equations_match_the_forward_mode_jacobian(asymmetric, delay):
    from segment.sysid import _lm

    plants = linear_plants(noise_std_rad=NOISE_LOW)
    up = step_series(plants, seed=3, level=30.0)
    down = [s._replace(experiment=1, t=s.t[:1777], u=s.u[:1777], x=s.x[:1777])  # a shorter second experiment
            for s in step_series(plants, seed=4, level=-20.0)]
    groups = [[a, b] for a, b in zip(up, down)]
    batch = sysid.pad_series(groups)
    z0, step_time, step_size = sysid.step_initial_point([[segment.step_features(s) for s in g] for g in groups],
                                                        asymmetric)
    variant = sysid.Variant(asymmetric, delay)
    with jax.enable_x64(True):
        data = jax.tree.map(jnp.asarray, sysid.StepData(batch.t, batch.x, batch.mask, step_time, step_size))
        for i in range(len(groups)):
            one = jax.tree.map(lambda a, i=i: a[i], data)
            z = jnp.asarray(z0[i]) + 0.02 * jnp.arange(z0.shape[1])  # off the optimum: r is not noise alone
            residual = functools.partial(sysid.STEP.residual, data=one, variant=variant)
            expected = _lm.residual_normal_equations(residual, z)
            got = sysid.STEP.normal_equations(z, one, variant)
            for e, g in zip(expected, got):
                np.testing.assert_allclose(g, e, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(e))))


def test_vectorized_step_features_equal_one_series_at_a_time():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    series = step_series(plants, seed=5) + [s._replace(experiment=1, t=s.t[:900], u=-s.u[:900], x=-s.x[:900])
                                            for s in step_series(plants, seed=6)]
    many = segment.step_features_many(series)
    assert many == [segment.step_features(s) for s in series]
    assert len({f.step_size for f in many}) == 2 and many[0].delay > 0.02


def test_huber_loss_hand_values_and_lbfgs_ignores_an_outlier():
    from segment.sysid import _robust

    # rho(0.5) = 0.125 (quadratic), rho(-3) = 1 * (3 - 0.5) = 2.5 (linear), delta = 1
    assert float(_robust.huber_loss(jnp.array([0.5, -3.0]), 1.0)) == pytest.approx(2.625)
    with jax.enable_x64(True):
        t = jnp.linspace(0.0, 1.0, 41)
        y = 2.0 * t + 1.0 + 0.01 * jnp.sin(37.0 * t)
        y = y.at[20].add(50.0)  # one wild sample
        res = _robust.minimize_huber(lambda z: z[0] * t + z[1] - y, jnp.array([0.0, 0.0]), 0.05)
        assert bool(res.converged)
        np.testing.assert_allclose(res.z, [2.0, 1.0], atol=0.02)  # least squares is off by ~1.2 in the offset
        scale = _robust.robust_scale(jnp.array([1.0, -1.0, 2.0, 100.0]), jnp.array([1.0, 1.0, 1.0, 0.0]))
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
        assert f.tau1 == pytest.approx(f.tau1, rel=0.05)  # the slow pole is still identified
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


def test_several_experiments_per_segment_fit_jointly():
    plants = linear_plants(noise_std_rad=NOISE_LOW)
    up = step_series(plants, seed=1, level=30.0)
    down = [s._replace(experiment=1) for s in step_series(plants, seed=2, level=-20.0)]
    fits = segment.fit_segments(up + down, model="step", asymmetric=True)
    assert [f.experiments for f in fits] == [2, 2, 2]
    for i, f in enumerate(fits):
        k_true = float(plants.b[i] / plants.a1[i])  # symmetric chambers here
        assert f.dc_gain == pytest.approx(k_true, rel=0.01) and f.dc_gain_neg == pytest.approx(k_true, rel=0.01)


@pytest.mark.slow
def test_population_of_1000_converges_from_the_defaults():
    plants = sims.sample_population(1000, seed=11)
    ones = np.ones(1000, np.float32)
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
    assert rec.bm == np.floor(0.8 * 4000.0 * weakest.dc_gain / 5.0) * 5.0
    assert rec.bm * 30.0 / rec.a1m <= weakest.dc_gain * 30.0
    assert any("weakest" in r for r in rec.reasons)
