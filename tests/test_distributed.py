"""One simulation over several processes (sims._distributed, tentacle._processes): real
jax.distributed jobs on 127.0.0.1, against the single-process run."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import warnings

import pytest
import rerun as rr

import sims
from sims.internal import distributed
from tentacle.internal import parse_processes, strip_flag, with_device_count, worker_environment
from tests.helpers import free_port, run, wait_until

SIM = ("sim", "--actuators", "600", "--duration", "1.5", "--seed", "4", "--json")


def test_process_group_from_flags_or_environment():
    assert sims.process_group(environ={}) is None
    env = {sims.ENV_COORDINATOR: "10.0.0.2:1234", sims.ENV_NUM_PROCESSES: "4", sims.ENV_PROCESS_ID: "3"}
    assert sims.process_group(environ=env) == sims.ProcessGroup("10.0.0.2:1234", 4, 3)
    # flags win over the environment
    assert sims.process_group("127.0.0.1:9", 2, 0, environ=env) == sims.ProcessGroup("127.0.0.1:9", 2, 0)


@pytest.mark.parametrize("kwargs, message", [
    (dict(coordinator="127.0.0.1:9"), "missing: num_processes, process_id"),
    (dict(coordinator="nohost", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator="h:99999", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator="h:9", num_processes=0, process_id=0), ">= 1"),
    (dict(coordinator="h:9", num_processes=2, process_id=2), "0..1"),
    (dict(coordinator="h:9", num_processes="two", process_id=0), "integers"),
])
def test_a_bad_process_group_is_a_clear_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        sims.process_group(environ={}, **kwargs)


# Both processes join; with `die`, process 1 is then SIGKILLed without saying it stopped (as
# when a worker of a job is killed), and process 0 times stop_together.
_STOP_TOGETHER = """
import os, signal, sys, time
import jax
from sims.internal import distributed
group = distributed.ProcessGroup(sys.argv[1], 2, int(sys.argv[2]))
distributed.initialize_processes(group)
assert len(jax.devices()) == 2  # the backend is up in both (it joins them), as in a running job
if group.process_id == 1 and sys.argv[3] == "die":
    os.kill(os.getpid(), signal.SIGKILL)
t0 = time.monotonic()
done = distributed.stop_together(timeout_s=20.0)
print(done, round(time.monotonic() - t0, 3), flush=True)
os._exit(0)
"""


@pytest.mark.slow
@pytest.mark.parametrize("how", ["both", "die"])
def test_stop_together_waits_for_a_stopping_peer_and_not_for_a_killed_one(how):
    coordinator = f"127.0.0.1:{free_port()}"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1",
               **{distributed.ENV_BIND: coordinator})
    procs = [subprocess.Popen([sys.executable, "-c", _STOP_TOGETHER, coordinator, str(i), how], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    try:
        outs = [p.communicate(timeout=60) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert outs[0][0].strip(), outs[0][1][-2000:]  # process 0 reached its report (not aborted by the service)
    done, took = outs[0][0].split()
    if how == "both":
        assert [p.returncode for p in procs] == [0, 0], outs
        assert outs[1][0].split()[0] == done == "True"
    else:  # the killed peer (a zombie until communicate reaped it) ends the wait at once, not after 20 s
        assert procs[1].returncode == -signal.SIGKILL
        assert done == "False" and float(took) < 5.0, outs[0][1][-2000:]


def test_processes_flag_parsing_and_worker_environment():
    assert parse_processes("auto") == len(os.sched_getaffinity(0)) and parse_processes("3") == 3
    for bad in ("0", "-1", "x", ""):
        with pytest.raises(ValueError, match="--processes must be a positive integer or auto"):
            parse_processes(bad)
    assert strip_flag(["sim", "--processes", "2", "--json"], "--processes") == ["sim", "--json"]
    assert strip_flag(["sim", "--processes=2"], "--processes") == ["sim"]
    env = worker_environment("127.0.0.1:5", 2, 1, {"XLA_FLAGS": "--xla_force_host_platform_device_count=8 --foo"})
    assert env["XLA_FLAGS"] == "--foo --xla_force_host_platform_device_count=1"
    assert (env[sims.ENV_COORDINATOR], env[sims.ENV_NUM_PROCESSES], env[sims.ENV_PROCESS_ID]) == ("127.0.0.1:5", "2", "1")


def test_cli_rejects_mixed_or_bad_job_flags(cli):
    result = cli("sim", "--actuators", "4", "--processes", "2", "--coordinator", "127.0.0.1:9",
                 "--num-processes", "2", "--process-id", "0")
    assert result.returncode == 2 and "--processes starts a job of its own" in result.stderr
    result = cli("sim", "--actuators", "4", "--processes", "none")
    assert result.returncode == 2 and "tentacle: error: --processes must be" in result.stderr
    result = cli("sim", "--actuators", "4", "--coordinator", "127.0.0.1:9")
    assert result.returncode == 2 and "missing: num_processes, process_id" in result.stderr
    result = cli("experiment", "ident", "--processes", "2")
    assert result.returncode == 2 and "experiment ident is one small fit" in result.stderr


def _actuator_parts(path):
    """Entity -> recorded rows of one part of the recording."""
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in rr.chunk.RrdReader(str(path)).stream():
            if not chunk.is_static and str(chunk.entity_path).startswith("/actuators"):
                rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    return rows


@pytest.mark.slow
def test_two_processes_started_as_on_two_hosts_equal_the_single_process_run_bit_for_bit(cli, tmp_path):
    """The multi-host form (--coordinator/--num-processes/--process-id), on 127.0.0.1, against
    the same command run in this process (the suite's two devices, conftest)."""
    single = cli(*SIM, "--out", str(tmp_path / "one"))
    assert single.returncode == 0, single.stderr
    coordinator = f"127.0.0.1:{free_port()}"
    # one device per "host": 2 in the mesh; the suite's other XLA flags as in the single run
    env = dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0",
               XLA_FLAGS=with_device_count(os.environ["XLA_FLAGS"], 1))
    logs = [(tmp_path / f"out-{i}.txt", tmp_path / f"err-{i}.txt") for i in (0, 1)]  # files: no pipe fills up
    procs = []
    try:
        for i, (out, err) in enumerate(logs):
            with open(out, "w") as fo, open(err, "w") as fe:
                procs.append(subprocess.Popen([sys.executable, "-m", "tentacle", *SIM, "--out", str(tmp_path / "two"),
                                               "--coordinator", coordinator, "--num-processes", "2",
                                               "--process-id", str(i)], stdout=fo, stderr=fe, env=env))
        for p in procs:
            p.wait(timeout=240)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    outs = [(out.read_text(), err.read_text()) for out, err in logs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][1] + outs[1][1]
    assert outs[1][0] == ""  # process 0 reports for the job
    one, two = json.loads(single.stdout), json.loads(outs[0][0])
    assert two["actuators"] == one["actuators"]  # every metric of all 600 actuators, bit for bit
    parts = [tmp_path / "two" / f"sim.p{i}.rrd" for i in (0, 1)]
    assert two["rrd"] == str(parts[0]) and not (tmp_path / "two" / "sim.rrd").exists()
    rows = [_actuator_parts(p) for p in parts]
    # each process recorded its own 300 actuators (5 signals each), 1.5 s at 40 Hz
    assert {int(e.split("/")[2]) for e in rows[0]} == set(range(300))
    assert {int(e.split("/")[2]) for e in rows[1]} == set(range(300, 600))
    assert all(v == 60 for r in rows for v in r.values()) and len(rows[0]) == len(rows[1]) == 300 * 5
    merged = tmp_path / "merged.rrd"
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    merge = subprocess.run([rerun, "rrd", "merge", *map(str, parts), "-o", str(merged)], capture_output=True,
                           text=True, timeout=120)
    assert merge.returncode == 0, merge.stderr
    assert len(_actuator_parts(merged)) == 600 * 5


@pytest.mark.slow
def test_processes_flag_runs_an_experiment_as_one_job_with_the_same_result(cli):
    args = ("experiment", "sine", "--actuators", "1,2", "--duration", "2", "--json")
    job, single = run(*args, "--processes", "2"), cli(*args)
    assert single.returncode == 0 and job.returncode == 0, single.stderr + job.stderr
    one, two = json.loads(single.stdout), json.loads(job.stdout)
    assert two["results"] == one["results"] and len(one["results"]) > 0


def _recorded(part) -> bool:
    """The worker has appended to its part of the recording beyond its declarations: it is
    writing its first 5 s chunk (200 actuators x 5 signals x 200 samples: about 5.5 MB; the
    declarations before it about 1.0 MB in a 400-actuator job). A
    worker that has simulated its whole run has already moved the part to its final name."""
    for path in (part, part.with_name(part.name.removesuffix(".part"))):
        try:
            if path.stat().st_size > 3_500_000:
                return True
        except OSError:
            pass
    return False


def _pinned(pid: int) -> bool:
    """The process runs on one core only (a worker pins itself right after asking for PDEATHSIG)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            allowed = next(line for line in f if line.startswith("Cpus_allowed_list:")).split()[1]
    except (OSError, StopIteration):
        return False
    return "," not in allowed and "-" not in allowed


def _children(pid: int) -> list:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


@contextlib.contextmanager
def _job(out, capture: bool = True):
    """A 600 s `sim --actuators 400 --processes 2` job writing into ``out`` (long enough to
    run well past the moment each test ends it); yields
    ``(launcher, workers)`` once both workers exist. Whatever is still running at the end,
    launcher or worker, is killed by its PID."""
    pipe = subprocess.PIPE if capture else subprocess.DEVNULL
    launcher = subprocess.Popen([sys.executable, "-m", "tentacle", "sim", "--actuators", "400", "--duration",
                                 "600", "--processes", "2", "--no-progress", "--out", str(out)],
                                stdout=pipe, stderr=pipe, text=True,
                                env=dict(os.environ, JAX_PLATFORMS="cpu", RERUN_ANALYTICS="0"))
    workers = []
    try:
        assert wait_until(lambda: len(_children(launcher.pid)) == 2, 30)
        workers += _children(launcher.pid)
        yield launcher, workers
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        for pid in workers:
            if not distributed.process_gone(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_a_worker_that_dies_ends_the_job_with_a_clear_error_and_no_process_left(tmp_path):
    with _job(tmp_path) as (launcher, workers):
        # both are simulating (they recorded their first chunks) before one is killed
        assert wait_until(lambda: all(_recorded(tmp_path / f"sim.p{i}.rrd.part") for i in (0, 1)), 120)
        os.kill(workers[1], signal.SIGKILL)
        t0 = time.monotonic()
        _, err = launcher.communicate(timeout=60)
        took = time.monotonic() - t0
        gone = all(distributed.process_gone(pid) for pid in workers)
    assert launcher.returncode == 2, err
    assert "tentacle: error: worker 1 of 2 was killed by signal 9; the other workers were stopped" in err
    assert took < 30.0
    assert gone
    # worker 0 keeps what it recorded: under the final name when it could stop as a command does
    # on SIGTERM, else (stuck with its dead peer, then killed) in the .part it was writing
    part = next(p for p in (tmp_path / "sim.p0.rrd", tmp_path / "sim.p0.rrd.part") if p.exists())
    assert _actuator_parts(part).get("/actuators/0/x_deg", 0) >= 5 * 40  # its first 5 s chunk at least


@pytest.mark.slow
def test_a_sigkilled_launcher_takes_its_workers_with_it(tmp_path):
    with _job(tmp_path, capture=False) as (launcher, workers):
        # once each worker has pinned itself it has asked for the signal (same call, just before)
        assert wait_until(lambda: all(_pinned(pid) for pid in workers), 60)
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait()
        # long before the job could end on its own: SIGTERM from Linux (PR_SET_PDEATHSIG)
        assert wait_until(lambda: all(distributed.process_gone(pid) for pid in workers), 10)


@pytest.mark.slow
def test_ctrl_c_stops_every_worker(tmp_path):
    with _job(tmp_path) as (launcher, workers):
        assert wait_until(lambda: all(_recorded(tmp_path / f"sim.p{i}.rrd.part") for i in (0, 1)), 120)
        os.kill(launcher.pid, signal.SIGINT)
        _, err = launcher.communicate(timeout=60)
        gone = all(distributed.process_gone(pid) for pid in workers)
    assert launcher.returncode == 130, err
    assert "tentacle: interrupted" in err
    assert gone
    # each worker stopped as one command does: its part of the recording under its final name
    assert all((tmp_path / f"sim.p{i}.rrd").exists() for i in (0, 1))


@pytest.mark.slow
def test_bench_sim_processes_json(cli):
    result = cli("bench", "sim", "--processes", "1,2", "--sizes", "64", "--duration", "0.2",
                 "--numpy-duration", "0.05", "--repeats", "2", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)["results"]
    assert [(r["n_actuators"], r["processes"]) for r in rows] == [(64, 1), (64, 2)]
    for r in rows:
        assert r["actuator_steps_per_s"] > 0 and r["finite"] and len(r["round_speedups"]) == 2
        assert r["backend"] == "cpu" and r["device_memory"] is None  # a CPU has no device memory to report
    assert rows[0]["speedup_vs_one_process"] == 1.0
    assert rows[1]["devices"] == 2


@pytest.mark.slow
def test_the_tentacle_sim_as_a_job_of_two_processes_reports_what_one_process_does(cli, tmp_path):
    # 3 segments compile much faster than 8; the knob plans in angle space (no IK to wait for)
    args = ("sim", "--duration", "3", "--batch", "2", "--segments", "3", "--trajectory", "knob", "--json")
    job = run(*args, "--out", str(tmp_path / "two"), "--processes", "2")
    single = cli(*args, "--out", str(tmp_path / "one"))  # the one-process run, in this process
    assert single.returncode == 0 and job.returncode == 0, single.stderr + job.stderr
    one, two = json.loads(single.stdout), json.loads(job.stdout)
    for key in ("parameters", "segments", "tip_rms_mm", "tip_rms_mm_distribution"):
        assert two[key] == one[key], key
    assert (tmp_path / "two" / "tentacle.rrd").stat().st_size > 0 and (tmp_path / "two" / "tentacle.png").exists()
