"""Reliability with real processes on real zenoh (loopback): kills, restarts, signals, the demo end to end."""

import gc
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rerun as rr
import zenoh

import segment
import transport
from sims.internal import distributed
from tentacle import plan_path, read_tentacle, resize
from tentacle.bench import NodeWatch, watchdog_entry
from tentacle.deploy import Coordinator
from tentacle.internal import stop_processes
from tests.helpers import free_endpoint, wait_until

pytestmark = pytest.mark.slow
NAME = "tentacle8"  # the shipped description's name: the keys the processes use



def tentacle_cmd(*args):
    return [sys.executable, "-m", "tentacle", *args]


def spawn(args, log_path):
    out = open(log_path, "wb")
    proc = subprocess.Popen(tentacle_cmd(*args), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    out.close()
    return proc



def test_sigkill_of_the_coordinator_puts_segments_safe_within_the_watchdog_and_they_resume(cli, tmp_path):
    coord_ep, node_ep = free_endpoint(), free_endpoint()
    trace = tmp_path / "trace.csv"
    coordinator_args = ["coordinator", "--resize", "2", "--listen", coord_ep, "--duration", "60", "--trajectory",
                        "knob", "--trace", str(trace)]
    node = spawn(["segment", "--ids", "0-1", "--resize", "2", "--connect", coord_ep, "--listen", node_ep],
                 tmp_path / "node.log")
    coordinator = spawn(coordinator_args, tmp_path / "coordinator-1.log")
    procs = [node, coordinator]
    observer = None
    try:
        observer = NodeWatch(node_ep, NAME)
        driving = lambda frames: [f for f in frames if not f.body.flags & transport.FLAG_SAFE]
        assert wait_until(lambda: len(driving(observer.since(0))) > 20, 90), (tmp_path / "node.log").read_text()
        time.sleep(1.0)  # the trace is flushed every 0.5 s
        flushed = trace.read_bytes()
        assert flushed.count(b"\n") > 100
        kill_ns = time.monotonic_ns()
        os.kill(coordinator.pid, signal.SIGKILL)
        coordinator.wait()
        assert wait_until(lambda: set(observer.first_safe(kill_ns)) == {0, 1})
        # The node says, per segment, how long after its last setpoint the watchdog tripped, on
        # the wall clock (test_watchdog_trips_on_the_wall_clock_under_a_cpu_hog holds it to its
        # bound with the node starved; `bench link` times it on a quiet machine). Here: only that
        # it tripped, within a bound that a stuck watchdog would break.
        trips = lambda: re.findall(r"segment (\d): watchdog tripped at tick \d+, (\d+) ms after its last setpoint",
                                   (tmp_path / "node.log").read_text())
        assert wait_until(lambda: {sid for sid, _ in trips()} == {"0", "1"}), (tmp_path / "node.log").read_text()
        assert all(100 <= int(ms) < 10_000 for _, ms in trips()), trips()  # never early; late only by starvation
        assert node.poll() is None  # a node started by hand outlives its coordinator
        # a new coordinator on the same endpoint: the node reconnects by itself and resumes
        back_ns = time.monotonic_ns()
        procs.append(spawn(coordinator_args, tmp_path / "coordinator-2.log"))
        assert wait_until(lambda: {f.segment_id for f in driving(observer.since(back_ns))} == {0, 1}, 90), \
            (tmp_path / "node.log").read_text()
        log = (tmp_path / "node.log").read_text()
        # every log whole in the message (pytest shortens a long string in the comparison it shows)
        logs = "\n".join(f"--- {p.name}\n{p.read_text()}" for p in sorted(tmp_path.glob("*.log")))
        assert "coordinator gone" in log and "coordinator is back" in log, logs
        # The first run's series ids: 0, or more where a telemetry gap (a slow machine) began a new series.
        first_run = {int(line.split(b",")[4]) for line in flushed.splitlines()[1:] if line.count(b",") == 8}
        second_run_rows = lambda: any(int(line.split(b",")[4]) > max(first_run)
                                      for line in trace.read_bytes().splitlines()[1:] if line.count(b",") == 8)
        assert wait_until(second_run_rows, 20)  # its own series, numbered after the first run's
        os.kill(procs[-1].pid, signal.SIGKILL)  # the second coordinator dies too, mid-write
        procs[-1].wait()
        # Both runs' telemetry is in the one append-only file up to their last flush, as
        # separate series, and the fit reads the file as it is.
        assert trace.read_bytes().startswith(flushed)  # nothing recorded before the kill was lost
        data = segment.read_trace(trace)
        experiments = {int(e) for e in np.unique(data.experiment)}
        assert experiments >= first_run and max(experiments) > max(first_run), (first_run, experiments)
        assert set(np.unique(data.segment)) == {0, 1}
        fit = cli("fit", str(trace), "--model", "output-error", "--json")
        assert fit.returncode == 0, fit.stderr
    finally:
        if observer is not None:
            observer.close()
        stop_processes(procs)


def test_sigkill_of_one_segment_is_seen_at_once_and_the_others_keep_going(tmp_path):
    ep = free_endpoint()
    tentacle = resize(read_tentacle(None), 2, 0)
    plan, _, _ = plan_path(tentacle, "knob", 60.0, 0)
    procs = [spawn(["segment", "--ids", str(i), "--resize", "2", "--connect", ep], tmp_path / f"node-{i}.log")
             for i in (0, 1)]
    stop = threading.Event()
    with zenoh.open(transport.session_config(listen=[ep])) as session:
        coordinator = Coordinator(tentacle, plan, name=NAME)
        coordinator.start(session)
        driver = threading.Thread(target=coordinator.run, args=(stop, 60.0))
        try:
            assert coordinator.wait_for_segments(2, 90.0), (tmp_path / "node-1.log").read_text()
            driver.start()
            time.sleep(1.0)
            kill_ns = time.monotonic_ns()
            os.kill(procs[1].pid, signal.SIGKILL)
            assert wait_until(lambda: not coordinator.links[1].present)
            gone_ms = (coordinator.links[1].left_ns - kill_ns) / 1e6
            # Seen from the closed connection, not from the lease (10 s: zenoh's default). How soon
            # (a few ms on a quiet machine) is `bench link`'s figure (kill_seen_ms): a machine starved
            # by other jobs delays it by whole scheduler slices, so this test only tells the two apart.
            assert gone_ms < 5000.0, f"segment 1 marked gone {gone_ms:.1f} ms after the kill"
            # an update already past its presence check when the departure landed may still send one
            # setpoint; count from the first update that began after it
            updates = coordinator.updates
            assert wait_until(lambda: coordinator.updates >= updates + 2)
            sent = coordinator.links[0].sent
            sent_1 = coordinator.links[1].sent
            assert wait_until(lambda: coordinator.links[0].sent >= sent + 40)  # segment 0 is still driven
            assert coordinator.links[1].sent == sent_1  # the dead one is not
            # it comes back (a new process: its ticks and telemetry sequence start again) and is driven again
            frames_1 = coordinator.links[1].telemetry_frames
            procs.append(spawn(["segment", "--ids", "1", "--resize", "2", "--connect", ep], tmp_path / "node-1b.log"))
            # Driven and heard from again: its telemetry can trail the setpoints by a few frames (a
            # loaded CI run counted 46 new frames against 50 setpoints), so both are waited for.
            back = coordinator.links[1]
            assert wait_until(lambda: back.present and back.sent > sent_1 + 50 and back.telemetry_frames > frames_1 + 50,
                              90), (back.sent - sent_1, back.telemetry_frames - frames_1)
            assert back.joins == 2
        finally:
            stop.set()
            if driver.is_alive():
                driver.join(5)
            stop_processes(procs)
            coordinator.close()


def _child_pids(log_text):
    match = re.search(r"\(PIDs \[([0-9, ]+)\]\)", log_text)
    return [int(p) for p in match.group(1).split(",")] if match else []


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_the_demo_stops_cleanly_on_a_signal_and_leaves_no_process(tmp_path, signum, code):
    log = tmp_path / "demo.log"
    demo = spawn(["demo", "--segments", "2", "--duration", "60", "--trajectory", "knob", "--out", str(tmp_path / "out"),
                  "--no-rrd"], log)
    try:
        assert wait_until(lambda: "driving for" in log.read_text(), 120), log.read_text()
        children = _child_pids(log.read_text())
        assert len(children) == 2
        demo.send_signal(signum)
        assert demo.wait(timeout=30) == code
        assert all(distributed.process_gone(p) for p in children), "a node process outlived the demo"
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["interrupted"] is True and summary["link"]["node_exit_codes"] == [0, 0]
    finally:
        stop_processes([demo])


def test_a_segment_node_stops_on_sigterm_and_writes_its_stats(tmp_path):
    stats = tmp_path / "stats.json"
    node = spawn(["segment", "--ids", "0", "--connect", free_endpoint(), "--stats", str(stats)], tmp_path / "node.log")
    try:
        assert wait_until(lambda: "running segments" in (tmp_path / "node.log").read_text(), 60)
        time.sleep(1.0)
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=20) == 0
        data = json.loads(stats.read_text())
        # A second at 1 kHz: ticks run, or counted missed where a loaded machine held the
        # loop back (so the count asked for is far below a thousand).
        assert data["ticks"] > 0 and data["ticks"] + data["missed_ticks"] > 100 and data["segments"] == [0]
    finally:
        stop_processes([node])


def test_demo_json_end_to_end_and_the_fit_reads_its_trace(cli, tmp_path):
    out = tmp_path / "demo"
    # A 1 s watchdog: this test is about the path end to end; a loaded CI machine can stall a
    # process for 100 ms (the watchdog has its own tests, with real kills).
    result = subprocess.run(tentacle_cmd("demo", "--segments", "2", "--duration", "4", "--out", str(out), "--json",
                                         "--watchdog-ms", "1000"),
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    # the default figure-eight is out of two segments' reach: the demo says so and drives the knob
    assert "2 segments cannot reach the figure-eight path at any scale; driving the knob instead" in result.stderr
    report = json.loads(result.stdout)
    assert [s["segment"] for s in report["segments"]] == [0, 1]
    logs = "".join(p.read_text() for p in sorted(out.glob("node-*.log"))) + result.stderr
    for s in report["segments"]:
        # tracking: finite and nowhere near the +/-35 deg range's ends (a loop that does not close);
        # how well it tracks, on a quiet machine, is the benchmarks' figure
        assert np.isfinite(s["rms_deg"]) and s["rms_deg"] < 20.0 and s["watchdog_trips"] == 0, logs
    link = report["link"]
    # 400 update slots of 10 ms: each ran (one setpoint per segment) or, woken late, was skipped
    # (a loaded machine can starve the coordinator for many slots in a row)
    assert link["coordinator_updates"] + link["skipped_updates"] == 400 and link["coordinator_updates"] > 0
    assert link["lost_setpoints"] == 0 and link["sent_setpoints"] == 2 * link["coordinator_updates"]
    assert link["setpoint_latency_p50_ms"] > 0
    assert (out / "demo.rrd").stat().st_size > 0 and (out / "trace.csv").stat().st_size > 0
    rrd = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd", "verify", str(out / "demo.rrd")],
                         capture_output=True, text=True, timeout=60)
    assert rrd.returncode == 0, rrd.stderr
    recorded = {}  # entity -> the ticks [ms] it holds
    for chunk in rr.chunk.RrdReader(str(out / "demo.rrd")).stream():
        if not chunk.is_static:
            ns = chunk.to_record_batch().column("tick_time").to_numpy().astype("timedelta64[ns]").astype(np.int64)
            recorded.setdefault(str(chunk.entity_path), []).append(np.round(ns / 1e6).astype(np.int64))
    trace = segment.read_trace(out / "trace.csv")
    for sid in (0, 1):
        # Every tick the coordinator traced, from before the first setpoint (the demo drives once
        # the recorder hears every segment) to the last (the nodes stop before the recorder), is
        # in the recording made by the recorder process. A starved node resyncs its schedule and
        # runs fewer ticks than 4 s hold: the trace says.
        ticks = np.round(trace.t[trace.segment == sid] * 1e3).astype(np.int64)
        driven = ticks[trace.u[trace.segment == sid] != 0]
        assert driven.size > 0 and ticks.size > driven.size
        for field in ("x_deg", "duty_pct"):
            held = np.concatenate(recorded[f"/segments/{sid}/{field}"])
            assert held.min() < driven.min(), (field, held.min(), driven.min())
            missing = np.setdiff1d(ticks[ticks >= driven.min()], held)
            assert missing.size == 0, (field, missing[:10], missing.size)
    fit = cli("fit", str(out / "trace.csv"), "--model", "output-error", "--json")  # in this process
    assert fit.returncode == 0, fit.stderr
    # The deployed loop's trace identifies the plants the nodes simulated (the description
    # resized to 2 segments with the demo's seed 0): the slow pole, the static gain and the
    # dead time (the fast pole is often not resolved in 4 s of closed-loop data).
    plants = resize(read_tentacle(), 2, 0).plants
    a1, a2, b, delay = (np.asarray(v, float) for v in (plants.a1, plants.a2, plants.b, plants.delay_s))
    tau1 = 2.0 / (a2 - np.sqrt(a2 * a2 - 4.0 * a1))
    fits = {row["segment"]: row for row in json.loads(fit.stdout)["segments"]}
    assert sorted(fits) == [0, 1]
    for sid, row in fits.items():
        # (fewer samples than the 4 s hold where a loaded machine's nodes miss ticks)
        assert row["converged"] and row["n_samples"] >= 2000, row
        assert abs(row["tau1"] / tau1[sid] - 1.0) < 0.15, (row["tau1"], tau1[sid])
        assert abs((row["b"] / row["a1"]) / (b[sid] / a1[sid]) - 1.0) < 0.2, row
        # The fitted dead time lands a few ms from the truth, also beside busy loops
        # (docs/benchmarks.md); the message keeps the fit's row and the link figures
        assert abs(row["delay_s"] - delay[sid]) < 0.015, (row, delay[sid], link)


def test_bench_link_json_times_the_link_a_killed_segment_and_a_killed_coordinator(tmp_path):
    result = subprocess.run(tentacle_cmd("bench", "link", "--sizes", "2", "--duration", "2", "--kill-trials", "1",
                                         "--out", str(tmp_path), "--json"), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    (row,) = report["results"]
    # 200 update slots in 2 s, each run (a setpoint to each of 2 segments) or, woken late, skipped
    # (how many a loaded machine wakes late for is the benchmark's figure, not this test's)
    assert row["n_segments"] == 2 and row["lost_setpoints"] == 0 and row["skipped_updates"] < 200
    assert 2 * (200 - row["skipped_updates"]) - 10 <= row["sent_setpoints"] <= 2 * (200 - row["skipped_updates"])
    for key in ("setpoint_latency_p50_ms", "setpoint_latency_p99_ms", "telemetry_age_p99_ms", "lateness_p99_ms"):
        assert np.isfinite(row[key]) and row[key] >= 0, key
    # each update's wall time is measured (its size against the 10 ms slot is the benchmark's figure)
    assert 0 < row["update_p50_ms"] <= row["update_p99_ms"], (row["update_p50_ms"], row["update_p99_ms"])
    assert row["missed_ticks"] >= 0 and 0 < row["node_cpu_pct"] < 200
    # the machine's own floor, measured beside the run for as long: the same scheduler, empty ticks
    assert row["floor_missed_ticks"] >= 0 and 0 <= row["floor_lateness_p99_ms"] <= row["floor_lateness_max_ms"]
    assert report["machine"]["spin_us"] == 1000.0  # the bench's loop never sleeps
    # One trial of each kill (a process start each: `--kill-trials` only repeats it): a
    # SIGKILLed node, seen gone from its closed connection, not a liveliness timeout
    assert len(row["kill_seen_ms"]) == 1 and all(0 < ms < 10_000 for ms in row["kill_seen_ms"]), row["kill_seen_ms"]
    assert row["kill_seen_max_ms"] == max(row["kill_seen_ms"])
    logs = sorted(p.name for p in tmp_path.glob("kill-2-*.log"))
    assert logs == ["kill-2-0.log"]
    # a SIGKILLed coordinator process: every segment of the node safe past the 100 ms watchdog
    # (counted from the last setpoint, which came before the kill), the trial with its own
    # coordinator's log; how late the node ran is reported beside it
    safe, delay = row["coordinator_kill_safe_ms"], row["coordinator_kill_node_delay_ms"]
    assert len(safe) == 1 and all(80 < ms < 10_000 for ms in safe), safe  # late only by starvation
    assert row["coordinator_kill_safe_max_ms"] == max(safe)
    assert len(delay) == 1 and all(0 <= ms < 10_000 for ms in delay), delay
    logs = sorted(p.name for p in tmp_path.glob("watchdog-*.log"))
    assert logs == ["watchdog-2-0.log", "watchdog-node-2.log"]
    # one timed trip of each watchdog variant (quiet, beside hogs, starved), or the reason it could not run
    for which in ("quiet", "hogged", "starved"):
        trips = row["watchdog_trips"][which]
        # (a node catching up runs its late ticks back to back: its tick count can trip in less wall time)
        assert "error" in trips or (trips["trips"] >= 1 and trips["trip_delay_max_ms"] > 0.0), (which, trips)


def test_the_watchdog_entry_is_read_from_the_batch_at_or_after_the_tick_count():
    """The node trips no sooner than W ticks and W periods of wall time after the last setpoint:
    after a burst of catch-up ticks the trip comes later than the tick count says, in a batch
    that starts past it (a fresh clone's CI saw ticks 650+10 for a count at 649)."""
    def batch(first_tick, duties, flags=transport.FLAG_WATCHDOG_TRIPPED | transport.FLAG_SAFE, applied=548):
        rows = [(0.1, 0.1, 0.0, 1.0, 2.0, d) for d in duties]
        raw = transport.encode_telemetry(0, 7, 1_000_000_000, first_tick, flags, 3, applied, rows)
        return transport.decode(raw)

    at_count = batch(640, [57.0] * 9 + [50.0])  # the count's tick 649 holds the trip
    assert watchdog_entry(at_count) == (649, 1_000_000_000)
    later = batch(650, [57.0, 56.0, 55.0] + [50.0] * 7)  # the wall rule held it to tick 653
    assert watchdog_entry(later) == (653, 1_000_000_000 - 6 * 1_000_000)
    with pytest.raises(ValueError, match="does not hold its watchdog trip at tick 649 or later"):
        watchdog_entry(batch(650, [50.0] * 10, flags=transport.FLAG_SAFE))
    with pytest.raises(ValueError, match="does not hold its watchdog trip"):
        watchdog_entry(batch(630, [50.0] * 10))  # the count's tick past the batch
    with pytest.raises(ValueError, match="valves are not centred"):
        watchdog_entry(batch(650, [50.0] * 9 + [57.0]))


def test_the_timing_floor_runs_the_node_scheduler_with_empty_ticks_and_restores_the_collector():
    from tentacle.bench import floor

    assert gc.isenabled()
    result = floor(0.2, 1e-3)  # spin a whole period: the thread never sleeps
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert result["ticks"] == 200 and 0 <= result["missed_ticks"] <= 200
    assert 0 <= result["lateness_p50_ms"] <= result["lateness_p99_ms"] <= result["lateness_max_ms"]


def children_of(pid):
    """The PIDs whose parent is ``pid`` now."""
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        kids.append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    return kids


def log_says(path, text):
    return lambda: path.exists() and text in path.read_text()


@pytest.mark.parametrize("parent", ["demo", "demo --sil", "coordinator --rrd", "bench link"])
def test_a_sigkilled_parent_leaves_no_child_and_a_node_started_by_hand_runs_on(cli, tmp_path, parent):
    out, hand = tmp_path / "out", []
    coordinator_ep = free_endpoint()
    if parent.startswith("demo"):
        args = ["demo", "--segments", "2", "--duration", "60", "--trajectory", "knob", "--out", str(out),
                *(["--sil", "--no-rrd"] if "--sil" in parent else [])]
        up = log_says(tmp_path / "parent.log", "driving for")
        expected = 3
    elif parent == "coordinator --rrd":
        hand.append(spawn(["segment", "--ids", "0", "--resize", "1", "--connect", coordinator_ep, "--listen",
                           free_endpoint()], tmp_path / "node.log"))
        args = ["coordinator", "--resize", "1", "--listen", coordinator_ep, "--duration", "60", "--trajectory", "knob",
                "--rrd", str(tmp_path / "run.rrd")]
        up = log_says(tmp_path / "run.rrd.log", "receiving telemetry from all 1 segments")
        expected = 1
    else:
        args = ["bench", "link", "--sizes", "2", "--duration", "5", "--kill-trials", "1", "--watchdog-trials", "0",
                "--out", str(out)]
        up = log_says(out / "node-2.log", "running segments")
        expected = 1
    proc = spawn(args, tmp_path / "parent.log")
    try:
        assert wait_until(lambda: up() and len(children_of(proc.pid)) >= expected, 180), \
            (tmp_path / "parent.log").read_text()
        children = children_of(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        # Each gets SIGTERM from Linux at once and stops within its next tick; 20 s only
        # catches a child that does not follow its parent at all.
        assert wait_until(lambda: all(distributed.process_gone(c) for c in children), 20.0), \
            [c for c in children if not distributed.process_gone(c)]
        if hand:
            assert hand[0].poll() is None  # not a child of the coordinator: it runs on, waiting for one
            again = cli("coordinator", "--resize", "1", "--listen", coordinator_ep, "--duration", "1",
                        "--trajectory", "knob", "--wait-timeout", "60")
            assert again.returncode == 0, again.stderr  # ... and a new coordinator drives it
    finally:
        stop_processes([proc, *hand])


def test_sigterm_while_the_demo_plans_ends_it_at_once_and_touches_nothing(tmp_path):
    """Inverse kinematics for 256 segments plans for minutes in compiled code, where a Python
    signal handler waits; the plan runs in a thread of its own so the demo acts on SIGTERM."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "trace.csv").write_text("a previous run's trace\n")
    log = tmp_path / "demo.log"
    proc = spawn(["demo", "--segments", "256", "--trajectory", "figure-eight", "--out", str(out)], log)
    try:
        time.sleep(8.0)  # well into the planning (the description is read and resized first)
        assert proc.poll() is None, log.read_text()
        assert children_of(proc.pid) == []  # nothing started before the plan
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 143, log.read_text()
        assert time.monotonic() - sent < 30.0  # before: the plan's minutes
        assert "tentacle: terminated" in log.read_text()
        assert sorted(p.name for p in out.iterdir()) == ["trace.csv"]
        assert (out / "trace.csv").read_text() == "a previous run's trace\n"
    finally:
        stop_processes([proc])


def test_a_coordinator_refused_at_discovery_keeps_the_recording_and_every_log(cli, tmp_path):
    rrd, log = tmp_path / "prev.rrd", tmp_path / "prev.log"
    rrd.write_bytes(b"the user's recording")
    log.write_text("the user's own log\n")
    (tmp_path / "prev.rrd.log").write_text("the recorder's earlier log\n")
    kept = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (rrd, log)}
    result = cli("coordinator", "--resize", "1", "--listen", free_endpoint(), "--rrd", str(rrd), "--wait-timeout", "3",
                 "--trajectory", "knob")
    assert result.returncode == 2 and "only 0 of 1 segments came up within 3 s (present: none; missing: 0)" in \
        result.stderr, result.stderr
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (rrd, log)} == kept
    assert not (tmp_path / "prev.rrd.part").exists()
    # the recorder's log, derived from --rrd (documented), is appended to: the earlier one is still there
    assert (tmp_path / "prev.rrd.log").read_text().startswith("the recorder's earlier log\n")


def test_watchdog_trips_on_the_wall_clock_under_a_cpu_hog(tmp_path):
    """A node starved of CPU (two busy processes on its CPU, the node at niceness 19) runs a
    fraction of its ticks. Its watchdog trips on the wall clock, not after 200 ticks: a trip
    comes before the tick count says so, and within a bound that the tick count, run at that
    rate, would far exceed. Timing figures are the bench's (measure_watchdog_trips)."""
    from tentacle.deploy import measure_watchdog_trips

    result = measure_watchdog_trips(tmp_path, trials=3, watchdog_ms=200.0, hogs=2, nice=19, startup_timeout_s=600.0)
    assert result["trials"] == 3 and result["trips"] >= 3, result
    assert result["behind_max_ms"] > 50.0, result  # the hogs did starve the node: its ticks fell behind
    # the wall clock tripped it: before the 200 ticks the count needs (the delay is the bench's figure)
    stats = json.loads((tmp_path / "watchdog-trips-1.json").read_text())  # the node's own (--stats)
    assert min(stats["watchdog_trip_ticks"]) < 200, (stats["watchdog_trip_ticks"], result)
    assert result["trip_seen_max_ms"] < 60_000.0, result  # only a hang
    log = (tmp_path / "watchdog-trips-1.log").read_text()
    assert "ms of ticks behind" in log, log  # a trip that the wall clock made says how far the ticks lagged
