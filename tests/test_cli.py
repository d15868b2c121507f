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
                 ("--angles-csv", str(tmp_path / "sim.png")), ("--actuators", "4", "--coupling", "full")):
        proc = cli("sim", *args, "--out", str(tmp_path))
        assert proc.returncode == 2 and proc.stderr.startswith("tentacle: error: "), (args, proc.stderr)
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


# ---- Reliability: outputs probed for real, every flag acting or refused, finite results, memory, signals.

#: A tentacle run that plans in a moment (no IK) and runs the programs other tests compile.
QUICK_TENTACLE = ("--segments", "2", "--trajectory", "knob", "--duration", "2.5", "--coupling", "none")


def test_outputs_that_cannot_be_written_are_refused_before_the_run(cli, tmp_path):
    """Root passes every `os.access` check, and /proc refuses files whatever its permission bits
    say: each output is probed by creating (and removing) its temporary file, so the run is
    refused before it simulates, naming the flag, and the previous outputs stay as they were."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "tentacle.rrd").write_bytes(b"the previous run")
    regular = tmp_path / "regular"
    regular.write_text("")
    trace = tmp_path / "a.csv"
    trace.write_text("t,u,x,segment\n0,0,0,1\n")
    cases = [
        (("sim", *QUICK_TENTACLE, "--out", str(out), "--png", "/proc/x.png"), "--png /proc/x.png"),
        (("sim", *QUICK_TENTACLE, "--out", str(out), "--rrd", "/proc/x.rrd"), "--rrd /proc/x.rrd"),
        (("sim", *QUICK_TENTACLE, "--out", str(out), "--rrd", str(regular / "x.rrd")), f"{regular} is a file"),
        (("sim", *QUICK_TENTACLE, "--out", "/proc/self"), "--out /proc/self: cannot create a file in /proc/self"),
        (("sim", "--actuators", "2", "--duration", "1", "--out", "/proc/self"), "--out /proc/self"),
        (("experiment", "knob", "--duration", "1", "--out", "/proc/self"), "--out /proc/self"),
        (("experiment", "ident", "--out", "/proc/self"), "--out /proc/self"),
        (("fit", str(trace), "--plot", "/proc/fit.png"), "--plot /proc/fit.png"),
        (("fit", str(trace), "--write-config", str(regular / "s.toml")), "--write-config"),
    ]
    for args, message in cases:
        proc = cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.startswith("tentacle: error: ") and proc.stderr.count("\n") == 1, proc.stderr
        assert message in proc.stderr, (args, proc.stderr)
    assert (out / "tentacle.rrd").read_bytes() == b"the previous run"
    assert sorted(p.name for p in out.iterdir()) == ["tentacle.rrd"]  # no probe, no .part left behind


def test_two_outputs_with_one_path_or_an_output_over_an_input_are_refused(cli, tmp_path):
    x = tmp_path / "x"
    trace = tmp_path / "a.csv"
    trace.write_text("t,u,x,segment\n0,0,0,1\n")
    cases = [
        (("sim", *QUICK_TENTACLE, "--out", str(tmp_path), "--rrd", str(x), "--png", str(x)), "are the same file"),
        (("sim", *QUICK_TENTACLE, "--out", str(tmp_path), "--rrd", str(x) + ".part", "--png", str(x)), "collide"),
        (("sim", *QUICK_TENTACLE, "--out", str(tmp_path), "--png", str(tmp_path / "tentacle.rrd")), "same file"),
        (("fit", str(trace), "--plot", str(x), "--write-config", str(tmp_path / "." / "x")), "are the same file"),
        (("fit", str(trace), "--plot", str(trace)), "would overwrite the input"),
    ]
    for args, message in cases:
        proc = cli(*args)
        assert proc.returncode == 2 and message in proc.stderr and proc.stderr.count("\n") == 1, (args, proc.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]


def test_a_killed_runs_partial_recording_is_kept_by_the_probe(cli, tmp_path):
    """The probe creates `<output>.part` only where there is none: a killed run's partial
    recording (what it simulated) is left as it was by a run that is then refused."""
    (tmp_path / "tentacle.rrd.part").write_bytes(b"what a killed run recorded")
    proc = cli("sim", *QUICK_TENTACLE, "--out", str(tmp_path), "--png", "/proc/x.png")
    assert proc.returncode == 2 and "--png /proc/x.png" in proc.stderr
    assert (tmp_path / "tentacle.rrd.part").read_bytes() == b"what a killed run recorded"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tentacle.rrd.part"]


@pytest.mark.parametrize("args, message", [
    (("sim", "--gamma", "1e39"), "gamma = 3.28e+42 (from gamma_paper = 1e+39) is too large"),
    (("sim", "--bm", "0"), "--bm must be > 0"),
    (("sim", "--bm", "1e39"), "--bm = 1e+39 is too large"),
    (("sim", "--seed", "-1"), "--seed must be an integer in 0..4294967295"),
    (("sim", "--duration", "1e9"), "--duration = 1e+09 s is"),
    (("sim", "--trajectory", "circle", "--angles-csv", "a.csv"), "--trajectory circle and --angles-csv"),
    (("sim", "--segments", "x"), "argument --segments: invalid int value: 'x' (see `tentacle sim --help`)"),
    (("bench", "tentacle", "--duration", "x"), "argument --duration: invalid float value: 'x'"),
    (("kin", "--angles", "1,x"), "--angles must be comma-separated numbers, got '1,x'"),
    (("bench", "sim", "--sizes", "1,x"), "'x' is not an integer"),
    (("bench", "tentacle", "--couplings", ""), "--couplings is empty"),
    (("bench", "tentacle", "--couplings", "full,,gravity"), "--couplings has an empty entry"),
    (("bench", "tentacle", "--couplings", "fall"), "--couplings: unknown 'fall'"),
    (("bench", "tentacle", "--batches", ","), "--batches is empty"),
    (("bench", "sim", "--sizes", ""), "--sizes is empty"),
    (("bench", "grad", "--checkpoint", ""), "--checkpoint is empty"),
    (("bench", "fit", "--scipy-n", "0"), "--scipy-n must be an integer in 1..1024, got 0"),
    (("experiment", "sine", "--actuators", ""), "--actuators is empty"),
    (("experiment", "ident", "--actuators", ","), "--actuators is empty"),
    (("experiment", "step", "--actuators", "1,4"), "--actuators: unknown actuator '4'"),
    (("bench", "tentacle", "--duration", "inf"), "--duration must be finite"),
    (("bench", "tentacle", "--numpy-duration", "inf"), "--numpy-duration must be finite"),
    (("bench", "tentacle", "--duration", "1e9"), "--duration = 1e+09 s is 1000000000000 ticks"),
    (("bench", "sim", "--sizes", "1", "--numpy-duration", "inf"), "--numpy-duration must be finite"),
    # what a run would need against what the machine has, before anything is allocated
    (("sim", "--segments", "4096", "--trajectory", "knob"), "GiB, and this machine has"),
    (("sim", "--batch", "10000000"), "records"),
    (("bench", "tentacle", "--duration", "1e6", "--batches", "1000"), "GiB, and this machine has"),
    (("bench", "sim", "--sizes", "100000000", "--duration", "10"), "GiB, and this machine has"),
    (("bench", "fit", "--n", "100000000"), "GiB, and this machine has"),
])
def test_every_flag_acts_or_is_refused_in_one_line(cli, args, message):
    proc = cli(*args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("tentacle: error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert message in proc.stderr, proc.stderr


def test_a_result_with_no_finite_error_is_never_reported_with_exit_0(cli, tmp_path, monkeypatch):
    """A run that diverged (NaN errors) fails with one line and writes nothing, through each
    command's own path (the library calls stand in for a diverged simulation)."""
    from types import SimpleNamespace

    import sims
    import tentacle
    import tentacle.bench

    nan = float("nan")
    for name in ("tentacle.rrd", "tentacle.png", "sim.rrd", "sim.png"):
        (tmp_path / name).write_bytes(b"the previous run")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    summary = {"tip_rms_mm": {"mrac": nan, "open_loop": 29.2}, "segments": []}
    monkeypatch.setattr(tentacle, "run_tentacle_sim", lambda plan, progress=None: SimpleNamespace(summary=summary))
    proc = cli("sim", *QUICK_TENTACLE, "--out", str(tmp_path))
    assert proc.returncode == 2 and "the tip RMS error with MRAC is nan" in proc.stderr, proc.stderr

    def diverged(plan, progress=None, on_chunk=None):  # the first chunk of a diverging population
        t = np.arange(200) / 40.0
        fields = {k: np.zeros((2, 200)) for k in ("x", "x_m", "reference", "theta", "duty")}
        fields["x"][1, 150:] = nan
        on_chunk(t, fields)
    monkeypatch.setattr(sims, "run_sim", diverged)
    proc = cli("sim", "--actuators", "2", "--duration", "10", "--out", str(tmp_path))
    assert proc.returncode == 2 and "the simulation diverged before 5.0 s (x not finite)" in proc.stderr, proc.stderr

    monkeypatch.setitem(sims.EXPERIMENTS, "knob", lambda **kw: SimpleNamespace(
        results=[dict(actuator="1", rms_model_deg=nan, rms_reference_deg=1.0)], parameters={}))
    proc = cli("experiment", "knob", "--out", str(tmp_path))
    assert proc.returncode == 2 and "rms_model_deg is nan" in proc.stderr, proc.stderr

    fit = SimpleNamespace(segment=3, a1=nan, a2=400.0, b=100.0, delay_s=0.05, rms=0.01)
    monkeypatch.setattr(tentacle, "fit_files", lambda *a, **k: SimpleNamespace(fits=[fit]))
    proc = cli("fit", str(tmp_path / "sim.png"), "--plot", str(tmp_path / "fit.png"))
    assert proc.returncode == 2 and "the fit of segment 3: a1 is nan" in proc.stderr, proc.stderr

    def bench(progress=None, **kwargs):
        progress(dict(coupling="full", n_tentacles=1, n_segments=8, segment_steps_per_s=1.0,
                      numpy_segment_steps_per_s=1.0, ratio=1.0, compile_s=1.0, finite=False))
    monkeypatch.setattr(tentacle.bench, "bench_tentacle", bench)
    proc = cli("bench", "tentacle", "--json")
    assert proc.returncode == 2 and "the simulated angles is nan" in proc.stderr and proc.stdout == "", proc.stderr
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after.pop("sim.rrd.part").startswith(b"RRF2")  # the diverged run's chunks, never named sim.rrd
    assert after == before


def test_sigterm_while_jax_compiles_ends_the_command_at_once(cli, tmp_path, monkeypatch):
    """XLA compiling holds its thread in C++, where Python runs no signal handler: the command
    compiles and simulates in a worker thread, so SIGTERM ends it at once all the same (before,
    it waited for the compile: 13.8 s at 24 segments, then crashed at exit with status 139)."""
    import jax
    import jax.numpy as jnp

    import tentacle

    salt = float(time.time_ns() % 1_000_003)  # a constant of the program: never compiled (nor cached) before

    def chain(x):
        for i in range(60):  # a program XLA takes a second or more to compile (under either fusion emitter)
            x = jnp.tanh(x @ x.T * (salt + i))[:, :64] + jnp.sort(x, axis=0)
        return x

    compiling, lock, state = threading.Event(), threading.Lock(), {}

    def run_tentacle_sim(plan, progress=None):
        lowered = jax.jit(chain).lower(jnp.ones((64, 64)))
        compiling.set()
        lowered.compile()
        state["compiled"] = time.perf_counter()
        raise AssertionError("the compile outlived the signal")

    def terminate():
        compiling.wait(60)
        time.sleep(0.2)
        with lock:  # only into the command, while XLA still compiles
            if "compiled" not in state and "returned" not in state:
                state["sent"] = time.perf_counter()
                os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(tentacle, "run_tentacle_sim", run_tentacle_sim)
    killer = threading.Thread(target=terminate, daemon=True)
    killer.start()
    proc = cli("sim", *QUICK_TENTACLE, "--out", str(tmp_path))
    with lock:
        state["returned"] = time.perf_counter()
    killer.join()
    assert "sent" in state, "XLA compiled the program before the signal could be sent"
    assert proc.returncode == 143, proc.stderr
    assert proc.stderr.strip() == "tentacle: terminated after starting the tentacle run; nothing was written"
    assert state["returned"] - state["sent"] < 1.0
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    # The abandoned worker ends once its compile returns (the interpreter must not shut down under it).
    for worker in [t for t in threading.enumerate() if t.name.startswith("tentacle-")]:
        worker.join(120)
        assert not worker.is_alive()
    assert state["compiled"] > state["returned"]  # the command ended while XLA was still compiling


def test_a_rejected_run_changes_no_file_of_a_previous_run(cli, tmp_path, monkeypatch):
    """Each command, given an argument that fails validation, in a directory holding a previous
    run's outputs (and a killed run's partial recording): every file keeps its bytes and mtime."""
    out = tmp_path / "tentacle-out"
    out.mkdir()
    names = ("tentacle.rrd", "tentacle.png", "sim.rrd", "sim.rrd.part", "sim.png", "ident-steps.csv",
             "knob_theta.png", "fit.png", "segments.toml")
    for i, name in enumerate(names):
        (out / name).write_bytes(f"the previous run's {name}".encode())
        os.utime(out / name, ns=(1_000_000_000_000_000_000 + i, 1_000_000_000_000_000_000 + i))
    trace = tmp_path / "steps.csv"
    trace.write_text("t,u,x,segment\n0,0,0,1\n0.001,30,0,1\n")
    os.utime(trace, ns=(1_000_000_000_000_000_000, 1_000_000_000_000_000_000))
    monkeypatch.chdir(tmp_path)

    def state():
        return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(tmp_path.rglob("*")) if p.is_file()}

    before = state()
    for args in (("sim", "--segments", "0"), ("sim", "--gamma", "1e39"), ("sim", "--rrd", "x", "--png", "x"),
                 ("sim", "--actuators", "4", "--duration", "inf"), ("sim", "--actuators", "4", "--bm", "0"),
                 ("experiment", "knob", "--actuators", "1,2", "--out", str(out)),
                 ("experiment", "ident", "--actuators", "", "--out", str(out)),
                 ("fit", str(trace), "--plot", str(out / "fit.png"), "--write-config", str(out / "fit.png")),
                 ("fit", str(trace), str(tmp_path / "none.csv"), "--plot", str(out / "fit.png")),
                 ("kin", "--angles", "1,2"), ("ik", "--tip", "0,0"),
                 ("bench", "tentacle", "--couplings", "")):
        proc = cli(*args)
        assert proc.returncode == 2 and proc.stderr.startswith("tentacle: error: "), (args, proc.stderr)
        assert proc.stderr.count("\n") == 1, (args, proc.stderr)
    assert state() == before
