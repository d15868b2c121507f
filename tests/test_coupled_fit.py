"""``tentacle.fit_coupled``: a tentacle's segments identified through its coupled model, from one run
of the tentacle (a small case: 2 segments, 1.5 s of the knob path under MRAC, two tentacles)."""

import jax
import numpy as np
import pytest

import segment
import tentacle

TRUE_SCALE = {"a1": np.array([[1.15, 0.9], [0.85, 1.1]]), "b": np.array([[0.9, 1.1], [1.12, 0.92]])}


@pytest.fixture(scope="module")
def run():
    """Two tentacles whose segments differ from the description (a1, b by 8-15 %, a duty bias),
    run from rest on the description's plan with the lumped coupling: ``(description, true
    plants (S, B), trace)``."""
    desc = tentacle.with_law(tentacle.resize(tentacle.read_tentacle(), 2, 0), "combined")
    plan, _, _ = tentacle.plan_path(desc, "knob", 3.0, 0)
    ctrl = desc.controllers
    u_c, u_ff = tentacle.plan_channels(ctrl.model, tentacle.model_geometry(desc), desc.plants, plan.x_d, 10, 0.001,
                                       feedforward="two-channel")
    nominal = jax.tree.map(lambda a: np.repeat(np.asarray(a, float)[:, None], 2, axis=1), desc.plants)
    true = nominal._replace(a1=nominal.a1 * TRUE_SCALE["a1"], b=nominal.b * TRUE_SCALE["b"],
                            bias_duty=nominal.bias_duty + np.array([[0.8, -0.5], [-0.6, 0.4]]))
    geo = tentacle.geometry(desc.lengths_m[:, None], desc.twists_rad[:, None], desc.masses_kg[:, None],
                            desc.tip_payload_kg, desc.stiffness_nm_per_rad[:, None], true.a1, desc.gravity_m_s2)
    trace = tentacle.tentacle_rollout(tentacle.segment_columns(ctrl), true, geo, u_c, 10, 1.5, coupling="full",
                                      seed=7, record_hz=1000.0, feedforward=u_ff, controller=segment.adaptive_mrac())
    return desc, true, trace


@pytest.mark.slow  # compiles the gradient of the 2-segment coupled plant (cached between runs)
def test_the_fit_recovers_each_tentacles_segments_and_explains_the_run(run):
    """On the model's own coupling (sensor noise on), each tentacle's a1 and b come back within 5 %
    from 8-15 % off, the model's angle error falls from over twice the sensor noise to the noise
    itself, and each fitted tentacle is the description with its plants replaced."""
    desc, true, trace = run
    fit = tentacle.fit_coupled(desc, trace.duty, trace.x, iterations=40)
    assert fit.plants.a1.shape == (2, 2) and len(fit.tentacles) == 2 and fit.loss_rad2.shape == (40,)
    for name in ("a1", "b"):
        np.testing.assert_allclose(getattr(fit.plants, name), getattr(true, name), rtol=0.05, err_msg=name)
    noise_deg = np.degrees(np.sqrt(np.mean(np.asarray(true.noise_std_rad) ** 2, axis=0)))  # the floor: the sensor's
    assert np.all(fit.rms_deg < 1.1 * noise_deg) and np.all(fit.start_rms_deg > 2.0 * noise_deg), (
        fit.rms_deg, fit.start_rms_deg, noise_deg)
    assert fit.loss_rad2[-1] < fit.loss_rad2[0] / 4.0
    for b, t in enumerate(fit.tentacles):
        np.testing.assert_array_equal(t.plants.a1, fit.plants.a1[:, b])
        np.testing.assert_array_equal(t.plants.delay_s, np.asarray(desc.plants.delay_s, float))  # not fitted
        assert t.lengths_m is desc.lengths_m and t.controllers is desc.controllers


@pytest.mark.parametrize("change, parameter, message", [
    (lambda d, x: (d, np.where(np.arange(x.shape[0])[:, None, None] == 700, np.nan, x)), "x",
     "x is not finite at tick 700, segment 0"),
    (lambda d, x: (d, x + 0.1), "x", "the run must start at rest"),
    (lambda d, x: (d[:, :1], x[:, :1]), "duty", "the run has 1 segments; the tentacle has 2"),
    (lambda d, x: (d[:400], x[:400]), "duty", "at least 500 ticks"),
    (lambda d, x: (d, x[:, :, 0]), "x", "duty and x must both be"),
    (lambda d, x: (d + 60.0, x), "duty", "duty must be in [0, 100] %"),
])
def test_a_bad_run_is_named_before_anything_is_fitted(run, change, parameter, message):
    desc, _, trace = run
    duty, x = change(trace.duty, trace.x)
    with pytest.raises(segment.ParameterError, match=message.replace("[", r"\[").replace("]", r"\]")) as info:
        tentacle.fit_coupled(desc, duty, x)
    assert info.value.parameter == parameter


def test_unknown_fields_and_bad_settings_are_named(run):
    desc, _, trace = run
    for kwargs, parameter in ((dict(names=("a1", "delay_s")), "names"), (dict(names=()), "names"),
                              (dict(iterations=0), "iterations"), (dict(learning_rate=-1.0), "learning_rate")):
        with pytest.raises(segment.ParameterError) as info:
            tentacle.fit_coupled(desc, trace.duty, trace.x, **kwargs)
        assert info.value.parameter == parameter


@pytest.mark.slow  # the fit's programs (cached between runs; the shapes of the test above)
def test_one_noisy_first_reading_is_still_a_run_from_rest(run):
    """'At rest' is the mean of the first readings: one reading at 4 sigma of the sensor noise (1.7 deg,
    as one of 2048 did at 256 tentacles x 8 segments) does not refuse the run."""
    desc, _, trace = run
    x = trace.x.copy()
    x[0, 0, 0] += np.radians(1.7)
    fit = tentacle.fit_coupled(desc, trace.duty, x, iterations=1)
    assert fit.loss_rad2.shape == (1,) and np.all(np.isfinite(fit.rms_deg))
