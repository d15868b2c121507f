"""Child processes: free loopback ports, stopping by PID, and ``--processes P`` jobs.

``--processes P`` on ``tentacle sim`` and ``tentacle experiment`` re-runs the same command
as P worker processes that form one ``jax.distributed`` job (:mod:`sims._distributed`)
with its coordinator on a free port of 127.0.0.1 (``tentacle bench sim --processes``
starts groups of :mod:`tentacle.bench._worker` the same way). Each worker is pinned to its
own core and given one XLA device; process 0 prints the result. The launcher waits for all
of them; a worker that fails ends the job: the others are stopped by PID (SIGTERM, then
SIGKILL) and the command fails with exit status 2, naming the worker. Ctrl-C and SIGTERM
are passed on to every worker, and none is left behind (a worker whose launcher dies gets
SIGTERM from Linux).

A command's other children (the nodes, recorder and bridge of ``tentacle demo``, the recorder
of ``coordinator --rrd``, the processes of ``bench link``, the firmware of software in the
loop) start behind :func:`follow_parent_command`: they follow their parent, also when it is
SIGKILLed, while a node a user starts by hand keeps running whatever happens to its
coordinator.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid

#: Seconds a child process gets to stop after SIGTERM before it is killed.
STOP_GRACE_S = 10.0
#: A command's exit status after Ctrl-C and after SIGTERM (128 + the signal, as a shell reports).
EXIT_INTERRUPTED, EXIT_TERMINATED = 128 + signal.SIGINT, 128 + signal.SIGTERM
#: Seconds the other workers of a failed job get to stop after SIGTERM.
FAILED_JOB_GRACE_S = 5.0
#: The core a worker pins itself to (a worker pins itself: a ``preexec_fn`` would fork a
#: parent that runs JAX's threads).
ENV_CORE = "TENTACLE_CORE"
#: A random id the launcher gives its workers (the recording id of a job's parts).
ENV_RUN_ID = "TENTACLE_RUN_ID"
#: The launcher's PID, which a worker checks is still its parent once it asked to be told of its death.
ENV_LAUNCHER = "TENTACLE_LAUNCHER_PID"
#: How often the launcher looks at its workers [s].
POLL_S = 0.05


#: What a child started by :func:`follow_parent_command` runs first, before it becomes the
#: command (``execvp``: the same PID): it asks Linux for SIGTERM when the thread that started
#: it ends (``PR_SET_PDEATHSIG``, kept across ``execve``), and leaves at once if its parent has
#: gone already (reparented: the signal would never come). Plain Python with ``-I -S``: a
#: few milliseconds, before any import of ours that a dead parent would wait for.
_FOLLOW_PARENT = (
    "import os, signal, sys\n"
    "if sys.platform.startswith('linux'):\n"
    "    import ctypes\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    os._exit(1)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def follow_parent_command(cmd) -> list:
    """``cmd`` behind a launcher that ties it to this process: the child gets SIGTERM when the
    thread that starts it ends (so start it from a thread that lives as long as the child
    should: the main thread), SIGKILL of this process included, and on SIGTERM every
    command of ours stops within a second (its loop ends at its next tick). Linux only; the
    plain command runs elsewhere, as before."""
    cmd = [str(c) for c in cmd]
    if not sys.platform.startswith("linux"):
        return cmd
    return [sys.executable, "-I", "-S", "-c", _FOLLOW_PARENT, str(os.getpid()), *cmd]


class WorkerError(RuntimeError):
    """A worker of a multi-process job failed; the others were stopped."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_processes(procs, grace_s: float = STOP_GRACE_S, first_signal: int = signal.SIGTERM) -> list:
    """Signal every process by PID (SIGTERM), wait up to ``grace_s``, SIGKILL what is left;
    returns the exit codes."""
    for p in procs:
        if p.poll() is None:
            try:
                os.kill(p.pid, first_signal)
            except ProcessLookupError:
                pass
    end = time.monotonic() + grace_s
    try:
        for p in procs:
            try:
                p.wait(timeout=max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
    except BaseException:  # a second Ctrl-C while waiting: no grace left, but nobody is left behind
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
        raise
    return [p.returncode for p in procs]


def usable_cores() -> list:
    """The CPU cores this process may run on, in order."""
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return list(range(os.cpu_count() or 1))


def parse_processes(text) -> int:
    """``--processes``: a positive integer or ``auto`` (one per usable core)."""
    if str(text).strip().lower() == "auto":
        return len(usable_cores())
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = 0
    if value < 1:
        raise ValueError(f"--processes must be a positive integer or auto, got {text!r}")
    return value


def strip_flag(argv: list, flag: str) -> list:
    """``argv`` without ``flag VALUE`` / ``flag=VALUE``."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == flag:
            skip = True
        elif not arg.startswith(flag + "="):
            out.append(arg)
    return out


def result_stream(quiet: bool = False):
    """A file for this worker's results (its real stdout; ``os.devnull`` when ``quiet``), with
    the C-level stdout sent to ``/dev/null``: gloo announces its connections there, which
    would corrupt a ``--json`` result or a worker's line protocol. Call before the job starts."""
    sys.stdout.flush()
    result_fd = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.close(null)
    if quiet:
        os.close(result_fd)
        return open(os.devnull, "w")  # noqa: SIM115 (for the life of this worker)
    return os.fdopen(result_fd, "w", buffering=1)


def pin_to_core(environ=None) -> int | None:
    """In a worker :func:`start_workers` started (``$TENTACLE_CORE`` set): pin this process to
    that core before JAX starts its threads, which then inherit it, and ask Linux for SIGTERM
    should the launcher die (a SIGKILLed launcher must not leave its workers running).
    Returns the core, or ``None`` in any other process."""
    value = (os.environ if environ is None else environ).get(ENV_CORE)
    if value is None:
        return None
    env = os.environ if environ is None else environ
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
        # a launcher that died before that call sent no signal: this worker is an orphan
        if env.get(ENV_LAUNCHER) and os.getppid() != int(env[ENV_LAUNCHER]):
            os._exit(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(value)})
    return int(value)


def with_device_count(xla_flags: str, count: int) -> str:
    """``xla_flags`` (an ``XLA_FLAGS`` value) asking for ``count`` host devices instead of any
    count it asked for, its other flags kept."""
    flags = [f for f in xla_flags.split() if not f.startswith("--xla_force_host_platform_device_count")]
    return " ".join(flags + [f"--xla_force_host_platform_device_count={int(count)}"])


def worker_environment(coordinator: str, processes: int, index: int, environ=None) -> dict:
    """The environment of worker ``index``: the job's ``TENTACLE_*`` variables and one XLA
    device (its one core)."""
    from sims import ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID
    from sims.internal import distributed

    env = dict(os.environ if environ is None else environ)
    env["XLA_FLAGS"] = with_device_count(env.get("XLA_FLAGS", ""), 1)
    env.update({ENV_COORDINATOR: coordinator, ENV_NUM_PROCESSES: str(processes), ENV_PROCESS_ID: str(index),
                distributed.ENV_BIND: coordinator,  # a job on this host listens on loopback only
                ENV_LAUNCHER: str(os.getpid())})
    return env


def start_workers(command: list, processes: int, *, stdin=None, stdout=None) -> list:
    """Start ``processes`` copies of ``command`` as one job on 127.0.0.1, worker ``i`` pinned
    to the ``i``-th usable core (cycling when there are more workers than cores). A job of
    one process is the plain command (every core, no job variables)."""
    if processes == 1:
        return [subprocess.Popen(command, stdin=stdin, stdout=stdout)]
    coordinator = f"127.0.0.1:{free_port()}"
    run_id = uuid.uuid4().hex
    cores = usable_cores()
    procs = []
    try:
        for i in range(processes):
            core = cores[i % len(cores)]
            env = worker_environment(coordinator, processes, i)
            env[ENV_CORE], env[ENV_RUN_ID] = str(core), run_id
            # Its own process group: a terminal's Ctrl-C reaches the launcher alone, which
            # passes it on once (twice would cut short a worker's orderly stop).
            procs.append(subprocess.Popen(command, env=env, stdin=stdin, stdout=stdout, process_group=0))
    except BaseException:
        stop_processes(procs)
        raise
    return procs


def finish_worker(status: int) -> int:
    """End a worker of a job: a worker that failed leaves at once (``os._exit``), since JAX
    would hold a normal exit until every peer has exited too; a successful one returns
    ``status`` and exits normally (the shutdown barrier lets the others finish).

    An interrupted job (Ctrl-C, SIGTERM: every worker was signalled) stops together: a
    worker's exit ends its heartbeats (process 0's takes the coordination service down),
    and the service then aborts any peer still closing its recording, so each first waits
    for the others to have closed theirs (:func:`sims.internal.distributed.stop_together`)."""
    if status in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        from sims.internal import distributed

        distributed.stop_together()
    if status:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def run_workers(argv: list, processes: int) -> int:
    """Run ``tentacle <argv>`` as a job of ``processes`` workers and wait for it.

    Returns 0 when every worker succeeded, else raises :class:`WorkerError` naming the
    first that failed (after stopping the rest). Ctrl-C / SIGTERM are passed on to the
    workers by PID, which stop as a single command would, and are then re-raised.
    """
    procs = start_workers([sys.executable, "-m", "tentacle", *argv], processes)
    try:
        while True:
            codes = [p.poll() for p in procs]
            failed = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:
                index, code = failed[0]
                # The others may be stuck in a program that waits for the dead one; JAX's
                # heartbeat ends them after HEARTBEAT_TIMEOUT_S, the SIGKILL after the grace.
                stop_processes(procs, grace_s=FAILED_JOB_GRACE_S)
                why = f"was killed by signal {-code}" if code < 0 else f"exited with status {code}"
                raise WorkerError(f"worker {index} of {processes} {why}; the other workers were stopped")
            if all(c == 0 for c in codes):
                return 0
            time.sleep(POLL_S)
    except BaseException as exc:
        if not isinstance(exc, WorkerError):
            # The workers run in their own process group: pass Ctrl-C or SIGTERM on, once
            stop_processes(procs, first_signal=signal.SIGINT if isinstance(exc, KeyboardInterrupt)
                           else signal.SIGTERM)
        raise


def add_job_args(p) -> None:
    """``--processes`` and the job flags, on a command that can run as a job."""
    g = p.add_argument_group("several processes (one jax.distributed job; see sims._distributed)")
    g.add_argument("--processes", metavar="P",
                   help="run as P worker processes on this host, each pinned to its own core (auto: one per core)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="join a job across hosts: process 0's address (or $TENTACLE_COORDINATOR)")
    g.add_argument("--num-processes", type=int, metavar="P", help="the job's processes (or $TENTACLE_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, metavar="I", help="this process's index (or $TENTACLE_PROCESS_ID)")


def join_job(args, argv: list, joined: list) -> int | None:
    """``--processes P``: run the command as P workers and return the job's exit status.
    Otherwise join the job the flags or ``TENTACLE_*`` variables name, if any (``None``:
    go on and run the command here; the group joined is appended to ``joined``). Workers
    other than process 0 print nothing."""
    if not hasattr(args, "coordinator"):  # not a command that runs as a job (bench sim has its own --processes)
        return None
    import sims

    group = sims.process_group(args.coordinator, args.num_processes, args.process_id)
    count = 1 if args.processes is None else parse_processes(args.processes)
    if getattr(args, "name", None) == "ident" and (group is not None or count > 1):
        raise ValueError("experiment ident is one small fit; it runs in one process (drop --processes and the "
                         "job flags)")
    if args.processes is not None and group is not None:
        raise ValueError("--processes starts a job of its own; drop --coordinator, --num-processes, "
                         "--process-id and the TENTACLE_* job variables, or drop --processes")
    if count > 1:
        return run_workers(strip_flag(argv, "--processes"), count)
    if group is not None and group.num_processes > 1:
        sys.stdout = result_stream(quiet=group.process_id > 0)  # process 0 reports for the job
        joined.append(group)
        args.no_progress = getattr(args, "no_progress", False) or group.process_id > 0
        # Joining blocks in C++, where Python's handlers cannot run: a signal meanwhile (the
        # launcher's, or Linux's when the launcher died) ends the process at once.
        handlers = {sig: signal.signal(sig, signal.SIG_DFL) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            sims.initialize_processes(group)
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
    return None
