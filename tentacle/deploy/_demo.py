"""The deploy path end to end: node processes, the coordinator and ``tentacle demo`` (``bench link``
is :mod:`tentacle.bench._link`).

Every process started here is a child of this one, stopped by its own PID (SIGTERM, then
SIGKILL after a grace period) in a ``finally`` block, so none is left behind on success, on
error or on Ctrl-C. All traffic is on 127.0.0.1 with multicast scouting off.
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

from .._description import read_tentacle, resize
from .._plan import plan_path
from .._processes import free_port, stop_processes
from ._coordinator import Coordinator
from ._record import RECORDER_READY
from ._sil import start_sil_segments
from ._trace_writer import log


class DeployError(ValueError):
    """A deployment that could not start or run (a node that did not come up, ...)."""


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


def start_process(cmd, log_path) -> subprocess.Popen:
    """Start ``cmd`` with its output in ``log_path``, in its own session (so that a Ctrl-C
    in the terminal reaches it only through us, in order)."""
    with open(log_path, "wb") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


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


def wait_for_line(path, text: str, timeout_s: float, stop, proc) -> bool:
    """Whether ``text`` appears in the log ``path`` within ``timeout_s`` (``False`` once
    ``stop`` is set or ``proc`` exits)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not stop.is_set() and proc.poll() is None:
        try:
            if text in Path(path).read_text():
                return True
        except OSError:
            pass
        time.sleep(0.05)
    return False


def read_stats(paths) -> list:
    """The node statistics JSON files ``paths`` (``tentacle segment --stats``) as dicts; a file a killed
    node never wrote is skipped (and said on stderr)."""
    stats = []
    for path in paths:
        try:
            stats.append(json.loads(Path(path).read_text()))
        except (OSError, ValueError):
            log(f"{path}: a node left no stats (it was killed or failed; see its log)")
    return stats


def run_demo(*, segments: int = 8, duration_s: float = 20.0, out="tentacle-out/demo", config=None,
             trajectory: str = "figure-eight", seed: int = 0, segments_per_node: int | None = None,
             rrd: bool = True, startup_timeout_s: float = 120.0, stop: threading.Event | None = None,
             sil: bool = False, watchdog_ms: float = 100.0) -> dict:
    """``tentacle demo``: segment node processes, the coordinator here, on loopback.

    By default one node process per CPU core, each hosting its share of the segments: more
    1 kHz Python processes than cores compete for them, start far more slowly and run far
    later (measured: ``docs/benchmarks.md``). ``segments_per_node=1`` gives one process per
    segment, as one microcontroller per segment would be.
    """
    segments = segment.internal.check_positive_int("segments", segments)
    if segments_per_node is None:
        segments_per_node = -(-segments // max(1, len(os.sched_getaffinity(0))))
    per_node = segment.internal.check_positive_int("segments_per_node", segments_per_node)
    duration_s = float(segment.internal.check_positive("duration_s", duration_s))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tentacle = resize(read_tentacle(config), segments, seed)
    trace_path = out / "trace.csv"
    trace_path.unlink(missing_ok=True)
    stop = stop if stop is not None else threading.Event()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    groups = [list(range(i, min(i + per_node, segments))) for i in range(0, segments, per_node)]
    stats_paths = [out / f"node-{g[0]}.json" for g in groups]
    for p in stats_paths:
        p.unlink(missing_ok=True)
    procs, recorder = [], []  # the nodes (or firmware and bridge); the rerun recorder
    t_start = time.monotonic()
    coordinator = None
    with stop_on_signals(stop), zenoh.open(transport.session_config(listen=[endpoint])) as session:
        try:
            # The nodes start (import, first tick) while the coordinator plans the path.
            if sil:
                firmware, ports = start_sil_segments(tentacle, out, watchdog_ms)
                procs += firmware
                lines = [arg for i, port in enumerate(ports) for arg in ("--line", f"{port}={i}")]
                procs.append(start_process([sys.executable, "-m", "tentacle", "bridge", *lines, "--connect", endpoint,
                                            "--tentacle", tentacle.name], out / "bridge.log"))
                log(f"started {segments} firmware processes and their bridge (PIDs {[p.pid for p in procs]}) "
                    f"on {endpoint}")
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
                recorder.append(start_process(record_command(endpoint, out / "demo.rrd", tentacle.name, segments),
                                              recorder_log))
            plan, used, _ = plan_path(tentacle, trajectory, duration_s + 2.0, seed, knob_if_unreachable=True)
            if used != trajectory:
                log(f"{segments} segments cannot reach the {trajectory} path at any scale; driving the knob instead")
            coordinator = Coordinator(tentacle, plan, trace_path=trace_path)
            coordinator.start(session)
            if not coordinator.wait_for_segments(segments, startup_timeout_s, stop,
                                                 give_up=lambda: any(p.poll() is not None for p in procs)) \
                    and not stop.is_set():
                dead = [p.pid for p in procs if p.poll() is not None]
                raise DeployError(f"only some of {segments} segments came up within {startup_timeout_s:g} s"
                                   + (f"; node processes {dead} exited (see their logs in {out})" if dead else ""))
            # Until then the recorder's subscription may not have reached every node: it would
            # miss the run's first ticks.
            if rrd and not wait_for_line(recorder_log, RECORDER_READY, startup_timeout_s, stop, recorder[0]):
                if not stop.is_set():
                    raise DeployError(f"the rerun recorder did not receive every segment's telemetry; see {recorder_log}")
            log(f"all {segments} segments up after {time.monotonic() - t_start:.1f} s; driving for {duration_s:g} s")
            coordinator.run(stop, duration_s)
            if not stop.is_set():
                time.sleep(0.2)  # the last setpoints reach the nodes before they are stopped
        finally:
            try:
                # The recorder last, so that it records what the nodes sent until they stopped.
                codes = stop_processes(procs) + stop_processes(recorder)
            finally:
                if coordinator is not None:
                    coordinator.close()  # the trace's last rows are flushed even on a second Ctrl-C
    node_stats = read_stats(stats_paths)
    link = link_statistics(coordinator, node_stats)
    link["node_exit_codes"] = codes[:len(groups)] if not sil else codes[:segments]
    report = {"segments": coordinator.summary(), "link": link, "interrupted": stop.is_set(), "sil": sil,
              "signal": getattr(stop, "signum", None),
              "duration_s": duration_s, "trace": str(trace_path), "rrd": str(out / "demo.rrd") if rrd else None}
    (out / "summary.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
