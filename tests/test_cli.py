"""The ``tentacle`` command in this process (``cli.main``): results, tables and every user error."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

import segment

EXPECTED_SINE_KEYS = {"actuator", "freq_hz", "gamma_paper", "rms_deg_mean", "rms_deg_std"}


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


def test_sim_json_summary(cli, tmp_path):
    proc = cli("sim", "--actuators", "4", "--duration", "3", "--json", "--out", str(tmp_path))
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
    (("sim", "--actuators", "0"), "population size must be a positive integer"),
    (("sim", "--actuators", "4", "--gamma", "-0.1"), "--gamma must be >= 0"),
    (("sim", "--actuators", "4", "--duration", "nan"), "must be finite"),
    (("bench", "sim", "--sizes", "0"), "--sizes entries must be a positive integer"),
    (("bench", "sim", "--sizes", "abc"), "--sizes must be comma-separated positive integers"),
    (("bench", "fit", "--n", "0"), "n must be a positive integer"),
    (("bench", "sim", "--sizes", "1", "--repeats", "0"), "repeats must be a positive integer"),
    (("bench", "sim", "--sizes", "1", "--numpy-duration", "0"), "--numpy-duration must be at least"),
    (("sim", "--actuators", "4", "--duration", "0.0004"), "shorter than one tick"),
    (("experiment", "theta", "--duration", "0.001"), "duration_s must be at least"),
    (("experiment", "sine", "--actuators", ","), "--actuators is empty"),
    (("sim", "--actuators", "4", "--seed", "-1"), "seed must be an integer in 0..4294967295 (32 bits), got -1"),
    (("sim", "--actuators", "4", "--seed", "4294967296"), "seed must be an integer in 0..4294967295"),
    (("experiment", "knob", "--seed", "-5"), "seed must be an integer in 0..4294967295"),
    (("sim", "--actuators", "4", "--gamma", "1e39"), "gamma = 3.28e+42 (from gamma_paper = 1e+39) is too large"),
    (("sim", "--actuators", "4", "--bm", "1e39"), "bm = 1e+39 is too large"),
    (("sim", "--actuators", "4", "--duration", "inf"), "--duration must be finite"),
    (("sim", "--actuators", "4", "--duration", "1e12"), "the tick counter holds at most 2147483647"),
    (("sim", "--actuators", "100000000"), "GiB, and this machine has"),
])
def test_cli_rejects_bad_input_with_a_clear_error(cli, args, message):
    proc = cli(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_rejected_run_leaves_the_previous_outputs_alone(cli, tmp_path):
    names = ("sim.png", "sim.rrd", "tentacle.png", "tentacle.rrd")
    for name in names:
        (tmp_path / name).write_bytes(b"the previous run")
    for args in (("--actuators", "4", "--duration", "0"), ("--actuators", "0"), ("--actuators", "4", "--gamma", "nan"),
                 ("--actuators", "4", "--seed", "-1"), ("--duration", "inf"), ("--duration", "1.5"),
                 ("--batch", "0"), ("--segments", "0"), ("--gamma", "-1"), ("--config", str(tmp_path / "none.toml")),
                 ("--angles-csv", str(tmp_path / "sim.png")), ("--actuators", "4", "--coupling", "full"),
                 ("--payload-gain", "2"), ("--feedforward", "two-channel", "--payload-gain", "-1")):
        proc = cli("sim", *args, "--out", str(tmp_path))
        assert proc.returncode == 2 and proc.stderr.startswith("tentacle: error: "), (args, proc.stderr)
        if "--payload-gain" in args:  # the library's payload_gain named by its flag
            assert proc.stderr.startswith("tentacle: error: --payload-gain"), proc.stderr
    for name in names:
        assert (tmp_path / name).read_bytes() == b"the previous run"
    assert sorted(p.name for p in tmp_path.iterdir()) == list(names)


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
    # The same trace as a recorder killed mid-write leaves it: the fit says what it left out.
    torn = tmp_path / "torn.csv"
    torn.write_bytes((tmp_path / "ident-steps.csv").read_bytes()[:-7])
    proc = cli("fit", str(torn), "--json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.startswith("tentacle: warning: ") and "the last row is cut short" in proc.stderr
    assert [row["segment"] for row in json.loads(proc.stdout)["segments"]] == [row["segment"] for row in payload["segments"]]


@pytest.mark.slow
def test_bench_fit_json_small(cli):
    # 4 segments: the population and the fit run the programs of test_sysid's step responses
    proc = cli("bench", "fit", "--json", "--n", "4", "--scipy-n", "4", "--repeats", "1")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["n_segments"] == 4 and report["samples_per_segment"] == 3000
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


def test_fit_refuses_the_same_file_twice_and_colliding_experiment_ids(cli, tmp_path):
    lines = ["t,u,x,segment,experiment"] + [f"{k * 1e-3},{30.0 if k > 10 else 0.0},{0.01 * (k > 20)},3,2000000"
                                             for k in range(40)]
    csv = tmp_path / "a.csv"
    csv.write_text("\n".join(lines))
    proc = cli("fit", str(csv), str(tmp_path / "." / "a.csv"))
    assert proc.returncode == 2 and "the same file is given twice" in proc.stderr
    proc = cli("fit", str(csv))
    assert proc.returncode == 2 and "experiment ids must stay below 1000000" in proc.stderr


def test_file_outputs_that_are_directories_are_refused_before_the_fit(cli, tmp_path):
    lines = ["t,u,x,segment"] + [f"{k * 1e-3},{30.0 if k > 10 else 0.0},{0.01 * (k > 20)},3" for k in range(40)]
    (tmp_path / "a.csv").write_text("\n".join(lines))
    for flag in ("--plot", "--write-config"):
        proc = cli("fit", str(tmp_path / "a.csv"), flag, str(tmp_path))
        assert proc.returncode == 2 and "the output is an existing directory" in proc.stderr, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]


@pytest.mark.slow
def test_ident_never_misses_by_many_standard_errors_without_saying_so(cli, tmp_path):
    """`experiment ident --seed 1` fits a linear model to a nonlinear plant: actuator 2's a1 lands
    10.9 standard errors from the truth. Wherever a1 lands more than 3 standard errors off, the
    fit must say its estimates may be biased beyond them."""
    proc = cli("experiment", "ident", "--json", "--seed", "1", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    missed = 0
    for row, truth in zip(payload["segments"], payload["truth"], strict=True):
        if abs(row["a1"] - truth["a1"]) > 3.0 * row["a1_std"]:
            missed += 1
            assert any("biased beyond their standard errors" in w for w in row["warnings"]), row
            assert row["std_kind"] == "newey-west"
    assert missed >= 1  # the case the test is about is still in the data


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_a_held_chunk_lands_after_the_whole_chunk_is_recorded(tmp_path, signum):
    """`sim --actuators` records each chunk and updates the interrupted note under
    `signals_held`: Ctrl-C or SIGTERM in the middle of the chunk's thousands of `send_columns`
    calls ends the command only after the last of them, so the note tells the truth."""
    import rerun as rr

    from tentacle.cli import Terminated, on_sigterm, signals_held
    from tentacle.viz import TraceRecorder

    n, rows = 400, 200  # 2000 send_columns calls
    fields = {k: np.zeros((n, rows)) for k in ("x", "x_m", "reference", "theta", "duty")}
    previous = {signal.SIGINT: signal.signal(signal.SIGINT, signal.default_int_handler),
                signal.SIGTERM: signal.signal(signal.SIGTERM, on_sigterm)}
    sent = threading.Event()
    try:
        with TraceRecorder(tmp_path / "sim.rrd", range(n)) as recorder:
            original = recorder._rec.send_columns
            calls = []

            def send_columns(*args, **kwargs):  # the real call; the signal arrives after the 10th
                calls.append(1)
                if len(calls) == 10:
                    os.kill(os.getpid(), signum)
                    sent.set()
                return original(*args, **kwargs)

            recorder._rec.send_columns = send_columns
            with pytest.raises(KeyboardInterrupt if signum == signal.SIGINT else Terminated):
                with signals_held():
                    recorder.append(np.arange(rows) / 40.0, fields)
                    time.sleep(0.05)  # a handler left in place would have run by now
                    finished = len(calls)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    assert sent.is_set() and finished == n * 5
    temporal = sum(c.num_rows for c in rr.chunk.RrdReader(str(tmp_path / "sim.rrd")).stream() if not c.is_static)
    assert temporal == n * 5 * rows


def test_library_errors_name_parameters_and_the_command_line_names_its_flags(cli, tmp_path):
    import tentacle

    with pytest.raises(segment.ParameterError, match="^n_segments must be a positive integer") as caught:
        tentacle.resize(tentacle.read_tentacle(), 0)
    assert caught.value.parameter == "n_segments"
    proc = cli("sim", "--segments", "0", "--out", str(tmp_path))
    assert proc.returncode == 2 and proc.stderr == "tentacle: error: --segments must be a positive integer, got 0\n"
    # a hint about a library argument reads as the flag that sets it
    flat = tmp_path / "flat.csv"
    t = np.arange(0, 1.0, 0.01)
    segment.write_trace(flat, segment.make_trace(t, np.full_like(t, 5.0), 0.01 * t, np.zeros(t.size, int),
                                                 np.zeros(t.size, int)))
    proc = cli("fit", str(flat))
    assert proc.returncode == 2 and "--model output-error" in proc.stderr and "model='" not in proc.stderr
