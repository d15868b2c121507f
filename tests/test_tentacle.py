"""The tentacle package pieces below the CLI: the main job, rerun recordings, figures, compile counting."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rerun as rr

import segment
import sims
from sims import run_sim
from tentacle.viz import write_trace_rrd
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
    from tentacle.viz import sim_figure  # matplotlib: imported by the tests that draw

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
    from tentacle.bench import _fit as _bench_fit  # the NumPy side of bench fit, checked against the JAX model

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


#: One batch shape for the tentacle runs below, so they share one compiled program.
TENTACLE_RUN = dict(batch=3, duration_s=5.0)


def test_mrac_beats_feedforward_alone_on_the_coupled_tentacle_over_a_population():
    from tentacle import plan_tentacle_sim, run_tentacle_sim

    result = run_tentacle_sim(plan_tentacle_sim(coupling="full", seed=2, **TENTACLE_RUN))
    dist = result.summary["tip_rms_mm_distribution"]
    assert dist["mrac_better_fraction"] == 1.0, dist
    assert result.summary["tip_rms_mm"]["mrac"] < 0.8 * result.summary["tip_rms_mm"]["open_loop"]
    assert np.isfinite(result.tips).all() and result.tips.shape == (200, 3, 6)
    assert len(result.summary["segments"]) == 8


def test_tentacle_sim_command_writes_a_readable_rrd_and_png(cli, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    proc = cli("sim", "--json", "--batch", "3", "--duration", "5", "--out", str(tmp_path), "--trajectory", "circle")
    assert proc.returncode == 0, proc.stderr
    payload = __import__("json").loads(proc.stdout)
    assert set(payload["tip_rms_mm"]) == {"mrac", "open_loop"} and len(payload["segments"]) == 8
    assert payload["parameters"]["trajectory"] == "circle" and "tip_rms_mm_distribution" in payload
    rrd, png = tmp_path / "tentacle.rrd", tmp_path / "tentacle.png"
    assert png.stat().st_size > 20_000
    rows = {}
    for chunk in rr.chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static:
            rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert {f"/tentacle/segments/{i}" for i in range(8)} | {"/tentacle/tip", "/tentacle/goal"} <= set(rows)
    assert rows["/tentacle/segments/0"] == 100  # 5 s at 40 Hz, every second sample drawn
    for i in range(8):
        for name in ("x_deg", "x_m_deg", "x_d_deg", "theta", "duty_pct"):
            assert rows[f"/segments/{i}/{name}"] == 200  # every recorded sample, one send_columns call
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_view_says_clearly_when_there_is_no_display(cli, tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    missing = cli("view", str(tmp_path / "none.rrd"))
    assert missing.returncode == 2 and "no such recording" in missing.stderr
    (tmp_path / "a.rrd").write_bytes(b"x")
    proc = cli("view", str(tmp_path / "a.rrd"))
    assert proc.returncode == 2 and "no display here" in proc.stderr and "rerun a.rrd" in proc.stderr


def test_bench_tentacle_json_has_every_column(cli):
    # 3 segments, as test_numpy_tentacles_match_the_jax_rollout's loop (the same program: the
    # 8-segment tick is the same code and compiles much longer)
    proc = cli("bench", "tentacle", "--json", "--batches", "2", "--couplings", "gravity", "--segments", "3",
               "--duration", "0.15", "--numpy-duration", "0.02", "--repeats", "1")
    assert proc.returncode == 0, proc.stderr
    (row,) = __import__("json").loads(proc.stdout)["results"]
    assert {"coupling", "n_tentacles", "n_segments", "segment_steps_per_s", "numpy_segment_steps_per_s", "ratio",
            "compile_s"} <= set(row)
    assert row["finite"] and row["n_segments"] == 3 and row["n_tentacles"] == 2 and row["segment_steps_per_s"] > 0
    bad = cli("bench", "tentacle", "--segments", "0")
    assert bad.returncode == 2 and "tentacle: error: --segments must be a positive integer" in bad.stderr


def test_numpy_tentacles_match_the_jax_rollout():
    """The benchmark's NumPy side runs the same loop: its final angles match the JAX rollout's
    (on 3 segments: the same code as 8, in much less compile time)."""
    from tentacle import tentacle_rollout
    from tentacle.bench import numpy_tentacles
    from tentacle.bench._tentacle import EVERY, _setup

    ctrl, plants, geo, setpoints = _setup(2, 0.15, segments=3)
    for coupling in ("gravity", "full"):
        trace = tentacle_rollout(ctrl, plants, geo, setpoints, EVERY, 0.15, coupling=coupling)
        last = trace.q[-1]  # recorded at tick 125 (40 Hz): the angle after 125 ticks
        assert trace.t[-1] == pytest.approx(0.125) and np.abs(last).max() > 0.01
        np.testing.assert_allclose(numpy_tentacles(ctrl, plants, geo, setpoints, 125, coupling), last, atol=2e-5)


def test_resize_keeps_the_first_segments_and_repeats_the_last_with_drawn_plants():
    from tentacle import read_tentacle, resize

    t = read_tentacle()
    short = resize(t, 3)
    assert short.lengths_m.shape == (3,) and np.asarray(short.plants.a1).shape == (3,)
    np.testing.assert_array_equal(short.lengths_m, t.lengths_m[:3])
    long = resize(t, 10, seed=5)
    np.testing.assert_array_equal(long.lengths_m[8:], [t.lengths_m[-1]] * 2)
    np.testing.assert_array_equal(np.asarray(long.plants.a1)[:8], np.asarray(t.plants.a1))
    assert np.asarray(long.plants.a1)[8] != np.asarray(long.plants.a1)[9]  # the extra plants are drawn, not copied
    assert np.ndim(long.controllers.dt_s) == 0  # shared settings stay shared
    with pytest.raises(ValueError, match="n_segments must be a positive integer"):
        resize(t, 0)


def test_an_angle_csv_plan_is_checked_against_the_tentacle(tmp_path):
    from tentacle import plan_tentacle_sim

    good = tmp_path / "angles.csv"
    good.write_text("t,s0,s1,s2\n0,0,0,0\n5,10,-10,20\n")
    plan = plan_tentacle_sim(segments=3, duration_s=4.0, angles_csv=good)
    assert plan.parameters["trajectory"] == "csv" and plan.setpoints.shape == (400, 3)
    np.testing.assert_allclose(plan.plan.x_d[-1], np.deg2rad([8.0, -8.0, 16.0]), atol=np.deg2rad(0.05))
    with pytest.raises(ValueError, match="3 angle columns for 8 segments"):
        plan_tentacle_sim(duration_s=4.0, angles_csv=good)
    wide = tmp_path / "wide.csv"
    wide.write_text("t,s0,s1,s2\n0,0,0,0\n5,10,-10,60\n")
    with pytest.raises(ValueError, match="angles outside the segments' ranges"):
        plan_tentacle_sim(segments=3, duration_s=4.0, angles_csv=wide)


def test_a_waypoint_plan_passes_through_its_waypoints(tmp_path):
    from tentacle import plan_tentacle_sim

    path = tmp_path / "waypoints.csv"
    path.write_text("t,x,y,z\n0,0,0,0.75\n2,0.1,0,0.7\n4,0.1,0.1,0.68\n")
    plan = plan_tentacle_sim(duration_s=5.0, waypoints_csv=path)
    assert plan.parameters["trajectory"] == "waypoints" and plan.plan.unreachable == 0
    np.testing.assert_allclose(plan.plan.tip_goal[200], [0.1, 0.0, 0.7], atol=1e-9)  # on the waypoint at 2 s
    np.testing.assert_allclose(plan.plan.tip_goal[-1], [0.1, 0.1, 0.68], atol=1e-9)  # held after the last
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n0,0,0\n1,0,0\n")
    with pytest.raises(ValueError, match="waypoints need the columns t,x,y,z"):
        plan_tentacle_sim(duration_s=5.0, waypoints_csv=bad)
    with pytest.raises(ValueError, match="not both"):
        plan_tentacle_sim(duration_s=5.0, waypoints_csv=path, angles_csv=path)


@pytest.mark.slow
def test_bench_grad_measures_a_finite_gradient_in_a_process_of_its_own(cli):
    import json

    proc = cli("bench", "grad", "--batch", "1", "--duration", "0.2", "--segments", "2", "--checkpoint", "50", "--json")
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(proc.stdout)["results"]
    assert row["ran"] and row["finite"] and row["checkpoint_ticks"] == 50
    assert row["gradient_xla_memory"]["buffers_bytes"] > 0 and row["peak_rss_bytes"] > 0
    assert set(row["grad_norms"]) == {"a1", "bm", "gamma", "payload_kg"}
    bad = cli("bench", "grad", "--checkpoint", "0")
    assert bad.returncode == 2 and "--checkpoint entries must be a positive integer" in bad.stderr


def test_pwm_and_bm_act_in_the_tentacle_run():
    """`--pwm switched` and `--bm` act on the tentacle too: b_m becomes every segment's reference
    model gain (the coordinator plans its setpoints for it), and switched PWM drives the valves."""
    from tentacle import plan_tentacle_sim, run_tentacle_sim

    base = dict(segments=2, trajectory="knob", duration_s=2.5, coupling="none")
    plans = {"averaged": plan_tentacle_sim(**base), "bm": plan_tentacle_sim(**base, bm=50.0),
             "switched": plan_tentacle_sim(**base, pwm="switched")}
    assert plans["bm"].parameters["bm"] == 50.0 and np.all(np.asarray(plans["bm"].ctrl.model.bm) == 50.0)
    assert plans["averaged"].parameters["bm"] is None and plans["switched"].parameters["pwm"] == "switched"
    # inverse dynamics: u_c = (a_R + a1m x_m + a2m v_m) / b_m, so a smaller b_m asks for more u_c
    assert np.abs(plans["bm"].setpoints).max() > 1.5 * np.abs(plans["averaged"].setpoints).max()
    runs = {name: run_tentacle_sim(plan) for name, plan in plans.items()}
    for name in ("bm", "switched"):
        assert not np.array_equal(runs[name].trace.q, runs["averaged"].trace.q), name
        assert np.isfinite(runs[name].trace.q).all()
    with pytest.raises(ValueError, match="gamma = 3.28e"):
        plan_tentacle_sim(**base, gamma_paper=1e39)  # inf in float32: MRAC would be silently off
