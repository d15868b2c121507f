"""How soon a segment node's watchdog puts its valves in the safe state, in wall time.

:func:`measure_watchdog_trips` drives a ``tentacle segment`` process with setpoints from here
(the coordinator's frames, on real zenoh over loopback), stops, and times the trip, again and
again; optionally beside busy processes on the node's CPU, the node itself at a lower
priority, so that its ticks fall behind wall time. Two figures per trip: the node's own (wall
time from the last setpoint's arrival to the tick that tripped, from its stats), and this
process's (from the last setpoint sent to the telemetry batch that shows the trip, received
here: an upper bound that includes the telemetry's batching and transport).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

import transport

from .._processes import follow_parent_command, free_port, stop_processes
from ._demo import node_command, read_stats, start_process
from ._errors import DeployError, check_count, check_seconds, check_watchdog_ms

#: The margin [ms] past the watchdog within which a trip counts as on time.
ON_TIME_MS = 20.0
#: The shipped description's tick [ms] (the node runs it).
DT_MS = 1.0
#: A busy process: what a CPU hog runs.
HOG = "while True:\n    pass\n"


def _pin_and_nice(pid: int, cpu: int | None, nice: int) -> None:
    """Every thread of ``pid`` onto ``cpu`` and at niceness ``nice`` (threads started later
    inherit both), and its autogroup too: with ``sched_autogroup`` each session (a child
    started in a session of its own is one) gets an equal share of the CPU whatever its
    threads' niceness, so only the group's own niceness lowers the node's share."""
    if nice:
        try:
            Path(f"/proc/{pid}/autogroup").write_text(f"{int(nice)}\n")
        except OSError:  # no autogroups here: the threads' niceness is what counts
            pass
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [pid]
    for tid in tids:
        try:
            if cpu is not None:
                os.sched_setaffinity(tid, {cpu})
            if nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError:  # a thread that ended meanwhile
            pass


def start_hogs(count: int, cpu: int | None = None) -> list:
    """``count`` busy processes (on ``cpu`` if given), each following this one; stop them
    with :func:`tentacle.internal.stop_processes`."""
    import subprocess

    hogs = []
    for _ in range(count):
        proc = subprocess.Popen(follow_parent_command([sys.executable, "-c", HOG]), stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        hogs.append(proc)
        if cpu is not None:
            os.sched_setaffinity(proc.pid, {cpu})
    return hogs


def measure_watchdog_trips(out, *, n_segments: int = 1, trials: int = 5, watchdog_ms: float = 100.0,
                           hogs: int = 0, nice: int = 0, cpu: int | None = None, driven_s: float = 0.3,
                           startup_timeout_s: float = 120.0, stop: threading.Event | None = None) -> dict:
    """Time ``trials`` watchdog trips of a node hosting ``n_segments``, in wall time [ms].

    The node (``tentacle segment``, log and stats in ``out``) is driven for ``driven_s`` [s]
    at 100 Hz, then not at all until every segment's telemetry shows its trip, ``trials``
    times. With ``hogs`` busy processes the node and they share ``cpu`` (default: the last
    CPU this process may use), the node's threads at niceness ``nice`` (0..19): its ticks
    then fall behind wall time, and the trips show whether the watchdog waits for them.

    Returns ``{"watchdog_ms", "trials", "trips", "trip_delay_{p50,p99,max}_ms"`` (the node's
    own, per trip: last setpoint arrived -> the tick that tripped), ``"trip_seen_{p99,max}_ms"``
    (here: last setpoint sent -> the batch showing the trip received, per trial, the slowest
    segment), ``"late_trips"`` (trips later than the watchdog + :data:`ON_TIME_MS`),
    ``"missed_ticks"`` and ``"behind_max_ms"`` (the most a trip's wall-time delay exceeded
    the ticks run at their 1 ms: how far the ticks had fallen behind)``}``.
    """
    n_segments = check_count(n_segments, "n_segments")
    trials = check_count(trials, "trials", 10_000)
    watchdog_ms = check_watchdog_ms(watchdog_ms)
    driven_s = check_seconds(driven_s, "driven_s", 0.05, 60.0)
    if not 0 <= int(hogs) <= 64 or not 0 <= int(nice) <= 19:
        raise DeployError(f"hogs must be in 0..64 and nice in 0..19, got {hogs!r} and {nice!r}")
    stop = stop if stop is not None else threading.Event()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if hogs and cpu is None:
        cpu = sorted(os.sched_getaffinity(0))[-1]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    name = "watchdogbench"
    stats_path = out / f"watchdog-trips-{n_segments}.json"
    started_wall_ns = time.time_ns()
    seen: list = []  # (receive time [ns], frame)
    lock = threading.Lock()

    def on_telemetry(sample) -> None:
        now = time.monotonic_ns()
        try:
            frame = transport.decode(sample.payload.to_bytes())
        except transport.WireError:
            return
        with lock:
            seen.append((now, frame))

    node = start_process(node_command(range(n_segments), endpoint, resize_to=n_segments, stats_path=stats_path,
                                      extra=["--watchdog-ms", repr(watchdog_ms), "--tentacle", name]),
                         out / f"watchdog-trips-{n_segments}.log")
    hog_procs: list = []
    seen_ms: list = []
    try:
        if cpu is not None or nice:
            _pin_and_nice(node.pid, cpu, int(nice))
        with zenoh.open(transport.session_config(listen=[endpoint])) as session:
            pubs = [session.declare_publisher(transport.segment_key(name, i, "setpoint"),
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              priority=zenoh.Priority.REAL_TIME) for i in range(n_segments)]
            sub = session.declare_subscriber(transport.all_segments(name, "telemetry"), on_telemetry)
            try:
                end = time.monotonic() + startup_timeout_s
                while len({f.segment_id for _, f in list(seen)}) < n_segments:
                    if stop.is_set() or node.poll() is not None or time.monotonic() > end:
                        raise DeployError(f"the node did not come up; see {out / f'watchdog-trips-{n_segments}.log'}")
                    time.sleep(0.02)
                if cpu is not None or nice:
                    _pin_and_nice(node.pid, cpu, int(nice))  # zenoh's threads, started since
                hog_procs = start_hogs(int(hogs), cpu)
                seq = 0
                for _ in range(trials):
                    if stop.is_set():
                        break
                    until = time.monotonic() + driven_s
                    while True:
                        seq += 1
                        for i, pub in enumerate(pubs):
                            pub.put(transport.encode_setpoint(i, seq, time.monotonic_ns(), transport.MODE_UC, 10, 0.0))
                        last_sent = time.monotonic_ns()
                        if time.monotonic() >= until:
                            break
                        time.sleep(0.01)
                    deadline = time.monotonic() + watchdog_ms / 1e3 + 10.0
                    tripped: dict = {}
                    while len(tripped) < n_segments and time.monotonic() < deadline and not stop.is_set():
                        with lock:
                            recent = [(t, f) for t, f in seen if t >= last_sent]
                        for t, f in recent:
                            if f.body.flags & transport.FLAG_WATCHDOG_TRIPPED:
                                tripped.setdefault(f.segment_id, t)
                        time.sleep(0.005)
                    if len(tripped) < n_segments:
                        seen_ms.append(float("inf"))
                    else:
                        seen_ms.append((max(tripped.values()) - last_sent) / 1e6)
                    with lock:
                        seen.clear()
            finally:
                stop_processes(hog_procs)
                sub.undeclare()
                for pub in pubs:
                    pub.undeclare()
        stop_processes([node], first_signal=signal.SIGTERM)
    finally:
        stop_processes(hog_procs + [node])
    stats = read_stats([stats_path], since_ns=started_wall_ns)
    delays = np.asarray(stats[0]["watchdog_trip_delays_ms"] if stats else [], float)
    ticks = np.asarray(stats[0]["watchdog_trip_ticks"] if stats else [], float)
    finite_seen = np.asarray([s for s in seen_ms if np.isfinite(s)], float)
    pct = lambda v, q: float(np.percentile(v, q)) if v.size else float("nan")
    return {"watchdog_ms": watchdog_ms, "n_segments": n_segments, "trials": len(seen_ms), "hogs": int(hogs),
            "nice": int(nice), "trips": int(delays.size),
            "trip_delay_p50_ms": pct(delays, 50), "trip_delay_p99_ms": pct(delays, 99),
            "trip_delay_max_ms": float(delays.max()) if delays.size else float("nan"),
            "trip_seen_p99_ms": pct(finite_seen, 99) if len(finite_seen) == len(seen_ms) else float("inf"),
            "trip_seen_max_ms": max(seen_ms) if seen_ms else float("nan"),
            "late_trips": int(np.count_nonzero(delays > watchdog_ms + ON_TIME_MS)),
            "missed_ticks": int(stats[0]["missed_ticks"]) if stats else -1,
            "behind_max_ms": float(np.max(delays - ticks * DT_MS)) if delays.size else float("nan")}
