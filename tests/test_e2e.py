"""End to end: the ``tentacle`` command in a fresh process, the way a user runs it, signals and all."""

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import pytest
import rerun as rr

from tests.helpers import run


@pytest.mark.slow
def test_sim_main_job_writes_rrd_and_png(tmp_path):
    """The main job as a user's shell starts it: no XLA flags from the suite, so XLA compiles
    it as it does for a user (the suite's own flags are in tests/conftest.py)."""
    proc = run("sim", "--actuators", "8", "--duration", "6", "--out", str(tmp_path), product_xla=True)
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


def theta_rows(rrd) -> int:
    """Recorded samples of actuator 0's theta in a ``.rrd`` (a killed writer leaves no footer: scan it)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = list(rr.chunk.RrdReader(str(rrd)).stream())
    return sum(c.num_rows for c in chunks if str(c.entity_path) == "/actuators/0/theta" and not c.is_static)


def rrd_verifies(rrd) -> bool:
    verify = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=120)
    return verify.returncode == 0


def start_long_sim(out, *extra):
    """A 600 s run of 256 actuators, started the way a user starts it; returns once 6 MB (a few 5 s chunks) are recorded."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0")
    proc = subprocess.Popen([sys.executable, "-m", "tentacle", "sim", "--actuators", "256", "--duration", "600",
                             "--no-progress", "--out", str(out), *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    partial = out / "sim.rrd.part"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not partial.exists() or partial.stat().st_size < 6_000_000):
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    return proc


@pytest.mark.slow
def test_killed_sim_keeps_what_it_recorded(tmp_path):
    """SIGKILL in the middle of a long run: the chunks recorded so far stay readable, in sim.rrd.part."""
    proc = start_long_sim(tmp_path)
    try:
        assert proc.poll() is None, "the run finished before it could be killed"
    finally:
        proc.kill()
        proc.communicate()
    rows = theta_rows(tmp_path / "sim.rrd.part")
    assert rows >= 200 and rows % 200 == 0  # whole 5 s chunks at 40 Hz
    assert rows < 600 * 40
    assert not (tmp_path / "sim.rrd").exists()  # never a half-written file under the final name


@pytest.mark.slow
@pytest.mark.parametrize("sig, status, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_ctrl_c_and_sigterm_stop_with_one_line_and_a_verified_recording(tmp_path, sig, status, word):
    proc = start_long_sim(tmp_path)
    try:
        assert proc.poll() is None, "the run finished before it could be stopped"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == status, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"tentacle: {word} after ") and "of 600 s simulated" in lines[0]
    assert "no PNG was written" in lines[0] and "Traceback" not in err
    rrd = tmp_path / "sim.rrd"
    assert rrd_verifies(rrd) and not (tmp_path / "sim.rrd.part").exists()
    assert theta_rows(rrd) >= 200 and not (tmp_path / "sim.png").exists()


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
    # in this process: the fit's own fresh processes are the compilation cache's test below
    proc = cli("fit", str(csv), "--json", "--plot", str(tmp_path / "fit.png"),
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

    from tentacle import read_segment_config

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
def test_fit_keeps_compiled_programs_between_runs_and_off_disables_it(cli, tmp_path):
    from tentacle.internal import CACHE_MAX_BYTES

    proc = cli("experiment", "ident", "--out", str(tmp_path), "--json", "--actuators", "1")
    assert proc.returncode == 0, proc.stderr
    csv = str(tmp_path / "ident-steps.csv")
    cache = tmp_path / "cache"
    env = {"TENTACLE_JAX_CACHE": str(cache)}
    # A cache past its bound loses its least recently used programs first: here a stale one
    # (a sparse file: no disk space), while a file that is not a program stays.
    cache.mkdir()
    stale, other = cache / "jit_stale-00-cache", cache / "notes.txt"
    with open(stale, "wb") as f:
        f.truncate(CACHE_MAX_BYTES + 1)
    os.utime(stale, (1e9, 1e9))
    other.write_text("kept")
    first = run("fit", csv, "--json", env=env)
    assert first.returncode == 0, first.stderr
    assert not stale.exists() and other.exists()
    entries = set(p.name for p in cache.iterdir()) - {other.name}
    assert entries  # the fit's programs are on disk
    second = run("fit", csv, "--json", env=env)
    assert second.returncode == 0, second.stderr
    assert json.loads(second.stdout)["segments"] == json.loads(first.stdout)["segments"]  # same numbers
    # off: a fresh process (whose JAX has no cache configured yet) compiles and writes nothing
    xdg = tmp_path / "xdg"
    short = ("sim", "--actuators", "1", "--duration", "0.05", "--json", "--out", str(tmp_path / "sim"))
    assert run(*short, env={"TENTACLE_JAX_CACHE": "off", "XDG_CACHE_HOME": str(xdg)}).returncode == 0
    assert not (xdg / "tentacle").exists()  # (matplotlib keeps its font list there)


def test_the_compilation_cache_directory_from_the_environment(monkeypatch, tmp_path):
    from tentacle.cli import compilation_cache_dir

    monkeypatch.delenv("TENTACLE_JAX_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compilation_cache_dir() == tmp_path / "tentacle" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compilation_cache_dir() == tmp_path / "home" / ".cache" / "tentacle" / "jax"
    for off in ("off", "OFF", "0", "none", ""):
        monkeypatch.setenv("TENTACLE_JAX_CACHE", off)
        assert compilation_cache_dir() is None
    monkeypatch.setenv("TENTACLE_JAX_CACHE", str(tmp_path / "mine"))
    assert compilation_cache_dir() == tmp_path / "mine"


def test_the_compilation_cache_keeps_its_most_recently_used_programs(tmp_path):
    from tentacle.internal import trim_compilation_cache

    assert trim_compilation_cache(tmp_path / "missing", 1) == 0
    for i in range(6):  # program i last used at time 1000 + i
        path = tmp_path / f"jit_p{i}-{i:02d}-cache"
        path.write_bytes(b"x" * 100)
        os.utime(path, (1000 + i, 1000 + i))
    os.utime(tmp_path / "jit_p0-00-cache", (2000, 1000))  # the oldest written, read last
    (tmp_path / "jit_p1-01-atime").write_bytes(b"x" * 500)  # not a program: neither counted nor removed
    assert trim_compilation_cache(tmp_path, 600) == 0  # within the bound: nothing removed
    assert trim_compilation_cache(tmp_path, 500) == 400  # past it: down to half of it, oldest used first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jit_p0-00-cache", "jit_p1-01-atime", "jit_p5-05-cache"]


def test_a_command_looks_at_the_cache_size_hourly(tmp_path):
    from tentacle import internal as _compile
    for i in range(3):
        (tmp_path / f"jit_p{i}-cache").write_bytes(b"x" * 100)
    assert _compile.trim_compilation_cache_now_and_then(tmp_path, 250) == 200  # never looked at: down to 125
    for i in range(3, 5):
        (tmp_path / f"jit_p{i}-cache").write_bytes(b"x" * 100)
    assert _compile.trim_compilation_cache_now_and_then(tmp_path, 250) == 0  # looked at just now: left alone
    stamp = tmp_path / ".tentacle-size-checked"
    old = stamp.stat().st_mtime - _compile.CACHE_CHECK_INTERVAL_S - 1
    os.utime(stamp, (old, old))
    assert _compile.trim_compilation_cache_now_and_then(tmp_path, 250) == 200  # an hour later: trimmed again
    assert _compile.trim_compilation_cache_now_and_then(tmp_path / "new", 250) == 0 and (tmp_path / "new").is_dir()


def test_bad_input_from_a_real_process_is_one_line_and_status_2():
    """The user's real path for errors: a fresh process prints one line, no traceback."""
    proc = run("sim", "--actuators", "0")
    assert proc.returncode == 2
    assert proc.stderr == "tentacle: error: population size must be a positive integer, got 0\n"


@pytest.mark.slow
def test_sigterm_ends_a_tentacle_run_at_once_with_status_143(tmp_path):
    """SIGTERM a few seconds into `tentacle sim` (planning, tracing or compiling a 16-segment loop:
    XLA holds its thread in C++ for seconds): the command ends within a second or two, with 143
    and one line. Before, it waited for the compile (13.8 s at 24 segments) and then crashed at
    exit (status 139): the interpreter's shutdown under XLA's threads."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0", TENTACLE_JAX_CACHE="off")
    proc = subprocess.Popen([sys.executable, "-m", "tentacle", "sim", "--segments", "16", "--trajectory", "knob",
                             "--duration", "30", "--batch", "8", "--no-progress", "--out", str(tmp_path / "out")],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(5.0)
        assert proc.poll() is None, proc.communicate()
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, err
    # Within a second or two on a quiet machine (`docs/benchmarks.md`); the bound only tells "at
    # once" from "after the compile and the 30 s run", which take minutes, on a starved machine too.
    assert took < 60.0, took
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("tentacle: terminated after ") and "nothing was written" in err, err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
