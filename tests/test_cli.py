"""End to end: the ``tentacle`` command the way a user runs it."""

import json
import os
import subprocess
import sys
import time
import warnings

import pytest
import rerun as rr

from tentacle.cli import main

EXPECTED_SINE_KEYS = {"actuator", "freq_hz", "gamma_paper", "rms_deg_mean", "rms_deg_std"}


def run(*args, timeout=300, env=None):
    """The command as a user runs it: a fresh process."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0", **(env or {}))
    return subprocess.run([sys.executable, "-m", "tentacle", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


class Result:
    def __init__(self, returncode, out, err):
        self.returncode, self.stdout, self.stderr = returncode, out, err


@pytest.fixture
def cli(capsys, monkeypatch):
    """The command in this process (``cli.main``): the same parser, handlers and exit codes,
    without a fresh interpreter and JAX start per case. argparse's own errors exit 2 too."""
    monkeypatch.setenv("TENTACLE_JAX_CACHE", "off")  # keep the session's JAX config untouched

    def call(*args):
        capsys.readouterr()
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code
        out, err = capsys.readouterr()
        return Result(code, out, err)

    return call


def test_experiment_sine_full_grid_json(cli, tmp_path):
    proc = cli("experiment", "sine", "--json", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    rows = payload["results"]
    assert len(rows) == 3 * 3 * 4 and payload["parameters"]["runs"] == 108
    assert EXPECTED_SINE_KEYS <= set(rows[0])
    assert all(r["rms_deg_mean"] > 0 and r["rms_deg_std"] >= 0 for r in rows)
    # the paper's headline: gamma = 0.005 improves on gamma = 0 at 0.5 Hz for every actuator
    for name in "123":
        by_gamma = {r["gamma_paper"]: r["rms_deg_mean"] for r in rows if r["actuator"] == name and r["freq_hz"] == 0.5}
        assert by_gamma[0.005] < by_gamma[0.0]
    for png in ("sine_rms.png", "sine_trajectories.png"):
        assert (tmp_path / png).stat().st_size > 10_000


def test_experiment_step_table_and_figures(cli, tmp_path):
    proc = cli("experiment", "step", "--out", str(tmp_path), "--actuators", "1,3", "--duration", "4")
    assert proc.returncode == 0, proc.stderr
    assert "ss error [deg]" in proc.stdout and "mrac" in proc.stdout and "open_loop" in proc.stdout
    assert (tmp_path / "step_responses.png").exists() and (tmp_path / "step_theta.png").exists()


def test_experiment_step_json_mrac_removes_steady_state_error(cli):
    proc = cli("experiment", "step", "--json", "--actuators", "1", "--duration", "6")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["results"]
    assert {"ss_error_deg", "overshoot_pct", "settling_time_s", "ss_theta"} <= set(rows[0])
    for step in (30.0, -30.0):
        open_loop = next(r for r in rows if r["step_deg"] == step and r["controller"] == "open_loop")
        mrac = next(r for r in rows if r["step_deg"] == step and r["controller"] == "mrac")
        assert abs(mrac["ss_error_deg"]) < 0.5 * abs(open_loop["ss_error_deg"])


@pytest.mark.parametrize("name", ["theta", "knob"])
def test_experiment_theta_and_knob(cli, name, tmp_path):
    proc = cli("experiment", name, "--json", "--duration", "8", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["results"]
    assert rows and all(r["theta_max"] >= r["theta_min"] for r in rows)
    assert any(p.suffix == ".png" for p in tmp_path.iterdir())


@pytest.mark.slow
def test_sim_main_job_writes_rrd_and_png(tmp_path):
    proc = run("sim", "--n", "8", "--duration", "6", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "RMS x-x_m [deg]" in proc.stdout and "theta min" in proc.stdout
    assert "s simulated" in proc.stderr  # the progress bar
    rrd, png = tmp_path / "sim.rrd", tmp_path / "sim.png"
    assert png.stat().st_size > 10_000
    verify = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    rows = {}
    for chunk in rr.chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static and str(chunk.entity_path).startswith("/actuators"):
            rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert len(rows) == 8 * 5  # 8 actuators x (x, x_m, reference, theta, duty)
    assert rows["/actuators/0/theta"] == 6 * 40  # 6 s at the 40 Hz recording rate


def test_sim_json_summary(cli, tmp_path):
    proc = cli("sim", "--n", "4", "--duration", "3", "--json", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    assert len(payload["actuators"]) == 4 and payload["parameters"]["controller"] == "inverse_dynamics_mrac"


@pytest.mark.slow
def test_bench_sim_json_keys(cli):
    proc = cli("bench", "sim", "--json", "--sizes", "1,16", "--duration", "1", "--numpy-duration", "0.2",
               "--repeats", "2")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["results"]
    keys = {"n_actuators", "actuator_steps_per_s", "numpy_actuator_steps_per_s", "ratio", "compile_s", "peak_rss_mb"}
    assert [r["n_actuators"] for r in rows] == [1, 16]
    assert all(keys <= set(r) and r["actuator_steps_per_s"] > 0 and r["finite"] for r in rows)
    # One ratio per interleaved round; the headline ratio is the ratio of the median rates.
    for r in rows:
        assert len(r["round_ratios"]) == 2 and all(q > 0 for q in r["round_ratios"])
        assert r["ratio"] == pytest.approx(r["actuator_steps_per_s"] / r["numpy_actuator_steps_per_s"])


@pytest.mark.parametrize("args, message", [
    (("experiment", "sine", "--actuators", "1,4"), "unknown actuator '4'"),
    (("experiment", "theta", "--actuators", "1,2"), "takes one actuator"),
    (("experiment", "sine", "--duration", "-1"), "duration_s must be at least"),
    (("sim", "--n", "0"), "population size must be a positive integer"),
    (("sim", "--gamma", "-0.1"), "gamma_paper must be >= 0"),
    (("sim", "--duration", "nan"), "must be finite"),
    (("bench", "sim", "--sizes", "0"), "--sizes entries must be a positive integer"),
    (("bench", "sim", "--sizes", "abc"), "--sizes must be comma-separated positive integers"),
    (("bench", "fit", "--n", "0"), "n must be a positive integer"),
    (("bench", "sim", "--sizes", "1", "--repeats", "0"), "repeats must be a positive integer"),
    (("bench", "sim", "--sizes", "1", "--numpy-duration", "0"), "numpy_duration_s must be at least"),
    (("sim", "--duration", "0.0004"), "shorter than one tick"),
    (("experiment", "theta", "--duration", "0.001"), "duration_s must be at least"),
    (("experiment", "sine", "--actuators", ","), "no actuators given"),
])
def test_cli_rejects_bad_input_with_a_clear_error(cli, args, message):
    proc = cli(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_killed_sim_keeps_what_it_recorded(tmp_path):
    """SIGKILL in the middle of a long run: the chunks recorded so far stay readable."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0")
    proc = subprocess.Popen([sys.executable, "-m", "tentacle", "sim", "--n", "256", "--duration", "600",
                             "--no-progress", "--out", str(tmp_path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rrd = tmp_path / "sim.rrd"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not rrd.exists() or rrd.stat().st_size < 20_000_000):
            time.sleep(0.05)
        assert proc.poll() is None, "the run finished before it could be killed"
    finally:
        proc.kill()
        proc.wait()
    rows = 0
    with warnings.catch_warnings():  # a killed writer leaves no footer; the reader scans the file
        warnings.simplefilter("ignore")
        chunks = list(rr.chunk.RrdReader(str(rrd)).stream())
    for chunk in chunks:
        if str(chunk.entity_path) == "/actuators/0/theta" and not chunk.is_static:
            rows += chunk.num_rows
    assert rows >= 200 and rows % 200 == 0  # whole 5 s chunks at 40 Hz
    assert rows < 600 * 40


@pytest.mark.slow
def test_fit_csv_json_plot_and_config(cli, tmp_path):
    import numpy as np

    import segment
    import sims

    plants = sims.plant_params(a1=np.array([4221.8, 4750.0]), a2=np.array([476.49, 520.0]),
                               b=np.array([117.74, 122.0]), delay_s=np.array([0.05, 0.04]),
                               moment_limit=1000.0, noise_std_rad=float(np.deg2rad(0.05)))
    trace = sims.rollout(segment.mrac(), segment.controller_params(gamma_paper=0.0), plants, sims.step(30.0, 0.1), 3.0,
                         full_rate=True)
    csv = tmp_path / "steps.csv"
    st = trace.to_segment_trace([4, 9])
    lines = ["t,u,x,segment"] + [f"{t:.6f},{u:.6g},{x:.9g},{s}" for t, u, x, s in zip(st.t, st.u, st.x, st.segment)]
    csv.write_text("\n".join(lines))  # exactly the four columns, as a user would write them
    proc = run("fit", str(csv), "--json", "--plot", str(tmp_path / "fit.png"),
               "--write-config", str(tmp_path / "segments.toml"))
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    keys = {"segment", "a1", "a1_std", "a2", "a2_std", "b", "b_std", "delay_s", "delay_s_std", "rms", "warnings"}
    assert [row["segment"] for row in payload["segments"]] == [4, 9]
    for row, a1, delay in zip(payload["segments"], (4221.8, 4750.0), (0.05, 0.04), strict=True):
        assert keys <= set(row)
        assert abs(row["a1"] - a1) < 3 * row["a1_std"] and abs(row["delay_s"] - delay) < 1e-3
    assert payload["reference_model"]["bm"] > 0
    assert (tmp_path / "fit.png").stat().st_size > 10_000

    from tentacle._fit import read_segment_config

    ids, fitted, model = read_segment_config(tmp_path / "segments.toml")
    assert ids == [4, 9] and model["bm"] == payload["reference_model"]["bm"]
    assert float(fitted.a1[1]) == pytest.approx(payload["segments"][1]["a1"], rel=1e-6)

    table = cli("fit", str(csv))
    assert table.returncode == 0 and "recommended reference model" in table.stdout and "a1 [1/s^2]" in table.stdout

    # The same data with sensor glitches (2 % of samples off by 0.3 rad), fitted robustly.
    rng = np.random.default_rng(1)
    x = st.x.copy()
    hit = rng.choice(x.size, x.size // 50, replace=False)
    x[hit] += rng.choice([-0.3, 0.3], hit.size)
    glitchy = tmp_path / "glitchy.csv"
    glitchy.write_text("\n".join(["t,u,x,segment"] + [f"{t:.6f},{u:.6g},{v:.9g},{s}"
                                                      for t, u, v, s in zip(st.t, st.u, x, st.segment)]))
    proc = cli("fit", str(glitchy), "--loss", "huber", "--json")
    assert proc.returncode == 0, proc.stderr
    for row, a1, delay in zip(json.loads(proc.stdout)["segments"], (4221.8, 4750.0), (0.05, 0.04), strict=True):
        assert row["loss"] == "huber" and row["converged"]
        assert abs(row["a1"] - a1) < 3 * row["a1_std"] and abs(row["delay_s"] - delay) < 1e-3


@pytest.mark.slow
def test_fit_keeps_compiled_programs_between_runs_and_off_disables_it(cli, tmp_path, monkeypatch):
    proc = cli("experiment", "ident", "--out", str(tmp_path), "--json", "--actuators", "1")
    assert proc.returncode == 0, proc.stderr
    csv = str(tmp_path / "ident-steps.csv")
    cache = tmp_path / "cache"
    env = {"TENTACLE_JAX_CACHE": str(cache)}
    first = run("fit", csv, "--json", env=env)
    assert first.returncode == 0, first.stderr
    entries = set(p.name for p in cache.iterdir())
    assert entries  # the fit's programs are on disk
    second = run("fit", csv, "--json", env=env)
    assert second.returncode == 0, second.stderr
    assert json.loads(second.stdout)["segments"] == json.loads(first.stdout)["segments"]  # same numbers
    off = tmp_path / "off"
    monkeypatch.setenv("XDG_CACHE_HOME", str(off))
    assert cli("fit", csv, "--json").returncode == 0  # the fixture sets TENTACLE_JAX_CACHE=off
    assert not off.exists()


def test_fit_bad_files_exit_2_with_a_message(cli, tmp_path):
    missing = tmp_path / "m.csv"
    missing.write_text("t,x,segment\n0,0,1\n")
    degrees = tmp_path / "deg.csv"
    degrees.write_text("t,u,x,segment\n" + "\n".join(f"{k / 1000},30,{40 + k * 0.01},1" for k in range(50)))
    for path, message in ((missing, "missing column"), (degrees, "look like degrees"),
                          (tmp_path / "none.csv", "no such file")):
        proc = cli("fit", str(path))
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_experiment_ident_writes_a_trace_and_fits_it(cli, tmp_path):
    proc = cli("experiment", "ident", "--json", "--out", str(tmp_path), "--actuators", "1,2")
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    assert len(payload["segments"]) == 2 and len(payload["truth"]) == 2
    for row, truth in zip(payload["segments"], payload["truth"], strict=True):
        assert abs(row["delay_s"] - truth["delay_s"]) < 3e-3
    assert (tmp_path / "ident-steps.csv").stat().st_size > 0


@pytest.mark.slow
def test_bench_fit_json_small(cli):
    proc = cli("bench", "fit", "--json", "--n", "64", "--scipy-n", "8", "--repeats", "1")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["n_segments"] == 64 and report["samples_per_segment"] == 3000
    assert report["jax_fit_s"] > 0 and report["scipy_fit_s"] > 0 and report["speedup"] > 0
    for fitter in ("jax", "scipy"):
        assert set(report["median_abs_error"][fitter]) == {"a1", "a2", "b", "delay_s"}


@pytest.mark.parametrize("args", [
    ("bench", "fit", "--sizes", "1"),  # a flag of bench sim
    ("bench", "sim", "--scipy-n", "3"),  # a flag of bench fit
    ("bench", "sim", "--n", "3"),
    ("fit", "x.csv", "--model", "arx"),
    ("sim", "--pwm", "pulsed"),
])
def test_flags_that_do_not_apply_are_errors(cli, args):
    proc = cli(*args)
    assert proc.returncode == 2 and "error:" in proc.stderr and "Traceback" not in proc.stderr


def test_an_unwritable_output_is_a_one_line_error(cli, tmp_path):
    parent_is_a_file = tmp_path / "file"
    parent_is_a_file.write_text("")
    for out in ("/proc/nope", str(parent_is_a_file / "sub")):
        proc = cli("experiment", "knob", "--duration", "1", "--out", out)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("tentacle: error: ") and proc.stderr.count("\n") == 1, proc.stderr
        assert out in proc.stderr


def test_bad_input_from_a_real_process_is_one_line_and_status_2():
    """The user's real path for errors: a fresh process prints one line, no traceback."""
    proc = run("sim", "--n", "0")
    assert proc.returncode == 2
    assert proc.stderr == "tentacle: error: population size must be a positive integer, got 0\n"
