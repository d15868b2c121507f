"""The ``tentacle`` command's reliability (``cli.main`` in this process): outputs probed for real, every
flag acting or refused, finite results, memory estimates and signals while planning or compiling."""

import os
import signal
import threading
import time

import numpy as np
import pytest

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
