"""``tentacle bench link``: one node process hosting N segments against the coordinator over
real zenoh, beside the machine's own timing floor, and the SIGKILL trials that time how soon
a dead segment is seen gone and how soon a dead coordinator's segments are safe.

Every process started here is stopped by its own PID in a ``finally`` block; all traffic is
on 127.0.0.1 with multicast scouting off.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

import segment
import segment.embedded
import transport

from .._description import read_tentacle, resize
from .._plan import plan_path
from .._processes import free_port, stop_processes
from ..deploy import (
    Coordinator,
    DeployError,
    link_statistics,
    measure_watchdog_trips,
    node_command,
    read_stats,
    start_process,
    stop_on_signals,
)
from ..deploy._node import cpu_seconds


def telemetry_hz(n_segments: int) -> float:
    """The bench's telemetry rate per segment: 100 Hz up to 16 segments, then lower so that
    one node process publishes at most 1600 frames/s (25 Hz at 64 segments)."""
    return min(100.0, 1600.0 / n_segments)


#: The bench's node busy-waits this long before each tick (see ``tentacle segment --spin-us``):
#: one whole period, so its loop thread never sleeps. On a virtual machine a vCPU that halts in
#: a sleep can be given back late by several periods, whatever loop runs on it (a C loop that
#: sleeps misses as many ticks as the Python node does); one that never halts keeps its time,
#: but for the machine's own stalls. So the bench's node spins, with far lower lateness and
#: fewer missed ticks than a node that sleeps part of each period (measured: ``docs/benchmarks.md``).
BENCH_SPIN_US = 1000.0
#: SIGKILLs of a node that ``bench link`` times per size (the coordinator's "segment gone").
KILL_TRIALS = 3
#: How long a killed node's departure is waited for before it counts as unseen [s].
KILL_SEEN_WITHIN_S = 2.0
#: The CPU hogs beside the node in the loaded watchdog trials, on its CPU: the node at its own
#: niceness (``hogged``: a fair share) and at 19 (``starved``: a few percent of the CPU).
WATCHDOG_HOGS, WATCHDOG_NICE = 2, 19


def _rejoined(link, joins: int, proc, stop: threading.Event, timeout_s: float) -> bool:
    """Wait until ``link``'s segment has joined again (its ``joins`` past ``joins``) and reports
    telemetry: the new node's, not one of the run's node still on its way out."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not stop.is_set() and proc.poll() is None:
        if link.joins > joins and link.present and link.tick >= 0:
            return True
        time.sleep(0.01)
    return False


def kill_detection_ms(coordinator: Coordinator, endpoint: str, out: Path, n_segments: int, stop: threading.Event,
                      trials: int = KILL_TRIALS) -> list:
    """How long the coordinator takes to mark a SIGKILLed segment gone [ms], ``trials`` times.

    Each trial starts a node process hosting segment 0 alone, waits until the coordinator
    has its telemetry, SIGKILLs it (no goodbye: the closed connection is all there is) and
    reads the coordinator's departure time against the kill's, both on this host's monotonic
    clock. A departure not seen within :data:`KILL_SEEN_WITHIN_S` is ``inf`` (``null`` in the JSON).
    """
    link = coordinator.links[0]
    seen = []
    for k in range(trials):
        if stop.is_set():
            break
        joins = link.joins
        proc = start_process(node_command([0], endpoint, resize_to=n_segments), out / f"kill-{n_segments}-{k}.log")
        try:
            if not _rejoined(link, joins, proc, stop, 120.0):
                if stop.is_set():
                    break
                raise DeployError(f"the node for the kill trial did not come up; see {out / f'kill-{n_segments}-{k}.log'}")
            kill_ns = time.monotonic_ns()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            end = time.monotonic() + KILL_SEEN_WITHIN_S
            while link.present and time.monotonic() < end:
                time.sleep(0.001)
            gone = not link.present and link.left_ns is not None and link.left_ns >= kill_ns
            seen.append((link.left_ns - kill_ns) / 1e6 if gone else float("inf"))
        finally:
            stop_processes([proc])
    return seen


class NodeWatch:
    """A session of its own, connected to a node's listen endpoint: the node's telemetry and
    diagnostics frames, whatever happens to the coordinator (which routes nothing once dead)."""

    def __init__(self, endpoint: str, tentacle_name: str):
        self.session = zenoh.open(transport.session_config(connect=[endpoint]))
        self.telemetry = []  # (local receive time [ns], frame)
        self.diagnostics = []  # frames, as they came
        self._lock = threading.Lock()
        self._subs = [self.session.declare_subscriber(transport.all_segments(tentacle_name, channel), handler)
                      for channel, handler in (("telemetry", self._on_telemetry), ("diagnostics", self._on_diag))]

    def _on_telemetry(self, sample) -> None:
        frame = transport.decode(sample.payload.to_bytes())
        with self._lock:
            self.telemetry.append((time.monotonic_ns(), frame))

    def _on_diag(self, sample) -> None:
        frame = transport.decode(sample.payload.to_bytes())
        with self._lock:
            self.diagnostics.append(frame)

    def since(self, t_ns: int) -> list:
        """Telemetry frames received at or after ``t_ns`` (this host's monotonic clock)."""
        with self._lock:
            return [f for t, f in self.telemetry if t >= t_ns]

    def first_safe(self, t_ns: int) -> dict:
        """Per segment, its first telemetry batch in the safe state received at or after ``t_ns``."""
        first = {}
        for f in self.since(t_ns):
            if f.body.flags & transport.FLAG_SAFE:
                first.setdefault(f.segment_id, f)
        return first

    def node_delay_ms(self, batches) -> float | None:
        """How far the node's ticks ran behind their deadlines, by its own diagnostics [ms], from
        the earliest last setpoint of ``batches`` (telemetry frames, such as :meth:`first_safe`'s)
        to their last tick; ``None`` until a diagnostics frame past that tick has come. The
        largest wake lateness of the seconds that hold those ticks, plus one period per tick it
        missed (a backlog past :class:`segment.embedded.Scheduler`'s resync restarts the schedule, and
        is then counted as missed, not late)."""
        from_tick = min(f.body.applied_tick for f in batches)
        to_tick = max(f.body.first_tick + f.body.samples.size - 1 for f in batches)
        with self._lock:
            diags = sorted((f.body for f in self.diagnostics), key=lambda d: d.ticks)
        after = [d for d in diags if d.ticks > to_tick + 1]
        if not after:
            return None
        before = [d for d in diags if d.ticks <= from_tick]
        window = [d for d in diags if from_tick < d.ticks <= after[0].ticks]
        missed = after[0].missed_ticks - (before[-1].missed_ticks if before else 0)
        return max(d.lateness_max_us for d in window) / 1e3 + missed * 1.0

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def watchdog_entry(frame, watchdog_ticks: int = 100, dt_ns: int = 1_000_000, duty_center: float = 50.0) -> tuple:
    """``(trip_tick, entry_ns)`` of a segment's first telemetry batch in the safe state.

    The watchdog trips no sooner than the first tick more than ``watchdog_ticks`` after the last
    applied setpoint, and no sooner than that many periods of wall time after it
    (:meth:`segment.embedded.EmbeddedLoop._watchdog`): ticks that ran in a burst to catch up
    reach the count first, and the trip then comes at a later tick. The batch holds it: the
    trip tick is the first, at or past the count's, from which the valves stay at
    ``duty_center`` [%]. Its wall time is the batch's stamp (taken at its last tick) less the
    ticks since, at ``dt_ns`` each: on a node whose ticks keep time, the moment the valves were
    centred. ``ValueError`` if the batch does not show the trip (no trip flag, the count's tick
    past it, or the valves not centred at its end).
    """
    tel = frame.body
    earliest = max(0, tel.applied_tick + watchdog_ticks + 1 - tel.first_tick)
    if not (tel.flags & transport.FLAG_WATCHDOG_TRIPPED and earliest < tel.samples.size):
        raise ValueError(f"segment {frame.segment_id}'s batch of ticks {tel.first_tick}+{tel.samples.size} does not "
                         f"hold its watchdog trip at tick {tel.applied_tick + watchdog_ticks + 1} or later")
    driven = np.flatnonzero(tel.samples["duty"][earliest:] != np.float32(duty_center))
    at = earliest + (int(driven[-1]) + 1 if driven.size else 0)
    if at == tel.samples.size:
        raise ValueError(f"segment {frame.segment_id}'s valves are not centred from its watchdog trip on")
    trip_tick = tel.first_tick + at
    last_tick = tel.first_tick + tel.samples.size - 1
    return trip_tick, frame.stamp_ns - (last_tick - trip_tick) * dt_ns


def coordinator_command(endpoint: str, n_segments: int, duration_s: float = 600.0) -> list:
    """The ``tentacle coordinator`` command line of a coordinator process listening on ``endpoint``."""
    return [sys.executable, "-m", "tentacle", "coordinator", "--resize", str(n_segments), "--listen", endpoint,
            "--duration", str(duration_s), "--trajectory", "knob"]


def _all_driven(watch: NodeWatch, n_segments: int, since_ns: int, frames: int) -> bool:
    counts = np.zeros(n_segments, int)
    for f in watch.since(since_ns):
        if not f.body.flags & transport.FLAG_SAFE and 0 <= f.segment_id < n_segments:
            counts[f.segment_id] += 1
    return bool(np.all(counts >= frames))


def coordinator_kill_safe_ms(tentacle_name: str, n_segments: int, out: Path, stop: threading.Event,
                             trials: int = KILL_TRIALS, node_extra=()) -> tuple[list, list]:
    """How long after a SIGKILL of the coordinator every segment is in its safe state [ms],
    ``trials`` times, and how far the node's ticks ran behind meanwhile [ms].

    One node process hosts the ``n_segments``; each trial starts a ``tentacle coordinator``
    process on the endpoint the node connects to, waits until every segment has been driven
    for 20 telemetry batches, SIGKILLs it and reads the node's telemetry here, from a session
    on the node's own listen endpoint (:class:`NodeWatch`). A segment's entry is
    :func:`watchdog_entry`; a trial's figure is the last segment's, against the kill, both on
    this host's monotonic clock. The next trial's coordinator finds the node waiting in its
    safe state, as a restarted one would. A trial whose segments are not all seen safe within
    :data:`KILL_SEEN_WITHIN_S` is ``inf`` (``null`` in the JSON).
    """
    coordinator_ep, node_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    node_log = out / f"watchdog-node-{n_segments}.log"
    node = start_process(node_command(range(n_segments), coordinator_ep, resize_to=n_segments, listen=node_ep,
                                      extra=node_extra), node_log)
    watch = None
    entries, delays = [], []
    try:
        watch = NodeWatch(node_ep, tentacle_name)
        for k in range(trials):
            if stop.is_set():
                break
            started_ns = time.monotonic_ns()
            coordinator_log = out / f"watchdog-{n_segments}-{k}.log"
            proc = start_process(coordinator_command(coordinator_ep, n_segments), coordinator_log)
            try:
                end = time.monotonic() + 120.0
                while not _all_driven(watch, n_segments, started_ns, 20):
                    if stop.is_set():
                        return entries, delays
                    if time.monotonic() > end or proc.poll() is not None or node.poll() is not None:
                        raise DeployError(f"the watchdog trial's segments were not driven; see {coordinator_log} "
                                          f"and {node_log}")
                    time.sleep(0.01)
                kill_ns = time.monotonic_ns()
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                end = time.monotonic() + KILL_SEEN_WITHIN_S
                while len(first_safe := watch.first_safe(kill_ns)) < n_segments and time.monotonic() < end:
                    time.sleep(0.005)
                if len(first_safe) < n_segments:
                    entries.append(float("inf"))
                    continue
                entered = [watchdog_entry(f) for f in first_safe.values()]
                entries.append((max(ns for _, ns in entered) - kill_ns) / 1e6)
                end = time.monotonic() + 5.0
                while (delay := watch.node_delay_ms(first_safe.values())) is None and time.monotonic() < end:
                    time.sleep(0.01)
                delays.append(float("inf") if delay is None else delay)
            finally:
                stop_processes([proc])
    finally:
        if watch is not None:
            watch.close()
        stop_processes([node])
    return entries, delays


def _trip_keys(trips: dict | None) -> dict:
    """``bench link``'s flat watchdog keys from :func:`watchdog_figures` (``None``: not run)."""
    if trips is None:
        return {"watchdog_trips": None}
    keys = {"watchdog_trips": trips}
    for which, prefix in (("quiet", "watchdog_"), ("hogged", "watchdog_hogged_"), ("starved", "watchdog_starved_")):
        for q in ("p99", "max"):
            keys[f"{prefix}trip_delay_{q}_ms"] = trips[which].get(f"trip_delay_{q}_ms")
    return keys


def timing_floor(duration_s: float, spin_us: float, cpu: int | None, log_path) -> dict:
    """The machine's floor for the node's loop timing (:mod:`tentacle.bench._floor`): the node's
    scheduler with empty ticks, in a child process on the node's CPU, for ``duration_s``."""
    cmd = [sys.executable, "-m", "tentacle.bench._floor", str(duration_s), str(spin_us)]
    cmd += [] if cpu is None else [str(cpu)]
    with open(log_path, "wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=duration_s + 120.0)
    except subprocess.TimeoutExpired:
        raise DeployError(f"the timing-floor probe ran {duration_s + 120.0:g} s past its end; see {log_path}") from None
    finally:
        stop_processes([proc])
    if proc.returncode != 0:
        raise DeployError(f"the timing-floor probe failed (exit {proc.returncode}); see {log_path}")
    return json.loads(out)


def watchdog_figures(out: Path, n_segments: int, trials: int, stop: threading.Event) -> dict:
    """The watchdog's trip delay in wall time (:func:`tentacle.deploy.measure_watchdog_trips`),
    ``trials`` trips of a node of ``n_segments``, on a quiet CPU (``quiet``), beside
    :data:`WATCHDOG_HOGS` CPU hogs (``hogged``: its fair share of the CPU, where the bound holds)
    and beside them at niceness :data:`WATCHDOG_NICE` (``starved``: the trip comes at the first
    tick that runs); a variant whose node did not come up is ``{"error": why}``."""
    figures = {}
    for which, hogs, nice in (("quiet", 0, 0), ("hogged", WATCHDOG_HOGS, 0), ("starved", WATCHDOG_HOGS, WATCHDOG_NICE)):
        try:
            figures[which] = measure_watchdog_trips(out / f"watchdog-{which}", n_segments=n_segments, trials=trials,
                                                    hogs=hogs, nice=nice, stop=stop)
        except DeployError as exc:  # a node at niceness 19 on a loaded machine may not start in time: said
            figures[which] = {"error": str(exc)}
    return figures


def bench_link(sizes=(8, 64), duration_s: float = 60.0, out="tentacle-out/bench-link", stop=None,
               spin_us: float = BENCH_SPIN_US, pin: bool = True, kill_trials: int = KILL_TRIALS,
               watchdog_trials: int | None = None) -> dict:
    """``tentacle bench link``: one node process hosting N segments, the coordinator here.

    Setpoint latency is the node's (coordinator send -> applied at a tick boundary, both on
    this host's monotonic clock); telemetry age is the coordinator's (received - last tick).
    Before each run, :func:`timing_floor` measures what the machine alone allows the loop for
    as long (``floor_*`` keys). After each run, ``kill_trials`` SIGKILLs of a one-segment node
    time how soon the coordinator marks a dead segment gone (:func:`kill_detection_ms`;
    ``kill_seen_ms``), and as many SIGKILLs of a coordinator process time how soon every
    segment of a node is in its safe state (:func:`coordinator_kill_safe_ms`;
    ``coordinator_kill_safe_ms``, the watchdog's 100 ms included, beside how far the node's
    ticks ran behind, ``coordinator_kill_node_delay_ms``). Then ``watchdog_trials`` (default:
    ``kill_trials``) watchdog trips of a node of N segments driven from here time the safe
    state in wall time, quiet and beside CPU hogs (:func:`watchdog_figures`): the last setpoint's
    arrival -> the tick that tripped, by the node (``watchdog_trip_delay_{p99,max}_ms`` quiet,
    ``watchdog_hogged_trip_delay_{p99,max}_ms`` hogged and ``watchdog_starved_...`` starved,
    against the 100 ms + 20 ms bound), and
    every figure of both under ``watchdog_trips``.
    """
    kill_trials = 0 if kill_trials == 0 else segment.internal.check_positive_int("--kill-trials", kill_trials)
    watchdog_trials = kill_trials if watchdog_trials is None else watchdog_trials
    watchdog_trials = 0 if watchdog_trials == 0 else \
        segment.internal.check_positive_int("--watchdog-trials", watchdog_trials)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stop = stop if stop is not None else threading.Event()
    results = []
    cpus = sorted(os.sched_getaffinity(0))
    # With two or more CPUs the node's loop gets the last one and this process (the
    # coordinator) the others: a loop that wakes on the core it slept on wakes on time.
    node_cpu = cpus[-1] if pin and len(cpus) > 1 else None
    pin_node = [] if node_cpu is None else ["--cpu", str(node_cpu)]
    previous_affinity = set(cpus)
    if pin_node:
        os.sched_setaffinity(0, set(cpus[:-1]))
    try:
        for n in sizes:
            n = segment.internal.check_positive_int("--sizes", n)
            tentacle = resize(read_tentacle(None), n, 0)
            plan, _, _ = plan_path(tentacle, "knob", duration_s + 2.0, 0)
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            stats_path = out / f"node-{n}.json"
            stats_path.unlink(missing_ok=True)
            floor = timing_floor(duration_s, spin_us, node_cpu, out / f"floor-{n}.log")
            coordinator = Coordinator(tentacle, plan)
            node_extra = ["--spin-us", str(spin_us), "--telemetry-hz", str(telemetry_hz(n))] + pin_node
            with stop_on_signals(stop), zenoh.open(transport.session_config(listen=[endpoint])) as session:
                coordinator.start(session)
                proc = start_process(node_command(range(n), endpoint, resize_to=n, stats_path=stats_path,
                                                  extra=node_extra), out / f"node-{n}.log")
                try:
                    if not coordinator.wait_for_segments(n, 120.0, stop, give_up=lambda p=proc: p.poll() is not None):
                        if stop.is_set():
                            break
                        raise DeployError(f"the {n}-segment node did not come up; see {out / f'node-{n}.log'}")
                    time.sleep(0.5)  # let the node's first telemetry settle before timing
                    cpu0 = cpu_seconds()
                    coordinator.run(stop, duration_s)
                    coordinator_cpu = cpu_seconds() - cpu0
                    time.sleep(0.2)  # the last setpoints arrive before the node is stopped
                    stop_processes([proc])  # a clean stop: the node writes its stats
                    kills = kill_detection_ms(coordinator, endpoint, out, n, stop, kill_trials)
                finally:
                    stop_processes([proc])
                    coordinator.close()
            safe_ms, safe_delay_ms = [], []
            if kill_trials and not stop.is_set():
                with stop_on_signals(stop):
                    safe_ms, safe_delay_ms = coordinator_kill_safe_ms(tentacle.name, n, out, stop, kill_trials,
                                                                      node_extra)
            trips = None
            if watchdog_trials and not stop.is_set():
                os.sched_setaffinity(0, previous_affinity)  # the trials pick their CPUs themselves
                try:
                    with stop_on_signals(stop):
                        trips = watchdog_figures(out / f"watchdog-trips-{n}", n, watchdog_trials, stop)
                finally:
                    if pin_node:
                        os.sched_setaffinity(0, set(cpus[:-1]))
            node = read_stats([stats_path])
            link = link_statistics(coordinator, node)
            cpu = node[0]["cpu_s"] if node else float("nan")
            results.append({"n_segments": n, "duration_s": duration_s, "telemetry_hz": telemetry_hz(n),
                            "setpoint_latency_p50_ms": link["setpoint_latency_p50_ms"],
                            "setpoint_latency_p99_ms": link["setpoint_latency_p99_ms"],
                            "telemetry_age_p50_ms": link["telemetry_age_p50_ms"],
                            "telemetry_age_p99_ms": link["telemetry_age_p99_ms"],
                            "skipped_updates": link["skipped_updates"],
                            "update_p50_ms": link["update_p50_ms"], "update_p99_ms": link["update_p99_ms"],
                            "sent_setpoints": link["sent_setpoints"], "lost_setpoints": link["lost_setpoints"],
                            "lost_telemetry": link["lost_telemetry"], "lateness_p99_ms": link["lateness_p99_ms"],
                            "lateness_max_ms": node[0]["lateness_max_ms"] if node else -1.0,
                            "missed_ticks": link["missed_ticks"],
                            "floor_missed_ticks": floor["missed_ticks"],
                            "floor_lateness_p99_ms": floor["lateness_p99_ms"],
                            "floor_lateness_max_ms": floor["lateness_max_ms"],
                            "kill_seen_ms": kills, "kill_seen_max_ms": max(kills) if kills else None,
                            "coordinator_kill_safe_ms": safe_ms,
                            "coordinator_kill_safe_max_ms": max(safe_ms) if safe_ms else None,
                            "coordinator_kill_node_delay_ms": safe_delay_ms,
                            "node_cpu_pct": 100.0 * cpu / duration_s,
                            "coordinator_cpu_pct": 100.0 * coordinator_cpu / duration_s,
                            **_trip_keys(trips)})
            if stop.is_set():
                break
    finally:
        os.sched_setaffinity(0, previous_affinity)
    return {"results": results, "machine": {"cpus": os.cpu_count(), "node_pinned": bool(pin_node),
                                            "spin_us": spin_us}}
