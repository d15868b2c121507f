"""Software in the loop: the C firmware as processes on ptys, a serial bridge, the Python coordinator."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

import segment
import sims
import transport
from tentacle import plan_path, plan_setpoints, read_tentacle, resize
from tentacle.deploy import Coordinator, firmware_args, hosted_params, start_bridges, start_sil_segments
from tentacle.internal import stop_processes
from tests.helpers import free_endpoint, wait_until

pytestmark = pytest.mark.slow



class Sil(tuple):
    """``(tentacle, session, bridges)``, and the session's ``endpoint``."""

    def __new__(cls, tentacle, session, bridges, endpoint):
        sil = super().__new__(cls, (tentacle, session, bridges))
        sil.endpoint = endpoint
        return sil


@pytest.fixture
def sil(tmp_path, request):
    """Two firmware segments behind bridges, on a session the coordinator uses (all on loopback,
    the session listening on ``sil.endpoint``); their watchdog [ms] is the test's parameter
    (100 by default)."""
    tentacle = resize(read_tentacle(None), 2, 0)
    procs, ports = start_sil_segments(tentacle, tmp_path, getattr(request, "param", 100.0))
    stop = threading.Event()
    endpoint = free_endpoint()
    with zenoh.open(transport.session_config(listen=[endpoint])) as session:
        bridges, thread = start_bridges(session, tentacle.name, ports, stop)
        try:
            yield Sil(tentacle, session, bridges, endpoint)
        finally:
            stop.set()
            thread.join(10)
            stop_processes(procs)
    for p in procs:
        assert p.returncode == 0


@pytest.mark.parametrize("sil", [1000.0], indirect=True)  # tracking, not the watchdog: a loaded CI may stall us
def test_firmware_segments_track_as_the_python_loop_does(sil):
    """The coordinator cannot tell: the firmware segments, driven over a 1 Mbaud line, track the
    plan as the same plants simulated with perfect timing do (the Python node's test asserts the
    same 0.4 deg against the same reference)."""
    tentacle, session, _ = sil
    plan, _, _ = plan_path(tentacle, "knob", 6.0, 0)
    coordinator = Coordinator(tentacle, plan)
    coordinator.start(session)
    try:
        assert coordinator.wait_for_segments(2, 30.0)
        coordinator.run(threading.Event(), 3.0)
    finally:
        coordinator.close()
    plants, ctrl = hosted_params(tentacle, [0, 1])
    u_c, _ = plan_setpoints(ctrl.model, plan.x_d, 10, 0.001)
    ref = sims.rollout(segment.mrac(), ctrl, plants, sims.samples(np.repeat(u_c[:300], 10, axis=0), 0.001), 3.0,
                       full_rate=True)
    expected = np.degrees(np.sqrt(np.mean((np.asarray(ref.x) - np.asarray(ref.x_m)) ** 2, axis=1)))
    assert coordinator.updates + coordinator.skipped_updates == 300  # every slot ran or was skipped
    for row, want in zip(coordinator.summary(), expected):
        assert row["setpoints_sent"] == coordinator.updates and row["watchdog_trips"] == 0
        assert row["telemetry_lost"] == 0
        assert abs(row["model_rms_deg"] - want) < 0.4, (row, want)


def test_pulling_the_cable_trips_the_firmware_watchdog_and_the_bridge_reconnects(sil):
    tentacle, session, bridges = sil
    plan, _, _ = plan_path(tentacle, "knob", 30.0, 0)
    frames = []
    sub = session.declare_subscriber(transport.segment_key(tentacle.name, 0, "telemetry"),
                                     lambda s: frames.append((time.monotonic(), transport.decode(s.payload.to_bytes()))))
    coordinator = Coordinator(tentacle, plan)
    coordinator.start(session)
    stop = threading.Event()
    driver = threading.Thread(target=coordinator.run, args=(stop, 30.0))
    try:
        assert coordinator.wait_for_segments(2, 30.0)
        driver.start()
        time.sleep(1.0)
        pulled = time.monotonic()
        bridges[0].pull_cable(0.5)
        assert wait_until(lambda: not coordinator.links[0].present, 1.0)  # the bridge's token went with the line
        assert wait_until(lambda: coordinator.links[0].present and coordinator.links[0].joins == 2, 5.0)
        # back on the line: first the safe state the watchdog put it in, then driven again
        assert wait_until(lambda: any(f.body.flags & transport.FLAG_SAFE for t, f in frames if t > pulled + 0.5), 3.0)
        assert wait_until(lambda: not frames[-1][1].body.flags & transport.FLAG_SAFE, 3.0)
        assert coordinator.links[1].joins == 1 and coordinator.links[1].present  # the other segment never left
    finally:
        stop.set()
        if driver.is_alive():
            driver.join(5)
        coordinator.close()
        sub.undeclare()


def test_a_config_query_to_a_pulled_line_is_refused_without_holding_the_other_lines(sil):
    """The bridge answers a config query from its loop: with segment 0's cable out, a read of it
    gets the bridge's error after ``config_reply_s``, and meanwhile segment 1's telemetry keeps
    arriving (a callback that waited would hold zenoh's thread); plugged in, it answers again."""
    tentacle, session, bridges = sil
    key = lambda sid: transport.segment_key(tentacle.name, sid, "config")
    arrivals = []
    sub = session.declare_subscriber(transport.segment_key(tentacle.name, 1, "telemetry"),
                                     lambda s: arrivals.append(time.monotonic()))
    try:
        assert wait_until(lambda: all(b.link_up for b in bridges), 30.0)
        bridges[0].pull_cable(3.0)
        asked = time.monotonic()
        replies = list(session.get(key(0), timeout=5.0))
        answered = time.monotonic()
        assert [r.err.payload.to_string() for r in replies if r.ok is None] == [
            "the segment did not answer (config refused, or the line is down)"]
        assert bridges[0].config_reply_s - 0.05 <= answered - asked <= 3.0
        during = [t for t in arrivals if asked < t < answered]
        assert len(during) >= 10 and np.max(np.diff([asked, *during, answered])) < 0.5  # 100 Hz batches went on
        assert wait_until(lambda: bridges[0].link_up, 10.0)
        config = transport.decode(next(r.ok for r in session.get(key(0), timeout=5.0) if r.ok).payload.to_bytes())
        assert config.type == transport.CONFIG and config.body.op == transport.CONFIG_APPLIED
    finally:
        sub.undeclare()


def test_demo_sil_runs_the_firmware_end_to_end(tmp_path):
    out = tmp_path / "sil"
    result = subprocess.run([sys.executable, "-m", "tentacle", "demo", "--sil", "--segments", "2", "--duration", "3",
                             "--watchdog-ms", "1000", "--trajectory", "knob",  # no IK to compile first
                             "--out", str(out), "--json", "--no-rrd"], capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    link = report["link"]
    assert report["sil"] is True and link["node_exit_codes"] == [0, 0]
    assert link["coordinator_updates"] + link["skipped_updates"] == 300  # 3 s of 10 ms slots, each run or skipped
    for row in report["segments"]:
        # A setpoint per update; a bridge whose line stalls (a loaded CI machine) withdraws the
        # segment's token until telemetry flows again, and no setpoint goes to it meanwhile:
        # a fresh-clone run under the whole suite sent 293 of 300. RMS x - x_m is 1.5-1.7 deg alone
        # and was 3.6 deg under the whole suite (late setpoints are bigger steps for the MIT
        # rule); the bound is the Python demo's (test_deploy), the close tracking is
        # test_firmware_segments_track_as_the_python_loop_does's to check.
        assert row["watchdog_trips"] == 0 and row["model_rms_deg"] < 5.0
        assert link["coordinator_updates"] - 15 <= row["setpoints_sent"] <= link["coordinator_updates"]
    assert segment.read_trace(out / "trace.csv").t.size > 5000


def test_a_run_that_never_tracked_is_an_error_not_a_report_of_nulls(cli, sil):
    """x_d setpoints to firmware segments in u_c mode: behind a bridge a segment declares no role
    and sends no diagnostics, so nothing names the mismatch while it runs; the segments stay
    in their safe state and the report has no tracking error. That fails the command."""
    result = cli("coordinator", "--resize", "2", "--connect", sil.endpoint, "--listen", free_endpoint(),
                 "--setpoint-mode", "x_d", "--duration", "1", "--trajectory", "knob", "--json")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("tentacle: error: segments 0, 1 never tracked the plan")
    report = json.loads(result.stdout)  # the report is still printed, its errors null
    assert [row["rms_deg"] for row in report["segments"]] == [None, None]


@pytest.mark.parametrize("sil", [1000.0], indirect=True)
def test_the_firmware_applies_the_coordinators_law_and_its_u_ff_over_the_bridge(sil):
    """Two-channel feedforward and the ``sigma`` law to firmware booted on the MIT rule: the law
    write goes through the bridge into ``seg_params_t`` (the applied reply and a later read carry
    it), and each telemetry duty is ``(u_c theta + 50) + u_ff`` in float32 for a u_ff of the
    table, in the table's order: the C decoder handed u_ff to ``seg_offer_setpoint``."""

    booted, session, _ = sil
    assert "gamma_bias=0.0" in firmware_args(booted, 0) and "bias_limit=6.0" in firmware_args(booted, 0)
    gains = segment.check_gains({k: np.full(2, v) for k, v in segment.law_gains("sigma", sigma=0.5).items()})
    tentacle = booted._replace(controllers=booted.controllers._replace(gains=gains), laws=("sigma",) * 2)
    assert "sigma=0.5" in firmware_args(tentacle, 1)
    plan, _, _ = plan_path(tentacle, "knob", 30.0, 0)
    coordinator = Coordinator(tentacle, plan, feedforward="two-channel")
    u_ff = coordinator.feedforward_u_ff
    telemetry = []
    sub = session.declare_subscriber(transport.segment_key(tentacle.name, 0, "telemetry"),
                                     lambda s: telemetry.append(transport.decode(s.payload.to_bytes()).body))
    key = transport.segment_key(tentacle.name, 1, "config")
    coordinator.start(session)
    stop = threading.Event()
    try:
        assert coordinator.wait_for_segments(2, 30.0)
        before = transport.decode(next(iter(session.get(key, timeout=5.0))).ok.payload.to_bytes()).body
        assert before.sigma == 0.0 and before.bias_limit == 6.0
        applied = coordinator.write_laws()
        now = transport.decode(next(iter(session.get(key, timeout=5.0))).ok.payload.to_bytes()).body
        for got in (applied[1], now):
            assert got.sigma == np.float32(0.5) and got.gamma_bias == 0.0 and got.split == 0.0
            assert got._replace(sigma=0.0, op=before.op) == before  # the law alone changed
        coordinator.run(stop, 2.0)
    finally:
        coordinator.close()
        sub.undeclare()
    f32, row, checked = np.float32, 0, 0
    running = [b for b in telemetry if not b.flags & (transport.FLAG_SAFE | transport.FLAG_WATCHDOG_TRIPPED)]
    for batch in running[1:]:
        for s in batch.samples:
            if not 20.0 < s["duty"] < 80.0:
                continue
            base = f32(f32(f32(s["u_c"]) * f32(s["theta"])) + f32(50.0))
            ahead = np.flatnonzero(f32(base + (f32(0.0) + u_ff[row:, 0])) == f32(s["duty"]))
            assert ahead.size, f"duty {s['duty']!r} at u_c {s['u_c']!r}: no u_ff of the table from row {row} on"
            row += int(ahead[0])
            checked += 1
    assert checked >= 300 and row >= 40 and np.abs(u_ff[:row, 0]).max() > 0.1, (checked, row)
