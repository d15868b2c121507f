"""The deploy path end to end: node processes, the coordinator and ``tentacle demo`` (``bench link``
is :mod:`tentacle.bench._link`).

Every process started here is a child of this one, stopped by its own PID (SIGTERM, then
SIGKILL after a grace period) in a ``finally`` block, so none is left behind on success, on
error or on Ctrl-C; and each follows this process (:func:`start_process`), so none is left
behind when this one is SIGKILLed either. All traffic is on 127.0.0.1 with multicast
scouting off.

Nothing is touched before every argument is checked and the path is planned; a run that
never drives (its nodes do not come up) leaves the previous run's recording and trace as
they were (both are replaced only once the new run has data).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zenoh

import segment
import transport
from segment.internal import atomic_path, check_seed

from .._description import read_tentacle, resize
from .._description_checks import check_feedforward
from .._plan import plan_path
from .._processes import follow_parent_command, free_port, stop_processes
from ._coordinator import Coordinator
from ._errors import (
    DeployError,
    check_count,
    check_output_dir,
    check_run_length,
    check_seconds,
    check_watchdog_ms,
    interruptible,
)
from ._qemu import build_qemu_firmware, start_qemu_segments, wait_for_boards
from ._record import RECORDER_READY
from ._sil import build_sil_firmware, start_sil_segments
from ._trace_writer import log

#: The trajectories a demo drives (tip paths through IK, or the knob in angle space).
TRAJECTORIES = ("figure-eight", "circle", "knob")
#: What runs the firmware segments of ``tentacle demo --sil``: ``host`` processes (``seg_sil``)
#: or ``qemu`` (the Cortex-M4F image on an emulated STM32F405 board, one QEMU per segment).
SIL_TARGETS = ("host", "qemu")
#: Each target's (build, start) functions: ``start(tentacle, out_dir, watchdog_ms, exe)``.
_SIL_STARTS = {"host": (build_sil_firmware, start_sil_segments), "qemu": (build_qemu_firmware, start_qemu_segments)}


def sil_target(sil) -> str | None:
    """``run_demo``'s ``sil`` as one of :data:`SIL_TARGETS`, or None (Python nodes): False or
    None, True (``host``, as before the board port), ``"host"`` or ``"qemu"``."""
    if sil is None or sil is False:
        return None
    if sil is True:
        return "host"
    if sil not in SIL_TARGETS:
        raise segment.ParameterError("sil", f"sil must be one of {', '.join(SIL_TARGETS)}, got {sil!r}")
    return sil


def node_command(ids, endpoint: str, *, config=None, resize_to: int | None = None, seed: int = 0,
                 stats_path=None, listen: str = "tcp/127.0.0.1:0", extra=()) -> list:
    """The ``tentacle segment`` command line of a node process."""
    # Each node also listens on a free loopback port: zenoh peers route nothing for each
    # other, so another peer (the rerun recorder) reaches the nodes' telemetry only by
    # connecting to them, at the locators the coordinator's gossip tells it.
    cmd = [sys.executable, "-m", "tentacle", "segment", "--ids", ",".join(str(i) for i in ids),
           "--connect", endpoint, "--listen", listen, "--seed", str(seed)]
    if config is not None:
        cmd += ["--config", str(config)]
    if resize_to is not None:
        cmd += ["--resize", str(resize_to)]
    if stats_path is not None:
        cmd += ["--stats", str(stats_path)]
    return cmd + list(extra)


def record_command(endpoint: str, rrd_path, name: str, expect_segments: int) -> list:
    """The ``tentacle record`` command line: telemetry into a rerun recording, in its own
    process; it logs :data:`RECORDER_READY` once frames of ``expect_segments`` have come."""
    return [sys.executable, "-m", "tentacle", "record", "--connect", endpoint, "--rrd", str(rrd_path),
            "--tentacle", name, "--expect", str(expect_segments)]


def start_process(cmd, log_path, *, follow: bool = True, append: bool = False) -> subprocess.Popen:
    """Start ``cmd`` with its output in ``log_path`` (appended to with ``append``), in its own
    session (so that a Ctrl-C in the terminal reaches it only through us, in order).

    With ``follow`` (the default) it follows this process: SIGTERM from Linux when the
    calling thread ends, this process's SIGKILL included (:func:`follow_parent_command`), so
    call it from the main thread. ``follow=False`` for a process meant to outlive us."""
    with open(log_path, "ab" if append else "wb") as out:
        return subprocess.Popen(follow_parent_command(cmd) if follow else cmd, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def recorder_log_path(rrd_path) -> Path:
    """Where a recorder started for ``rrd_path`` logs: ``<rrd_path>.log`` (``run.rrd.log``),
    appended to, so that no file the user named, nor an earlier run's log, is replaced."""
    rrd_path = Path(rrd_path)
    return rrd_path.with_name(rrd_path.name + ".log")


def start_recorder(endpoint: str, rrd_path, name: str, expect_segments: int, log_path=None):
    """A ``tentacle record`` process for ``rrd_path`` (:func:`record_command`); returns
    ``(process, log path, offset)``, the log's size before it started (for :func:`wait_for_line`)."""
    log_path = Path(recorder_log_path(rrd_path) if log_path is None else log_path)
    offset = log_path.stat().st_size if log_path.exists() else 0
    return start_process(record_command(endpoint, rrd_path, name, expect_segments), log_path, append=True), \
        log_path, offset


def discard_recording(procs, rrd_path) -> None:
    """End a recorder whose run was refused before it drove, keeping what ``rrd_path`` held:
    SIGKILL, so that it does not rename its partial recording over the file on the way out,
    then remove that partial file (:class:`tentacle.viz.TelemetryRecorder` writes
    ``<rrd_path>.part``)."""
    stop_processes(procs, grace_s=0.0, first_signal=signal.SIGKILL)
    Path(rrd_path).with_name(Path(rrd_path).name + ".part").unlink(missing_ok=True)


@contextmanager
def stop_on_signals(stop: threading.Event):
    """SIGINT and SIGTERM set ``stop`` (and are restored after): loops end at their next tick,
    sessions are closed, children stopped. A second signal stops at once."""
    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.signum = signum  # the command exits with 128 + signum, as the shell expects
        stop.set()

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _percentiles(values, qs=(50, 99)) -> dict:
    values = np.asarray(values, float)
    return {q: (float(np.percentile(values, q)) if values.size else float("nan")) for q in qs}


def payload_estimate(coordinator) -> float | None:
    """The tip payload beyond the described one that the coordinator estimated [kg]
    (:class:`tentacle.PayloadObserver`), or None where it ran no estimate."""
    return None if coordinator.payload is None else float(coordinator.payload.estimate_kg)


def link_statistics(coordinator: Coordinator, node_stats: list) -> dict:
    """Link figures from the coordinator's view and the nodes' own stats files."""
    sent = sum(link.sent for link in coordinator.links)
    accepted = sum(sum(s["accepted_setpoints"]) for s in node_stats)
    latency_p50 = [s["setpoint_latency_p50_ms"] for s in node_stats if s["setpoint_latency_p50_ms"] >= 0]
    latency_p99 = [s["setpoint_latency_p99_ms"] for s in node_stats if s["setpoint_latency_p99_ms"] >= 0]
    age = coordinator.telemetry_age_ns
    rejected = transport.merge_counts(coordinator.decoder.counts, *(s["rejected"] for s in node_stats))
    return {
        "setpoint_latency_p50_ms": float(np.median(latency_p50)) if latency_p50 else -1.0,
        "setpoint_latency_p99_ms": float(np.max(latency_p99)) if latency_p99 else -1.0,
        "telemetry_age_p50_ms": age.percentile_us(50) / 1e3,
        "telemetry_age_p99_ms": age.percentile_us(99) / 1e3,
        "coordinator_updates": coordinator.updates,
        "skipped_updates": coordinator.skipped_updates,
        "update_p50_ms": coordinator.update_ns.percentile_us(50) / 1e3 if coordinator.update_ns.count else -1.0,
        "update_p99_ms": coordinator.update_ns.percentile_us(99) / 1e3 if coordinator.update_ns.count else -1.0,
        "sent_setpoints": sent,
        "lost_setpoints": max(0, sent - accepted) if node_stats else -1,
        "telemetry_frames": sum(link.telemetry_frames for link in coordinator.links),
        "lost_telemetry": int(sum(link.telemetry_lost for link in coordinator.links)),
        "lateness_p99_ms": max((s["lateness_p99_ms"] for s in node_stats), default=-1.0),
        "missed_ticks": sum(s["missed_ticks"] for s in node_stats),
        "watchdog_trips": sum(link.watchdog_trips for link in coordinator.links),
        "rejected_frames": {k: v for k, v in rejected.items() if v},
        "node_cpu_s": sum(s["cpu_s"] for s in node_stats),
    }


def wait_for_line(path, text: str, timeout_s: float, stop, proc, offset: int = 0) -> bool:
    """Whether ``text`` appears in the log ``path`` past byte ``offset`` within ``timeout_s``
    (``False`` once ``stop`` is set or ``proc`` exits)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not stop.is_set() and proc.poll() is None:
        try:
            with open(path, "rb") as f:
                f.seek(offset)
                if text.encode() in f.read():
                    return True
        except OSError:
            pass
        time.sleep(0.05)
    return False


def read_stats(paths, since_ns: int | None = None) -> list:
    """The node statistics JSON files ``paths`` (``tentacle segment --stats``) as dicts; a file
    a killed node never wrote, or (with ``since_ns``, wall clock [ns]) one older than that (an
    earlier run's), is skipped and said on stderr."""
    stats = []
    for path in paths:
        try:
            if since_ns is not None and os.stat(path).st_mtime_ns < since_ns:
                raise ValueError("stale")
            stats.append(json.loads(Path(path).read_text()))
        except (OSError, ValueError):
            log(f"{path}: a node left no stats (it was killed or failed; see its log)")
    return stats


def run_demo(*, segments: int | None = None, duration_s: float = 20.0, out="tentacle-out/demo", config=None,
             trajectory: str = "figure-eight", seed: int = 0, segments_per_node: int | None = None,
             rrd: bool = True, startup_timeout_s: float = 120.0, stop: threading.Event | None = None,
             sil: bool | str = False, watchdog_ms: float = 100.0, feedforward: str | None = None) -> dict:
    """``tentacle demo``: segment node processes, the coordinator here, on loopback.

    ``config``'s tentacle (the shipped one by default) with its segments, or resized to
    ``segments``; each segment runs the description's law, and the coordinator plans with its
    feedforward, or ``feedforward`` (:data:`tentacle.FEEDFORWARDS`; ``two-channel`` sends u_ff).

    By default one node process per CPU core, each hosting its share of the segments: more
    1 kHz Python processes than cores compete for them, start far more slowly and run far
    later (measured: ``docs/benchmarks.md``). ``segments_per_node=1`` gives one process per
    segment, as one microcontroller per segment would be. ``watchdog_ms`` is the segments'
    setpoint timeout [ms]. ``sil``: firmware segments behind a ``tentacle bridge`` instead of
    nodes (:func:`sil_target`: ``"host"`` or True, the C core as host processes on ptys;
    ``"qemu"``, its ARM image on one emulated board per segment, each answering a config read
    before the coordinator drives).

    Writes into ``out``: ``trace.csv``, ``demo.rrd`` (with ``rrd``), ``summary.json``, and
    each child's log (``node-<first id>.log`` and ``.json`` stats, ``record.log``, with
    ``sil`` ``firmware-<id>.log`` and ``bridge.log``). The report's ``sil`` says whether the
    segments were firmware, ``firmware`` which (``host``, ``qemu`` or None). Every argument is
    checked, the description read and the path planned (a signal acted on at once meanwhile)
    before any of them is touched or any process started; the previous run's ``trace.csv`` and
    ``demo.rrd`` are replaced only once this run has telemetry.
    """
    if feedforward is not None:
        check_feedforward(feedforward)
    described = read_tentacle(config)  # the description's segments, unless ``segments`` resizes it
    if feedforward is not None:
        described = described._replace(feedforward=feedforward)
    segments = len(described.lengths_m) if segments is None else check_count(segments, "segments")
    target = sil_target(sil)
    sil = target is not None
    n_cores = max(1, len(os.sched_getaffinity(0)))
    per_node = check_count(-(-segments // n_cores) if segments_per_node is None else segments_per_node,
                           "segments_per_node")
    duration_s = check_run_length(duration_s, segments)
    watchdog_ms = check_watchdog_ms(watchdog_ms)
    seed = check_seed(seed)
    startup_timeout_s = check_seconds(startup_timeout_s, "startup_timeout_s", 1.0)
    if trajectory not in TRAJECTORIES:
        raise segment.ParameterError("trajectory", f"trajectory must be one of {', '.join(TRAJECTORIES)}, "
                                                   f"got {trajectory!r}")
    out = check_output_dir(out)
    stop = stop if stop is not None else threading.Event()
    tentacle = resize(described, segments, seed) if segments != len(described.lengths_m) else described
    planned = interruptible(plan_path, tentacle, trajectory, duration_s + 2.0, seed, knob_if_unreachable=True,
                            stop=stop)
    if planned is None:
        return {"segments": [], "link": {}, "interrupted": True, "sil": sil, "firmware": target, "signal": None,
                "duration_s": duration_s, "trace": None, "rrd": None}
    plan, used, _ = planned
    if used != trajectory:
        log(f"{segments} segments cannot reach the {trajectory} path at any scale; driving the knob instead")
    firmware_exe = _SIL_STARTS[target][0]() if sil else None
    # Checked and planned: from here on the run touches its outputs.
    out.mkdir(parents=True, exist_ok=True)
    trace_path, rrd_path = out / "trace.csv", out / "demo.rrd"
    started_wall_ns = time.time_ns()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    groups = [list(range(i, min(i + per_node, segments))) for i in range(0, segments, per_node)]
    stats_paths = [out / f"node-{g[0]}.json" for g in groups]
    procs, recorder = [], []  # the nodes (or firmware and bridge); the rerun recorder
    t_start = time.monotonic()
    coordinator = None
    drove = False
    with stop_on_signals(stop), zenoh.open(transport.session_config(listen=[endpoint])) as session:
        try:
            if sil:
                firmware, ports = _SIL_STARTS[target][1](tentacle, out, watchdog_ms, exe=firmware_exe)
                procs += firmware
                lines = [arg for i, port in enumerate(ports) for arg in ("--line", f"{port}={i}")]
                procs.append(start_process([sys.executable, "-m", "tentacle", "bridge", *lines, "--connect", endpoint,
                                            "--tentacle", tentacle.name], out / "bridge.log"))
                what = "emulated boards (QEMU)" if target == "qemu" else "firmware processes"
                log(f"started {segments} {what} and their bridge (PIDs {[p.pid for p in procs]}) on {endpoint}")
                groups, stats_paths = [], []
            else:
                for g, stats_path in zip(groups, stats_paths):
                    procs.append(start_process(node_command(g, endpoint, config=config, resize_to=segments, seed=seed,
                                                            stats_path=stats_path,
                                                            extra=["--watchdog-ms", str(watchdog_ms)]),
                                               out / f"node-{g[0]}.log"))
                log(f"started {len(procs)} segment node processes (PIDs {[p.pid for p in procs]}) on {endpoint}")
            recorder_log = out / "record.log"
            if rrd:
                recorder.append(start_process(record_command(endpoint, rrd_path, tentacle.name, segments),
                                              recorder_log))
            coordinator = Coordinator(tentacle, plan, trace_path=trace_path, replace_trace=True)
            coordinator.start(session)
            if not coordinator.wait_for_segments(segments, startup_timeout_s, stop,
                                                 give_up=lambda: any(p.poll() is not None for p in procs)) \
                    and not stop.is_set():
                dead = [p.pid for p in procs if p.poll() is not None]
                raise DeployError(f"only some of {segments} segments came up within {startup_timeout_s:g} s ("
                                  f"{coordinator.discovery()})"
                                  + (f"; node processes {dead} exited (see their logs in {out})" if dead else ""))
            if target == "qemu" and not wait_for_boards(session, tentacle.name, range(segments), startup_timeout_s, stop) \
                    and not stop.is_set():
                raise DeployError(f"not every board answered a config read within {startup_timeout_s:g} s "
                                  f"(see firmware-*.log and bridge.log in {out})")
            if not stop.is_set():
                coordinator.write_laws()  # each segment's law of the description, acknowledged
            # Until then the recorder's subscription may not have reached every node: it would
            # miss the run's first ticks.
            if rrd and not wait_for_line(recorder_log, RECORDER_READY, startup_timeout_s, stop, recorder[0]):
                if not stop.is_set():
                    raise DeployError(f"the rerun recorder did not receive every segment's telemetry; see {recorder_log}")
            if not stop.is_set():
                log(f"all {segments} segments up after {time.monotonic() - t_start:.1f} s; driving for {duration_s:g} s")
                drove = True
                coordinator.run(stop, duration_s)
            if not stop.is_set():
                time.sleep(0.2)  # the last setpoints reach the nodes before they are stopped
        finally:
            try:
                if not drove and rrd:
                    discard_recording(recorder, rrd_path)
                # The recorder last, so that it records what the nodes sent until they stopped.
                codes = stop_processes(procs) + stop_processes(recorder)
            finally:
                if coordinator is not None:
                    coordinator.close()  # the trace's last rows are flushed even on a second Ctrl-C
    node_stats = read_stats(stats_paths, since_ns=started_wall_ns)
    link = link_statistics(coordinator, node_stats)
    link["node_exit_codes"] = codes[:len(groups)] if not sil else codes[:segments]
    report = {"segments": coordinator.summary(), "link": link, "payload_estimate_kg": payload_estimate(coordinator),
              "interrupted": stop.is_set(), "sil": sil,
              "firmware": target, "signal": getattr(stop, "signum", None), "duration_s": duration_s,
              "trace": str(trace_path) if trace_path.exists() else None,
              "rrd": str(rrd_path) if rrd and rrd_path.exists() else None}
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    return report
