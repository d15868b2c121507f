"""The tentacle package pieces below the CLI: the main job, rerun recordings, figures, compile counting."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rerun as rr

import segment
import sims
from tentacle import run_sim
from tentacle._figures import sim_figure
from tentacle._rerun import write_trace_rrd
from tests.helpers import CompileCounter


def test_run_sim_rows_cover_every_actuator():
    result = run_sim(n=5, duration_s=2.0, seed=3)
    assert [r["actuator"] for r in result.rows] == list(range(5))
    assert result.trace.x.shape == (5, 80)
    for row in result.rows:
        assert row["rms_model_deg"] > 0 and row["theta_min"] <= row["theta_max"]
        assert 20.0 <= row["delay_ms"] <= 80.0


def test_rrd_holds_every_signal_in_degrees(tmp_path):
    trace = run_sim(n=2, duration_s=1.0).trace
    path = write_trace_rrd(trace, tmp_path / "t.rrd", labels=["a", "b"])
    rows = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        if not chunk.is_static and str(chunk.entity_path).startswith("/actuators"):
            rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert set(rows) == {f"/actuators/{a}/{s}" for a in "ab" for s in ("x_deg", "x_m_deg", "reference", "theta",
                                                                      "duty_pct")}
    assert all(v == 40 for v in rows.values())
    with pytest.raises(ValueError, match="labels"):
        write_trace_rrd(trace, tmp_path / "u.rrd", labels=["only-one"])


def test_sim_figure_is_written(tmp_path):
    trace = run_sim(n=3, duration_s=1.0).trace
    assert sim_figure(trace, tmp_path / "f.png").stat().st_size > 10_000


def test_compile_counter_sees_a_new_program_and_not_a_cached_one():
    f = jax.jit(lambda x: jnp.sin(x) * 3.0)
    a, b = jnp.ones(7), jnp.zeros(7)  # made outside: eager ops compile kernels of their own
    with CompileCounter() as first:
        f(a)
    with CompileCounter() as again:
        f(b)
    assert first.count >= 1 and first.seconds > 0 and again.count == 0


def test_switched_pwm_adds_60hz_ripple_but_keeps_the_tracking():
    plants = sims.named_actuators(["1"])
    ctrl = segment.controller_params(gamma_paper=0.005, bm=100.0)
    ref = sims.step(np.array([segment.deg_to_rad(20.0)]))
    traces = {mode: sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants._replace(noise_std_rad=jnp.zeros(1)),
                                 ref, 4.0, full_rate=True, pwm=mode) for mode in sims.PWM_MODES}
    late = slice(3000, 4000)
    mean_gap = abs(traces["switched"].x[0, late].mean() - traces["averaged"].x[0, late].mean())
    assert mean_gap < segment.deg_to_rad(1.0)
    ripple = {mode: np.std(np.diff(tr.x[0, late])) for mode, tr in traces.items()}
    assert ripple["switched"] > 5 * ripple["averaged"]
    spectrum = np.abs(np.fft.rfft(traces["switched"].x[0, late] - traces["switched"].x[0, late].mean()))
    assert abs(np.argmax(spectrum[5:]) + 5 - 60) <= 1  # the ripple is at the 60 Hz PWM frequency


def test_configure_host_devices_respects_an_explicit_count(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    assert sims.configure_host_devices() == 3
    monkeypatch.setenv("XLA_FLAGS", "--foo=1")
    assert sims.configure_host_devices(4) == 4
    assert "--xla_force_host_platform_device_count=4" in os.environ["XLA_FLAGS"]
    assert "--foo=1" in os.environ["XLA_FLAGS"]


def test_bench_fit_numpy_residual_matches_the_jax_step_model():
    import jax
    import jax.numpy as jnp

    import segment
    from segment import sysid
    from tentacle import _bench_fit

    series, _ = _bench_fit.step_population(4, seed=3)
    features = [[segment.step_features(s)] for s in series]
    z0, step_time, step_size = sysid.step_initial_point(features, asymmetric=False)
    s = series[2]
    with jax.enable_x64(True):
        data = sysid.StepData(jnp.asarray((s.t - s.t[0])[None]), jnp.asarray(s.x[None]), jnp.ones((1, s.t.size)),
                              jnp.asarray(step_time[2]), jnp.asarray(step_size[2]))
        jax_r = np.asarray(sysid.STEP.residual(jnp.asarray(z0[2]), data, sysid.Variant(False, True)))
    np_r = _bench_fit._numpy_step_residual(z0[2], s.t - s.t[0], s.x, step_time[2, 0], step_size[2, 0])
    np.testing.assert_allclose(np_r, jax_r, rtol=1e-9, atol=1e-12)
