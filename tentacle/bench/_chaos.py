"""``tentacle bench chaos``: the deploy path under a seeded schedule of faults, and what it cost.

A demo of 8 segments on 4 ``tentacle segment`` processes (2 each) and a ``tentacle coordinator``
process that appends every telemetry batch to one trace. Each node reaches the coordinator
through a relay of its own (:class:`tentacle.bench._proxy.LinkProxy`), and this process watches
from beside them (:mod:`tentacle.bench._chaos_watch`): every node also connects to a session
here that sees its telemetry whatever the coordinator does, and a session connected to each
coordinator sees every setpoint it sends. Nodes listen on nothing and the watches gossip
nothing, so a node whose relay is down has no way round it.

The faults, in a shuffled order per round (the first round injects each kind once, however
long it takes; later rounds run while ``duration_s`` lasts), ``quiet`` seconds apart:

* ``node_kill``: SIGKILL a random node, start it again;
* ``node_stop``: SIGSTOP a random node for 3 watchdogs, then SIGCONT;
* ``coordinator_restart``: SIGKILL the coordinator, start a new one (on a new port);
* ``link_drop``: close a random node's relayed connection and refuse it for ``drop_s``;
* ``corrupt``: flip a bit in ``corrupt_fraction`` of the setpoint and telemetry frames on a
  random node's link for ``corrupt_s`` (each receiver's CRC must refuse them).

Each fault waits for its segments to be driven again before the next quiet time starts. A fault
that cannot be injected here is reported so (``not_injected``), never skipped in silence.
Every process started here follows this one (:func:`tentacle.deploy.start_process`) and is
stopped by its PID; the report lists any PID still alive at the end (``left_behind``).
"""

from __future__ import annotations

import os
import random
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

import segment
import transport

from .._description import read_tentacle, resize
from .._processes import free_port, stop_processes, strip_flag
from ..deploy import (
    DeployError,
    check_output_dir,
    check_seconds,
    check_watchdog_ms,
    node_command,
    read_stats,
    start_process,
    stop_on_signals,
    wait_for_line,
)
from ..deploy._trace_writer import FLUSH_S
from ..deploy._watchdog import ON_TIME_MS
from . import _chaos_report as report
from ._chaos_watch import ChaosWatch, SetpointWatch
from ._proxy import LinkProxy

#: The fault kinds, in the report's order.
KINDS = ("node_kill", "node_stop", "coordinator_restart", "link_drop", "corrupt")
#: Segments and node processes of the demo under test.
N_SEGMENTS, N_NODES = 8, 4
#: How long a fault may take to recover (its segments driven again) before it counts as never [s].
REJOIN_TIMEOUT_S = 120.0
#: Growth between a process's first and last sample that stays within bound: open file
#: descriptors, and resident memory [MiB].
FD_GROWTH_BOUND, RSS_GROWTH_BOUND_MIB = 8, 32.0
#: A fault window's tail past its recovery [ns], and its lead before the fault per kind: a
#: SIGKILLed coordinator loses the trace rows it had not flushed (up to FLUSH_S).
WINDOW_TAIL_NS = 200_000_000
WINDOW_LEAD_NS = {"coordinator_restart": int((FLUSH_S + 0.2) * 1e9)}
DEFAULT_LEAD_NS = 100_000_000


def process_usage(pid: int) -> dict | None:
    """``{"fds", "rss_mib"}`` of a live process from ``/proc`` (``None`` once it is gone)."""
    try:
        fds = len(os.listdir(f"/proc/{pid}/fd"))
        rss = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if line.startswith("VmRSS:"))
    except (OSError, StopIteration, ValueError):
        return None
    return {"fds": fds, "rss_mib": rss / 1024.0}


def alive(pid: int) -> bool:
    """Whether ``pid`` is a process that has not exited (a zombie has)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


class _Run:
    """The processes, relays and watches of one chaos run, and the faults it injected."""

    def __init__(self, out: Path, watchdog_ms: float, seed: int, spin_us: float):
        self.out, self.watchdog_ms, self.seed = out, watchdog_ms, seed
        self.tentacle = resize(read_tentacle(None), N_SEGMENTS, seed)
        self.name = self.tentacle.name
        self.groups = [list(range(i, i + N_SEGMENTS // N_NODES)) for i in range(0, N_SEGMENTS, N_SEGMENTS // N_NODES)]
        self.proxies = [LinkProxy(0, seed + k) for k in range(N_NODES)]
        self.spin_us = spin_us
        self.started: list = []  # every process started, for the final check
        self.usage: list = []  # per process: role, pid, first and last samples
        self.nodes: list = [None] * N_NODES
        self.coordinator = None
        self.coordinators = 0
        self.setpoint_watches: list = []
        self.faults: list = []
        self.exits: list = []  # processes found exited before this run stopped them
        self.watch_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.watch = ChaosWatch(self.watch_endpoint, self.name, N_SEGMENTS)  # last: a session to close

    # -- processes ------------------------------------------------------------------------
    def _track(self, proc, role: str):
        self.started.append(proc)
        self.usage.append({"role": role, "pid": proc.pid, "start": None, "end": None})
        return proc

    def _sample(self, proc, which: str) -> None:
        for u in self.usage:
            if u["pid"] == proc.pid and (which == "end" or u["start"] is None):
                u[which] = process_usage(proc.pid)

    def check_exited(self, proc, t0_ns: int) -> None:
        """Record ``proc`` if it has exited by itself (before this run signalled it), with its
        status and its log's last line."""
        if proc is None or proc.poll() is None or any(e["pid"] == proc.pid for e in self.exits):
            return
        role = next(u["role"] for u in self.usage if u["pid"] == proc.pid)
        log = self.out / (f"coordinator-{role.split()[-1]}.log" if role.startswith("coordinator")
                          else f"node-{role.split()[-1]}.log")
        try:
            last = [line for line in log.read_text(errors="replace").splitlines() if line.strip()][-1]
        except (OSError, IndexError):
            last = ""
        self.exits.append({"role": role, "pid": proc.pid, "status": proc.returncode,
                           "seen_at_s": (time.monotonic_ns() - t0_ns) / 1e9, "last_log_line": last[-300:]})

    def start_node(self, g: int):
        extra = ["--connect", self.watch_endpoint, "--watchdog-ms", repr(self.watchdog_ms),
                 "--spin-us", repr(self.spin_us)]
        cmd = strip_flag(node_command(self.groups[g], self.proxies[g].endpoint, resize_to=N_SEGMENTS, seed=self.seed,
                                      stats_path=self.out / f"node-{g}.json", extra=extra), "--listen")
        self.nodes[g] = self._track(start_process(cmd, self.out / f"node-{g}.log", append=True), f"node {g}")

    def start_coordinator(self, duration_s: float) -> None:
        k = self.coordinators
        self.coordinators += 1
        port = free_port()
        for proxy in self.proxies:
            proxy.upstream_port = port
        log = self.out / f"coordinator-{k}.log"
        cmd = [sys.executable, "-m", "tentacle", "coordinator", "--resize", str(N_SEGMENTS), "--seed", str(self.seed),
               "--listen", f"tcp/127.0.0.1:{port}", "--duration", f"{duration_s:.0f}", "--trajectory", "knob",
               "--trace", str(self.out / "trace.csv"), "--wait-timeout", str(REJOIN_TIMEOUT_S), "--json"]
        self.coordinator = self._track(start_process(cmd, log), f"coordinator {k}")
        if not wait_for_line(log, "waiting for", REJOIN_TIMEOUT_S, threading.Event(), self.coordinator):
            raise DeployError(f"coordinator {k} did not start; see {log}")
        self.setpoint_watches.append(SetpointWatch(f"tcp/127.0.0.1:{port}", self.name, k))

    def wait_driven(self, segments, since_ns: int, stop, incarnations=None) -> int | None:
        """When every one of ``segments`` was driven again after ``since_ns`` (by a node
        incarnation past ``incarnations[sid]``, if given); ``None`` after :data:`REJOIN_TIMEOUT_S`,
        or at once when the coordinator has exited by itself."""
        end = time.monotonic() + REJOIN_TIMEOUT_S
        while time.monotonic() < end and not stop.is_set():
            if self.coordinator.poll() is not None:  # it exited by itself: nobody will drive them
                return None
            if incarnations is not None:
                since = since_ns if all(self.watch.segments[s].incarnation > incarnations[str(s)]
                                        for s in segments) else None
            else:
                since = since_ns
            t = None if since is None else self.watch.driven_since(segments, since)
            if t is not None:
                return t
            time.sleep(0.02)
        return None

    # -- faults ---------------------------------------------------------------------------
    def inject(self, kind: str, g: int, t0_ns: int, stop, durations: dict) -> dict:
        for proc in [self.coordinator, *self.nodes]:
            self.check_exited(proc, t0_ns)
        segments = list(range(N_SEGMENTS)) if kind == "coordinator_restart" else self.groups[g]
        fault = {"kind": kind, "node": None if kind == "coordinator_restart" else g, "segments": segments,
                 "coordinator": self.coordinators - 1}
        fault["start_ns"] = time.monotonic_ns()
        fault["t_s"] = (fault["start_ns"] - t0_ns) / 1e9
        incarnations = None
        if kind == "node_kill":
            proc = self.nodes[g]
            incarnations = {str(s): self.watch.segments[s].incarnation for s in segments}
            self._sample(proc, "end")
            fault["start_ns"] = time.monotonic_ns()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            self.start_node(g)
        elif kind == "node_stop":
            os.kill(self.nodes[g].pid, signal.SIGSTOP)
            time.sleep(durations["stop_s"])
            os.kill(self.nodes[g].pid, signal.SIGCONT)
        elif kind == "coordinator_restart":
            self._sample(self.coordinator, "end")
            fault["start_ns"] = time.monotonic_ns()
            os.kill(self.coordinator.pid, signal.SIGKILL)
            self.coordinator.wait()
            self.setpoint_watches[-1].close()
            self.start_coordinator(durations["coordinator_s"])
        elif kind == "link_drop":
            self.proxies[g].drop()
            time.sleep(durations["drop_s"])
            self.proxies[g].restore()
        elif kind == "corrupt":
            fault["pid"] = self.nodes[g].pid
            before = len(self.proxies[g].corrupted)
            self.proxies[g].corrupt_fraction = durations["corrupt_fraction"]
            time.sleep(durations["corrupt_s"])
            self.proxies[g].corrupt_fraction = 0.0
            hits = self.proxies[g].corrupted[before:]
            fault["corrupted_setpoints"] = sum(1 for h in hits if h[2] == transport.SETPOINT)
            fault["corrupted_telemetry"] = sum(1 for h in hits if h[2] == transport.TELEMETRY)
        fault["lifted_ns"] = time.monotonic_ns()
        fault["incarnations"] = incarnations
        if kind == "corrupt":
            fault["recovered_ns"] = fault["lifted_ns"]
        else:
            fault["recovered_ns"] = self.wait_driven(segments, fault["lifted_ns"], stop, incarnations)
        if kind == "node_kill" and fault["recovered_ns"] is not None:
            self._sample(self.nodes[g], "start")
        if kind == "coordinator_restart" and fault["recovered_ns"] is not None:
            self._sample(self.coordinator, "start")
        self.faults.append(fault)
        return fault

    def close(self) -> list:
        """Stop every process (the coordinator first: it flushes its trace), the watches and
        relays; returns the PIDs still alive after."""
        try:
            stop_processes([p for p in (self.coordinator,) if p is not None])
            stop_processes([p for p in self.nodes if p is not None])
            stop_processes(self.started)
        finally:
            for w in self.setpoint_watches:
                try:
                    w.close()
                except Exception:  # noqa: BLE001 - closed when its coordinator died
                    pass
            self.watch.close()
            for proxy in self.proxies:
                proxy.close()
        return [p.pid for p in self.started if alive(p.pid)]


def _inject_until(run: _Run, rng: random.Random, kinds, t0: int, duration_s: float, quiet: tuple, stop,
                  durations: dict) -> None:
    """Faults from :func:`_schedule`, a random quiet time apart, until every kind has been
    injected once and ``duration_s`` has passed since ``t0`` (or ``stop`` is set)."""
    first_round = set(kinds)
    for kind, g in _schedule(rng, kinds):
        gap = rng.uniform(*quiet)
        elapsed = (time.monotonic_ns() - t0) / 1e9
        if stop.is_set() or (not first_round and elapsed + gap >= duration_s):
            return
        time.sleep(gap)
        run.inject(kind, g, t0, stop, durations)
        first_round.discard(kind)


def _schedule(rng: random.Random, kinds):
    """Rounds of ``kinds`` in a shuffled order, each with a random node."""
    while True:
        order = list(kinds)
        rng.shuffle(order)
        for kind in order:
            yield kind, rng.randrange(N_NODES)


def bench_chaos(duration_s: float = 600.0, out="tentacle-out/bench-chaos", *, seed: int = 0,
                watchdog_ms: float = 100.0, quiet_s: tuple = (2.0, 4.0), drop_s: float = 2.0,
                corrupt_s: float = 5.0, corrupt_fraction: float = 0.05, spin_us: float = 0.0,
                stop: threading.Event | None = None) -> dict:
    """``tentacle bench chaos``: 8 segments on 4 node processes under a seeded schedule of faults
    for ``duration_s`` [s] of driving (the first round of faults always completes), logs,
    stats and the trace in ``out``.

    Returns a dict (units in the keys: ``_ms``, ``_s``, ``_mib``):

    * ``faults``: per kind, ``injected`` (count) or ``not_injected`` (why), ``safe_ms`` and
      ``rejoin_ms`` summaries (``{"n", "p50", "p99", "max"}``); ``fault_log``: every fault.
    * ``safe_state``: from the last setpoint a segment applied to its safe state, over the
      coordinator restarts and link drops, against the watchdog + 20 ms (``within_bound``);
      ``stop_resume``: from SIGCONT to the safe state of a SIGSTOPped node's segments.
    * ``setpoints``, ``telemetry``, ``trace``: what was lost outside the fault windows
      (:mod:`tentacle.bench._chaos_report`); ``spurious_trips``: trips outside them.
    * ``processes``: open file descriptors and RSS of every process at its first and last
      sample, against :data:`FD_GROWTH_BOUND` and :data:`RSS_GROWTH_BOUND_MIB`;
      ``left_behind``: PIDs started here still alive at the end (none expected);
      ``unexpected_exits``: processes that exited by themselves (status, last log line).
    * ``within_bound``: every figure above within its bound.

    Raises:
        segment.ParameterError: a bad argument, named.
        DeployError: the demo did not come up.
    """
    duration_s = check_seconds(duration_s, "duration_s", 1.0, 86_400.0)
    seed = segment.internal.check_seed(seed)
    watchdog_ms = check_watchdog_ms(watchdog_ms)
    drop_s = check_seconds(drop_s, "drop_s", 0.01, 600.0)
    corrupt_s = check_seconds(corrupt_s, "corrupt_s", 0.01, 600.0)
    if not 0.0 < float(corrupt_fraction) <= 1.0:
        raise segment.ParameterError("corrupt_fraction", f"corrupt_fraction must be in (0, 1], got {corrupt_fraction!r}")
    lo, hi = (check_seconds(q, "quiet_s", 0.0, 600.0) for q in quiet_s)
    if hi < lo:
        raise segment.ParameterError("quiet_s", f"quiet_s must be (low, high) with low <= high, got {quiet_s!r}")
    out = check_output_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trace.csv").unlink(missing_ok=True)
    stop = stop if stop is not None else threading.Event()
    rng = random.Random(seed)
    not_injected = {} if sys.platform.startswith("linux") else \
        {"node_stop": "SIGSTOP/SIGCONT and /proc need Linux", "node_kill": "needs Linux"}
    durations = {"stop_s": 3.0 * watchdog_ms / 1e3, "drop_s": drop_s, "corrupt_s": corrupt_s,
                 "corrupt_fraction": float(corrupt_fraction), "coordinator_s": duration_s + 600.0}
    me = {"role": "bench (this process)", "pid": os.getpid(), "start": None, "end": None}
    run = _Run(out, watchdog_ms, seed, spin_us)
    try:
        run.start_coordinator(durations["coordinator_s"])
        for g in range(N_NODES):
            run.start_node(g)
        with stop_on_signals(stop):
            up = run.wait_driven(range(N_SEGMENTS), 0, stop)
        if stop.is_set():
            raise KeyboardInterrupt
        if up is None:
            raise DeployError(f"the demo's 8 segments were not all driven within {REJOIN_TIMEOUT_S:g} s; see the "
                              f"logs in {out}")
        t0 = time.monotonic_ns()
        for proc in run.started:
            run._sample(proc, "start")
        me["start"] = process_usage(os.getpid())
        kinds = [k for k in KINDS if k not in not_injected]
        with stop_on_signals(stop):
            _inject_until(run, rng, kinds, t0, duration_s, (lo, hi), stop, durations)
            stop.wait(max(0.0, duration_s - (time.monotonic_ns() - t0) / 1e9))  # the rest of the duration, quiet
        t1 = time.monotonic_ns()
        for proc in [run.coordinator, *run.nodes]:
            run.check_exited(proc, t0)
            run._sample(proc, "end")
        me["end"] = process_usage(os.getpid())
        time.sleep(0.3)  # the last batches reach the trace
    finally:
        left = run.close()
    return _report(run, t0, t1, me, left, not_injected, durations, duration_s, seed)


def _report(run: _Run, t0: int, t1: int, me: dict, left: list, not_injected: dict, durations: dict,
            duration_s: float, seed: int) -> dict:
    records = run.watch.snapshot()
    default_lead = {k: DEFAULT_LEAD_NS for k in KINDS if k not in WINDOW_LEAD_NS}
    spans = report.windows(run.faults, N_SEGMENTS, {**default_lead, **WINDOW_LEAD_NS}, WINDOW_TAIL_NS)
    sent = {w.incarnation: {(sid, seq): t for sid, seq, _, t in w.records()} for w in run.setpoint_watches}
    log = [report.fault_figures(f, records, sent) for f in run.faults]
    bound_ms = run.watchdog_ms + ON_TIME_MS
    faults = {}
    for kind in KINDS:
        rows = [r for r in log if r["kind"] == kind]
        entry = {"injected": len(rows)}
        if kind in not_injected:
            entry["not_injected"] = not_injected[kind]
        entry["rejoin_ms"] = report.summary(r["rejoin_ms"] for r in rows)
        entry["never_rejoined"] = sum(1 for r in rows if r["rejoin_ms"] is None)
        for key in ("safe_ms", "after_resume_ms", "resumed_on_setpoint_age_ms"):
            if rows and key in rows[0]:
                entry[key] = report.summary(v for r in rows for v in r[key])
        if rows and "not_seen_safe" in rows[0]:
            entry["not_seen_safe"] = sum(len(r["not_seen_safe"]) for r in rows)
        faults[kind] = entry
    cut = [v for r in log if r["kind"] in ("coordinator_restart", "link_drop") for v in r["safe_ms"]]
    unseen = sum(len(r["not_seen_safe"]) for r in log if r["kind"] in ("coordinator_restart", "link_drop"))
    safe = {**report.summary(cut), "bound_ms": bound_ms, "not_seen_safe": unseen,
            "unknown_last_setpoint": sum(v is None for v in cut),
            "from_earlier_setpoint": sum(r.get("safe_ms_from_earlier_setpoint", 0) for r in log)}
    safe["within_bound"] = bool(safe["n"]) and unseen == 0 and safe["max"] <= bound_ms
    stops = [r for r in log if r["kind"] == "node_stop"]
    resume = [v for r in stops for v in r["after_resume_ms"]]
    ages = [v for r in stops for v in r["resumed_on_setpoint_age_ms"]]
    stop_resume = {"after_resume_ms": report.summary(resume), "bound_ms": ON_TIME_MS,
                   "resumed_on_setpoint_age_ms": report.summary(ages), "age_bound_ms": run.watchdog_ms,
                   "not_seen_safe": sum(len(r["not_seen_safe"]) for r in stops)}
    stop_resume["within_bound"] = bool(resume or ages) and stop_resume["not_seen_safe"] == 0 and \
        max(resume, default=0.0) <= ON_TIME_MS and max(ages, default=0.0) <= run.watchdog_ms
    uc_limit = np.broadcast_to(np.asarray(run.tentacle.controllers.model.uc_limit, float), (N_SEGMENTS,))
    setpoints = report.setpoint_accounting([w.records() for w in run.setpoint_watches], records, spans, t0, t1,
                                           uc_limit)
    # The nodes' own count, by their stats (written by the incarnations that ran to the end): the
    # setpoints their decoder never accepted (gaps in the sequence numbers between watchdog
    # trips, fault windows included) that no refused frame explains (the relay's corrupted
    # ones; one just before a trip leaves no gap, as the trip resyncs the sequence).
    final = {g: p.pid for g, p in enumerate(run.nodes)}
    stats = {g: s for g in final for s in read_stats([run.out / f"node-{g}.json"])}
    corrupted = {g: sum(f.get("corrupted_setpoints", 0) for f in run.faults if f.get("pid") == final[g]) for g in final}
    setpoints["node_seq_gaps"] = sum(sum(s["setpoint_seq_gaps"]) for s in stats.values())
    setpoints["node_seq_gaps_unexplained"] = sum(max(0, sum(s["setpoint_seq_gaps"]) - sum(s["rejected"].values()))
                                                  for s in stats.values())
    setpoints["node_rejected"] = sum(sum(s["rejected"].values()) for s in stats.values())
    setpoints["node_stats_of"] = sorted(stats)
    setpoints["within_bound"] = setpoints["lost"] == 0 and setpoints["node_seq_gaps_unexplained"] == 0
    telemetry = report.telemetry_accounting(records, spans, t0, t1)
    telemetry["within_bound"] = telemetry["lost_outside_windows"] == 0
    dt = float(np.asarray(run.tentacle.controllers.dt_s).reshape(-1)[0])
    trace = report.trace_gaps(run.out / "trace.csv", records, spans, t0, t1, dt)
    trace["within_bound"] = trace["gaps_outside_windows"] == 0 and trace["unmapped_gaps"] == 0 \
        and trace["gap_overrun_max_ms"] == 0
    corruption = {"setpoints": sum(f.get("corrupted_setpoints", 0) for f in run.faults),
                  "telemetry": sum(f.get("corrupted_telemetry", 0) for f in run.faults),
                  "trips_while_corrupting": sum(r.get("trips", 0) for r in log if r["kind"] == "corrupt"),
                  "setpoints_to_final_incarnations": sum(corrupted.values()),
                  "refused_by_final_incarnations": setpoints["node_rejected"]}
    corruption["within_bound"] = corruption["trips_while_corrupting"] == 0 and \
        corruption["setpoints_to_final_incarnations"] == corruption["refused_by_final_incarnations"]
    processes = []
    for u in run.usage + [me]:
        row = {"role": u["role"], "pid": u["pid"], "start": u["start"], "end": u["end"]}
        if u["start"] and u["end"]:
            row["fd_growth"] = u["end"]["fds"] - u["start"]["fds"]
            row["rss_growth_mib"] = u["end"]["rss_mib"] - u["start"]["rss_mib"]
            row["within_bound"] = row["fd_growth"] <= FD_GROWTH_BOUND and row["rss_growth_mib"] <= RSS_GROWTH_BOUND_MIB
        processes.append(row)
    # the bench holds every record of the run: its growth is the measurement's, not the system's
    system = [p for p in processes[:-1] if "within_bound" in p]
    spurious = report.spurious_trips(records, spans, t0, t1)
    result = {
        "duration_s": duration_s, "ran_s": (t1 - t0) / 1e9, "seed": seed, "segments": N_SEGMENTS,
        "node_processes": N_NODES, "watchdog_ms": run.watchdog_ms, "fault_settings": durations,
        "faults": faults, "fault_log": log, "safe_state": safe, "stop_resume": stop_resume,
        "setpoints": setpoints, "telemetry": telemetry, "trace": trace, "corruption": corruption,
        "spurious_trips": spurious, "bounds": {"fd_growth": FD_GROWTH_BOUND, "rss_growth_mib": RSS_GROWTH_BOUND_MIB},
        "processes": processes, "left_behind": left, "unexpected_exits": run.exits,
    }
    result["within_bound"] = bool(
        all(faults[k]["injected"] for k in KINDS if k not in not_injected) and safe["within_bound"]
        and stop_resume["within_bound"] and setpoints["within_bound"] and telemetry["within_bound"]
        and trace["within_bound"] and corruption["within_bound"] and spurious == 0
        and all(p["within_bound"] for p in system) and not left and not run.exits
        and all(r["rejoin_ms"] is not None for r in log))
    return result
