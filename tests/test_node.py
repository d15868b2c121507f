"""The segment node and the coordinator on real zenoh sessions (loopback, in this process)."""

import os
import struct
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
from tentacle.deploy import (
    TRACE_HEADER,
    Coordinator,
    DeployError,
    SegmentNode,
    TraceWriter,
    hosted_params,
    parse_ids,
)
from tests.helpers import free_endpoint, wait_until

NAME = "nodetest"




class RunningNode:
    """A SegmentNode on its own session and thread; stopped and closed on exit."""

    def __init__(self, endpoint, ids=(0, 1), listen: bool = False, **kwargs):
        tentacle = resize(read_tentacle(None), max(ids) + 1, 0)
        plants, ctrl = hosted_params(tentacle, list(ids))
        self.node = SegmentNode(NAME, list(ids), plants, ctrl, **kwargs)
        self.endpoint = endpoint
        # listening too, as `tentacle segment` does: another peer (a recorder) then reaches it
        self.listen = ["tcp/127.0.0.1:0"] if listen else []
        self.stop = threading.Event()
        self.stats = None

    def __enter__(self):
        self.session = zenoh.open(transport.session_config(connect=[self.endpoint], listen=self.listen))
        self.thread = threading.Thread(target=self._run)
        self.thread.start()
        return self

    def _run(self):
        self.stats = self.node.run(self.session, self.stop)

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(10)
        self.session.close()
        return False


@pytest.fixture
def hub():
    endpoint = free_endpoint()
    with zenoh.open(transport.session_config(listen=[endpoint])) as session:
        yield endpoint, session


def test_parse_ids_and_hosted_params():
    assert parse_ids("0-3,7") == [0, 1, 2, 3, 7]
    for bad in ("a", "", "3-x"):
        with pytest.raises(segment.ParameterError, match="^ids"):
            parse_ids(bad)
    tentacle = read_tentacle(None)
    plants, ctrl = hosted_params(tentacle, [2, 5])
    assert np.asarray(plants.a1).shape == (2,) and float(plants.a1[1]) == float(tentacle.plants.a1[5])
    with pytest.raises(ValueError, match="segment ids must be in 0..7"):
        hosted_params(tentacle, [8])
    with pytest.raises(ValueError, match="repeat"):
        hosted_params(tentacle, [1, 1])


def test_node_applies_setpoints_reports_telemetry_and_survives_garbage(hub):
    endpoint, session = hub
    frames, alive = [], []
    tel = session.declare_subscriber(transport.all_segments(NAME, "telemetry"),
                                     lambda s: frames.append(transport.decode(s.payload.to_bytes())))
    live = session.liveliness().declare_subscriber(transport.all_segments(NAME, "alive"),
                                                   lambda s: alive.append((str(s.key_expr), s.kind)), history=True)
    pub = session.declare_publisher(transport.segment_key(NAME, 0, "setpoint"))
    try:
        with RunningNode(endpoint) as running:
            node = running.node
            assert wait_until(lambda: len(alive) == 2 and len(frames) > 4)
            assert all(f.body.flags & transport.FLAG_SAFE for f in frames[:2])  # waiting: safe until a setpoint
            # garbage of every kind on the setpoint key: nothing applied
            good = transport.encode_setpoint(0, 10, time.monotonic_ns(), transport.MODE_UC, 10, 8.0)
            # The CRC's last byte flipped (not set to 0: it is 0 in one frame of 256, and
            # the frame's stamp makes every run's CRC different).
            bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
            for junk in (b"", b"garbage", bad_crc, transport.encode_setpoint(1, 11, 0, transport.MODE_UC,
                                                                                       10, 8.0),
                         transport.encode_setpoint(0, 12, 0, transport.MODE_XD, 10, 0.1)):
                pub.put(junk)
            counts = node.decoders[0].counts
            expected = {"short": 2, "crc": 1, "segment": 1, "mode": 1}
            assert wait_until(lambda: all(counts[k] == n for k, n in expected.items())), dict(counts)
            assert node.loop.applied[0] == 0 and node.loop.safe[0]
            # u_ff non-finite or out of range (v3's second channel): refused and counted by reason
            bad_ff = bytearray(transport.encode_setpoint(0, 9, 0, transport.MODE_UC, 10, 8.0, 1.0))
            for u_ff in (float("nan"), 150.0):
                bad_ff[28:32] = struct.pack("<f", u_ff)
                pub.put(transport.reseal(bytes(bad_ff[:-4])))
            assert wait_until(lambda: counts["non_finite"] == 1 and counts["out_of_range"] == 1), dict(counts)
            # a valid setpoint is applied at a tick boundary, its u_ff too; a replay of it is refused
            good = transport.encode_setpoint(0, 10, time.monotonic_ns(), transport.MODE_UC, 10, 8.0, -3.5)
            pub.put(good)
            assert wait_until(lambda: node.loop.applied[0] == 1)
            pub.put(good)
            assert wait_until(lambda: counts["stale"] == 1)
            assert node.loop.applied[0] == 1 and float(node.loop.reference[0]) == pytest.approx(8.0)
            assert float(node.loop.feedforward[0]) == -3.5
            seen = len(frames)
            assert wait_until(lambda: any(f.segment_id == 0 and f.body.last_setpoint_seq == 10 and
                                          not f.body.flags & transport.FLAG_SAFE for f in frames[seen:]))
            # no more setpoints: the watchdog puts it back in the safe state (how soon: bench link's figure)
            assert wait_until(lambda: node.loop.safe[0])
            assert node.loop.trips[0] == 1
        # telemetry batches of one segment are contiguous ticks
        zero = [f.body for f in frames if f.segment_id == 0]
        firsts = np.array([b.first_tick for b in zero])
        assert np.all(np.diff(firsts) == 10)
        assert running.stats["watchdog_trips"] == [1, 0]
        assert wait_until(lambda: any(kind == zenoh.SampleKind.DELETE for _, kind in alive))  # token gone at exit
    finally:
        tel.undeclare()
        live.undeclare()
        pub.undeclare()


def test_config_queryable_reads_validates_and_applies(hub):
    endpoint, session = hub
    key = transport.segment_key(NAME, 1, "config")

    def ask(payload=None):
        for _ in range(100):  # the queryable takes a moment to be routed
            replies = list(session.get(key, payload=payload, timeout=2.0))
            if replies:
                return replies[0]
            time.sleep(0.02)
        raise AssertionError("no reply")

    with RunningNode(endpoint) as running:
        reply = ask()
        applied = transport.decode(reply.ok.payload.to_bytes()).body
        assert applied.op == transport.CONFIG_APPLIED and applied.watchdog_ms == 100
        assert applied.a1m == pytest.approx(4000.0)
        wanted = applied._replace(op=transport.CONFIG_WRITE, gamma=33.0, watchdog_ms=250, uc_limit=20.0)
        reply = ask(transport.encode_config(1, 0, 0, wanted))
        now = transport.decode(reply.ok.payload.to_bytes()).body
        assert now.gamma == pytest.approx(33.0) and now.watchdog_ms == 250 and now.uc_limit == pytest.approx(20.0)
        assert float(running.node.loop.params.gamma[1]) == pytest.approx(33.0)
        assert float(running.node.loop.params.gamma[0]) != pytest.approx(33.0)  # only segment 1 changed
        # inconsistent settings (duty_min above the 50 % center) are refused, nothing changes
        reply = ask(transport.encode_config(1, 0, 0, wanted._replace(duty_min=60.0, gamma=1.0)))
        assert reply.err is not None and "duty bounds" in reply.err.payload.to_string()
        assert float(running.node.loop.params.gamma[1]) == pytest.approx(33.0)
        reply = ask(b"\x00garbage")
        assert reply.err is not None and "rejected config frame" in reply.err.payload.to_string()
        # the adaptive law's gains (v3): read as the description's (the MIT rule), written, applied, reported
        assert {k: getattr(applied, k) for k in transport.CONFIG_GAINS} == segment.law_gains("mit")
        law = dict(gamma_bias=500.0, gamma_lyapunov=0.5, normalization=4.0, sigma=0.1, split=1.0, bias_limit=8.0)
        reply = ask(transport.encode_config(1, 0, 0, wanted._replace(**law)))
        now = transport.decode(reply.ok.payload.to_bytes()).body
        assert {k: getattr(now, k) for k in transport.CONFIG_GAINS} == pytest.approx(law)
        gains = running.node.loop.params.gains
        assert {k: float(getattr(gains, k)[1]) for k in law} == pytest.approx(law)
        assert float(gains.gamma_bias[0]) == 0.0  # only segment 1 changed
        # a write refused for another setting changes no gain either (all or nothing)
        reply = ask(transport.encode_config(1, 0, 0, wanted._replace(**law)._replace(sigma=0.5, duty_min=60.0)))
        assert reply.err is not None and "duty bounds" in reply.err.payload.to_string()
        assert float(running.node.loop.params.gains.sigma[1]) == pytest.approx(0.1)


def test_coordinator_drives_nodes_and_writes_a_fittable_trace(hub, tmp_path):
    endpoint, session = hub
    tentacle = resize(read_tentacle(None), 2, 0)
    plan, _, _ = plan_path(tentacle, "knob", 6.0, 0)
    trace = tmp_path / "trace.csv"
    coordinator = Coordinator(tentacle, plan, name=NAME, trace_path=trace)
    coordinator.start(session)
    try:
        # A long watchdog: this test is about tracking and the trace (the watchdog has its own
        # tests), and a loaded CI machine can stall this one process's threads for 100 ms.
        with RunningNode(endpoint, watchdog_s=1.0):
            assert coordinator.wait_for_segments(2, 60.0)
            coordinator.run(threading.Event(), 3.0)
    finally:
        coordinator.close()
    rows = coordinator.summary()
    assert [r["segment"] for r in rows] == [0, 1]
    # The same plants and plan simulated with perfect timing (plan_setpoints + sims.rollout):
    # the deployed loop over zenoh must track as well, up to the jitter of real time.
    plants, ctrl = hosted_params(tentacle, [0, 1])
    u_c, _ = plan_setpoints(ctrl.model, plan.x_d, 10, 0.001)
    sim = sims.rollout(segment.mrac(), ctrl, plants, sims.samples(np.repeat(u_c[:300], 10, axis=0), 0.001), 3.0,
                       full_rate=True)
    sim_model_rms = np.degrees(np.sqrt(np.mean((np.asarray(sim.x) - np.asarray(sim.x_m)) ** 2, axis=1)))
    assert coordinator.updates + coordinator.skipped_updates == 300  # every slot ran or was skipped
    for r, expected in zip(rows, sim_model_rms):
        assert r["setpoints_sent"] == coordinator.updates and r["watchdog_trips"] == 0 and r["telemetry_lost"] == 0
        assert abs(r["model_rms_deg"] - expected) < 0.4, (r, expected)
        assert r["rms_deg"] < expected + 1.0
    data = segment.read_trace(trace)
    # 3 s of two segments is 6000 ticks at most; a loaded machine's node misses some (under the
    # whole suite), and the run ends at 3 s of wall time
    assert set(np.unique(data.segment)) == {0, 1} and data.t.size > 4000
    assert len(segment.split_series(data)) >= 2  # uniformly sampled series, as the fit needs


def test_coordinator_rrd_records_the_run_from_before_its_first_setpoint(cli, tmp_path):
    import rerun as rr

    endpoint, rrd, trace = free_endpoint(), tmp_path / "run.rrd", tmp_path / "trace.csv"
    with RunningNode(endpoint, listen=True, watchdog_s=1.0):
        result = cli("coordinator", "--resize", "2", "--tentacle", NAME, "--listen", endpoint, "--duration", "1",
                     "--trajectory", "knob", "--trace", str(trace), "--rrd", str(rrd), "--json")
    log = (tmp_path / "run.rrd.log").read_text()  # the recorder logs beside its recording
    assert result.returncode == 0, result.stderr + log
    # The coordinator drove only once its recorder process received both segments' telemetry.
    assert "receiving telemetry from all 2 segments" in log, log
    held = {}
    for chunk in rr.chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static and str(chunk.entity_path).endswith("/x_deg"):
            ns = chunk.to_record_batch().column("tick_time").to_numpy().astype("timedelta64[ns]").astype(np.int64)
            held.setdefault(str(chunk.entity_path), []).append(np.round(ns / 1e6).astype(np.int64))
    rows = np.genfromtxt(trace, delimiter=",", names=True)  # the trace's every column, u_c among them
    for sid in (0, 1):
        mine = rows[rows["segment"] == sid]
        ticks = np.round(mine["t"] * 1e3).astype(np.int64)
        driven = ticks[mine["u"] != 0]
        # A new setpoint's u_c applies at these ticks. The node holds the last one after the run,
        # until its watchdog trips a second later and u_c goes to 0 (not a setpoint).
        setpoints = ticks[1:][(np.diff(mine["u_c"]) != 0) & (mine["u_c"][1:] != 0)]
        recorded = np.concatenate(held[f"/segments/{sid}/x_deg"])
        assert driven.size > 500 and recorded.min() < driven.min(), (recorded.min(), driven.min())
        # Every tick from the first setpoint to 50 ms before the last: the recorder stops as the
        # run ends, while the node goes on (the trace has its ticks until the watchdog). A starved
        # node runs fewer ticks than the run's 1 s of wall time, so the window is the trace's own.
        run = ticks[(ticks >= setpoints.min()) & (ticks <= setpoints.max() - 50)]
        missing = np.setdiff1d(run, recorded)
        assert run.size > 500 and missing.size == 0, (sid, missing[:10], missing.size)


def test_a_coordinator_woken_late_skips_to_the_plan_row_for_now(monkeypatch):
    tentacle = resize(read_tentacle(None), 2, 0)
    plan, _, _ = plan_path(tentacle, "knob", 2.0, 0)
    coordinator = Coordinator(tentacle, plan, name=NAME)
    aimed = []
    real_update = coordinator.update

    def update(target_row):  # the real update (no segment is present), timed, and once stalled
        aimed.append((time.monotonic_ns(), target_row))
        if len(aimed) == 5:
            time.sleep(0.085)  # as a process starved of CPU: slots 5..12 pass meanwhile
        real_update(target_row)

    monkeypatch.setattr(coordinator, "update", update)
    try:
        coordinator.run(threading.Event(), 0.3)
    finally:
        coordinator.close()
    for woke, row in aimed:  # each aims at the slot after the one wall time is in (or, preempted since, one behind)
        assert (woke - coordinator.start_ns) // 10_000_000 + 1 - row in (0, 1)
    assert coordinator.updates == len(aimed) and coordinator.updates + coordinator.skipped_updates == 30
    assert coordinator.skipped_updates >= 7


def test_a_run_appending_to_a_trace_cut_short_by_a_kill_continues_after_its_last_whole_row(tmp_path, capsys):
    trace = tmp_path / "trace.csv"
    rows = "".join(f"{k * 1e-3:.6f},0,0.001,1,{experiment},0,1,0,50\n" for experiment in (0, 1) for k in range(30))
    trace.write_text(TRACE_HEADER + rows + "0.030000,0,0.0")  # the last run was killed mid-write
    assert TraceWriter(trace, 1e-3).first_experiment == 2  # the next run's series is experiment 2
    assert trace.read_text() == TRACE_HEADER + rows  # its rows will start on a line of their own
    assert "removed a cut-short last row (14 bytes)" in capsys.readouterr().err
    trace.write_text(TRACE_HEADER + "0.000000,0,0.0")  # killed in its first flush
    assert TraceWriter(trace, 1e-3).first_experiment == 0 and trace.read_text() == TRACE_HEADER
    foreign = tmp_path / "notes.csv"
    foreign.write_text("a,b\n1,2")
    with pytest.raises(ValueError, match="is not a deployment trace"):
        TraceWriter(foreign, 1e-3)
    assert foreign.read_text() == "a,b\n1,2"  # another program's file is left as it was


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to keep one for the loop")
def test_keep_threads_off_leaves_the_loop_cpu_to_the_loop_thread_alone():
    # In a child process: the affinity of every thread, and of threads started afterwards
    # (zenoh's runtime, started when the session opens), must leave the loop's CPU free.
    loop_cpu = max(os.sched_getaffinity(0))
    script = f"""
import os, threading, zenoh, transport
from tentacle.deploy import keep_threads_off
before = threading.Thread(target=threading.Event().wait, args=(30,), daemon=True)
before.start()
keep_threads_off({loop_cpu})
with zenoh.open(transport.session_config()) as session:
    masks = {{int(t): os.sched_getaffinity(int(t)) for t in os.listdir("/proc/self/task")}}
print(len(masks), all({loop_cpu} not in m and m for m in masks.values()))
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    count, clear = result.stdout.split()
    assert int(count) > 3 and clear == "True", result.stdout  # zenoh started threads, none on the loop's CPU


def test_a_coordinator_of_the_other_setpoint_mode_is_refused_when_it_finds_the_segments(cli, tmp_path):
    endpoint, rrd = free_endpoint(), tmp_path / "run.rrd"
    rrd.write_bytes(b"an earlier recording")
    with RunningNode(endpoint, listen=True):  # u_c segments
        result = cli("coordinator", "--resize", "2", "--tentacle", NAME, "--listen", endpoint, "--setpoint-mode", "x_d",
                     "--duration", "2", "--trajectory", "knob", "--rrd", str(rrd))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("tentacle: error: segment 0 runs u_c setpoints and this coordinator sends x_d"), \
        result.stderr
    assert rrd.read_bytes() == b"an earlier recording"  # refused before it drove: the recording is kept
    assert not (tmp_path / "run.rrd.part").exists()


def test_discovery_names_segments_of_another_tentacle_and_ids_beyond_the_description(hub):
    endpoint, session = hub
    tentacle = resize(read_tentacle(None), 2, 0)
    plan, _, _ = plan_path(tentacle, "knob", 3.0, 0)
    coordinator = Coordinator(tentacle, plan, name="othername")
    coordinator.start(session)
    try:
        with RunningNode(endpoint, ids=(0, 1)), RunningNode(endpoint, ids=(4,)):
            assert not coordinator.wait_for_segments(2, 3.0)
            said = coordinator.discovery()
        assert "present: none; missing: 0-1" in said
        assert "segments 0-1, 4 of tentacle 'nodetest' are alive" in said and "--tentacle nodetest" in said, said
    finally:
        coordinator.close()
    coordinator = Coordinator(tentacle, plan, name=NAME)
    coordinator.start(session)
    try:
        with RunningNode(endpoint, ids=(0, 4)):
            assert not coordinator.wait_for_segments(2, 3.0)
            said = coordinator.discovery()
        assert "present: 0; missing: 1" in said and "alive beyond the description's 2 segments: 4" in said, said
    finally:
        coordinator.close()


def test_a_segment_of_another_wire_version_is_named_from_its_role_or_its_telemetry(hub):
    endpoint, session = hub
    tentacle = resize(read_tentacle(None), 1, 0)
    plan, _, _ = plan_path(tentacle, "knob", 3.0, 0)
    with zenoh.open(transport.session_config(connect=[endpoint])) as other:
        # A newer segment's tokens, as it would declare them: the coordinator reads its role.
        role = other.liveliness().declare_token(transport.role_key(NAME, 0, "u_c", transport.VERSION + 1))
        alive = other.liveliness().declare_token(transport.segment_key(NAME, 0, "alive"))
        coordinator = Coordinator(tentacle, plan, name=NAME)
        coordinator.start(session)
        try:
            with pytest.raises(DeployError, match=f"segment 0 speaks wire version {transport.VERSION + 1} and this "
                                                  f"coordinator {transport.VERSION}"):
                coordinator.wait_for_segments(1, 10.0)
        finally:
            coordinator.close()
            role.undeclare()
        # An older one declares no role; its telemetry, of version 1, is refused and named.
        frame = bytearray(transport.encode_telemetry(0, 1, 0, 0, 0, 0, 0, np.zeros(10, transport.TELEMETRY_DTYPE)))
        frame[2] = 1
        pub = other.declare_publisher(transport.segment_key(NAME, 0, "telemetry"))
        coordinator = Coordinator(tentacle, plan, name=NAME)
        coordinator.start(session)
        try:
            with pytest.raises(DeployError, match="segment 0's telemetry was refused: unsupported wire version 1"):
                end = time.monotonic() + 10.0
                while time.monotonic() < end:
                    pub.put(transport.reseal(bytes(frame[:-4])))
                    coordinator.wait_for_segments(1, 0.05)
        finally:
            coordinator.close()
            pub.undeclare()
            alive.undeclare()


def test_a_flipped_version_byte_is_corruption_not_another_version(hub):
    """A telemetry frame whose version byte was flipped in transit (its CRC no longer holds) is
    refused, and the run goes on; only an intact frame of another version, or several such frames
    in a row (``VERSION_EVIDENCE``) with nothing valid between, name the segment as another version."""
    from tentacle.deploy import VERSION_EVIDENCE

    endpoint, session = hub
    tentacle = resize(read_tentacle(None), 1, 0)
    plan, _, _ = plan_path(tentacle, "knob", 3.0, 0)
    def good(seq):
        return transport.encode_telemetry(0, seq, 0, 0, 0, 0, 0, np.zeros(10, transport.TELEMETRY_DTYPE))

    flipped = bytearray(good(1))
    flipped[2] ^= 0x08  # version 3 -> 11, the CRC left as it was
    with zenoh.open(transport.session_config(connect=[endpoint])) as other:
        pub = other.declare_publisher(transport.segment_key(NAME, 0, "telemetry"))
        coordinator = Coordinator(tentacle, plan, name=NAME)
        coordinator.start(session)
        try:
            # the route first (a put before the subscriber's declaration has reached the publisher is lost)
            assert wait_until(lambda: pub.put(good(1)) or coordinator.links[0].telemetry_frames >= 1)
            for sent in range(1, VERSION_EVIDENCE):
                pub.put(bytes(flipped))
                assert wait_until(lambda: coordinator.decoder.counts["version"] >= sent)  # noqa: B023
                assert coordinator.mismatches() == [], coordinator.mismatches()
            pub.put(good(2))  # a valid frame between: the count starts again
            assert wait_until(lambda: coordinator.links[0].telemetry_frames >= 2)
            for _ in range(VERSION_EVIDENCE - 1):
                pub.put(bytes(flipped))
            assert wait_until(lambda: coordinator.decoder.counts["version"] >= 2 * VERSION_EVIDENCE - 2)
            assert coordinator.mismatches() == []
            pub.put(bytes(flipped))  # the VERSION_EVIDENCE-th in a row
            assert wait_until(lambda: coordinator.mismatches() != [])
            assert f"unsupported wire version {transport.VERSION ^ 0x08}" in coordinator.mismatches()[0]
        finally:
            coordinator.close()
            pub.undeclare()


def test_a_segment_that_refuses_its_law_or_applies_another_fails_the_start_by_name(hub):
    """``write_laws`` reads, writes and checks the applied reply: a segment that answers the
    write with an error, or applies other gains, or does not answer, is a DeployError naming it;
    one that misses a query (a lost frame, a held-up bridge) is asked again."""
    from tentacle.deploy import write_laws

    endpoint, session = hub
    tentacle = resize(read_tentacle(None), 2, 0)
    gains = segment.check_gains({k: np.full(2, v) for k, v in segment.law_gains("mit-bias").items()})
    tentacle = tentacle._replace(controllers=tentacle.controllers._replace(gains=gains), laws=("mit-bias",) * 2)
    applied = transport.Config(transport.CONFIG_APPLIED, 100, 1.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0,
                               10.0)
    behaviour = {"write": "refuse"}
    queries = []

    def serve(query):
        frame = transport.decode(query.payload.to_bytes())
        queries.append(frame.body.op)
        if behaviour["write"] == "flaky" and queries.count(frame.body.op) == 1:
            if frame.body.op == transport.CONFIG_READ:
                query.reply_err("the segment did not answer (config refused, or the line is down)")
            return  # the first write is lost without a word
        if frame.body.op == transport.CONFIG_READ:
            query.reply(query.key_expr, transport.encode_config(1, 0, 0, applied))
        elif behaviour["write"] == "refuse":
            query.reply_err("config not applied: the test says no")
        elif behaviour["write"] in ("other", "flaky"):
            query.reply(query.key_expr, transport.encode_config(1, 0, 0, frame.body._replace(
                op=transport.CONFIG_APPLIED, **({"gamma_bias": 1.0} if behaviour["write"] == "other" else {}))))

    queryable = session.declare_queryable(transport.segment_key(NAME, 1, "config"), serve)
    try:
        bias = f"{segment.law_gains('mit-bias')['gamma_bias']:g}"
        with pytest.raises(DeployError, match=rf"segment 1 refused its law 'mit-bias' \(gamma [\d.]+, gamma_bias {bias}, "
                                              r".*\): config not applied: the test says no"):
            write_laws(session, NAME, tentacle, [1], 2.0)
        behaviour["write"] = "other"
        with pytest.raises(DeployError, match="segment 1 answered its law 'mit-bias' with other settings: "
                                              f"gamma_bias = 1, not {bias}"):
            write_laws(session, NAME, tentacle, [1], 2.0)
        behaviour["write"] = "silent"
        with pytest.raises(DeployError, match="segment 1 refused its law 'mit-bias' .*: no reply within 0.5 s"):
            write_laws(session, NAME, tentacle, [1], 0.5)
        with pytest.raises(DeployError, match="segment 0 did not report its settings .*: no reply within 0.5 s"):
            write_laws(session, NAME, tentacle, [0, 1], 0.5)  # nobody serves segment 0's config
        behaviour["write"], queries[:] = "flaky", []
        got = write_laws(session, NAME, tentacle, [1], 2.0)[1]
        assert got.op == transport.CONFIG_APPLIED and np.float32(got.gamma_bias) == np.float32(bias)
        assert queries == [transport.CONFIG_READ] * 2 + [transport.CONFIG_WRITE] * 2
    finally:
        queryable.undeclare()
