"""The firmware's ARM image on an emulated board: the netduinoplus2 segment image under QEMU.

The board boots and ticks at 1 kHz of emulated time; reject vectors and fuzzed frames sent over
its UART, or through its receive path on the ARM build, change nothing but the diagnostics
counters; and in the loop (QEMU boards on ptys behind serial bridges, the Python coordinator)
the boards track as perfect-timing plants fed the same setpoints do, answer config writes and
reads, trip their watchdog when the coordinator stops, leave and rejoin with the cable, and
``tentacle demo --sil qemu`` reports them as it reports Python nodes. Timings are the emulated
clock's (ticks); the host's clock bounds only hangs. The images themselves (build, bit-identical
replays, the tick's cost): tests/test_firmware_arm.py.

Without qemu-system-arm or the ARM toolchain the module skips with the line that says what to
install; with ``TENTACLE_REQUIRE_QEMU=1`` (CI, ``.ci/run``) it fails instead.
"""

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

import segment
import segment.embedded
import segment.firmware as fw
import sims
import transport
from segment.firmware import wire
from tentacle import plan_path, read_tentacle, resize
from tentacle.deploy import Coordinator, hosted_params, start_bridges, start_qemu_segments, wait_for_boards
from tentacle.internal import stop_processes
from tests.helpers import fuzz_frames, wait_until

MISSING = fw.missing_tools()
if MISSING and os.environ.get("TENTACLE_REQUIRE_QEMU") == "1":
    raise RuntimeError(MISSING)  # CI installs the tools: a skip there would hide the board
pytestmark = [pytest.mark.slow, pytest.mark.skipif(MISSING is not None, reason=str(MISSING))]


# -- a board on a pty, read and written directly ---------------------------------------------------------------------

class Line:
    """The host end of a board's UART: COBS frames in and out, decoded with transport."""

    def __init__(self, port):
        import serial

        self.serial = serial.Serial(port, 1_000_000, timeout=0, exclusive=True)
        self.splitter = segment.embedded.FrameSplitter(65536)
        self.frames = []  # (host time [s], transport.Frame)

    def send(self, frames) -> None:
        data = b"".join(b"\0" + wire.cobs_encode(f) + b"\0" for f in frames)
        os.set_blocking(self.serial.fileno(), True)
        try:
            self.serial.write(data)
        finally:
            os.set_blocking(self.serial.fileno(), False)

    def poll(self) -> list:
        try:
            data = os.read(self.serial.fileno(), 65536)
        except BlockingIOError:
            data = b""
        now, new = time.monotonic(), []
        for encoded in self.splitter.feed(data):
            try:
                new.append((now, transport.decode(segment.embedded.cobs_decode(encoded))))
            except ValueError:
                pass  # the tail of a frame cut when the line opened
        self.frames += new
        return new

    def wait_for(self, predicate, timeout: float):
        """The first frame (new or seen) for which ``predicate(frame)`` holds, polling the line."""
        end = time.monotonic() + timeout
        while True:
            hit = next((f for _, f in reversed(self.frames) if predicate(f)), None)
            if hit is not None or time.monotonic() > end:
                return hit
            self.poll()
            time.sleep(0.002)


@pytest.fixture
def board(tmp_path):
    """Boot one segment board (segment 3, u_c mode, the paper's settings, 60 s watchdog); yields
    ``(process, Line, log path)``, stops QEMU by its PID afterwards."""
    log = tmp_path / "board.log"
    words = fw.board_words({"segment": 3, "watchdog_ticks": 60000})
    proc, port = fw.boot_segment(fw.build_image("segment"), words, log)
    try:
        line = Line(port)
        try:
            yield proc, line, log
        finally:
            line.serial.close()
    finally:
        assert stop_processes([proc]) == [0], log.read_text()


def test_the_board_boots_and_ticks_at_1_khz_of_emulated_time(board):
    """Batches of 10 consecutive ticks, each stamped when its last tick has run on the board's
    clock of 1 ms a tick (emulated time: how fast they come is the host's to say)."""
    proc, line, log = board
    batches = lambda: [f for _, f in line.frames if f.type == transport.TELEMETRY]
    assert wait_until(lambda: line.poll() is None or len(batches()) >= 100, 60.0), log.read_text()
    telemetry = batches()
    ticks = np.array([f.body.first_tick for f in telemetry])
    assert len(telemetry) >= 100 and np.all(np.diff(ticks) == 10) and all(len(f.body.samples) == 10 for f in telemetry)
    assert all(f.stamp_ns == (f.body.first_tick + 10) * 1_000_000 for f in telemetry)
    body = telemetry[-1].body
    assert body.flags & transport.FLAG_SAFE and body.last_setpoint_seq == 0  # waiting: no setpoint yet
    diag = line.wait_for(lambda f: f.type == transport.DIAGNOSTICS, 30.0)
    assert diag is not None and diag.body.state == 0 and len(diag.body.rejected) == fw.N_COUNTERS
    assert "seg_board: segment 3 on USART1, u_c mode" in log.read_text()


# -- the receive path: reject vectors and fuzzed frames leave the state as it was ------------------------------------

def _vectors():
    for line in Path(transport.__file__).with_name("vectors.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, expect, hex_frame = line.split()[:3]
            yield name, expect, bytes.fromhex(hex_frame)


class BoardModel:
    """What the board's receive path (boards/seg_app.c) does with each frame, on the host build of
    the same codec: the splitter's cap, then the config or the setpoint receiver."""

    CAP = 258  # SEG_COBS_MAX_ENCODED(SEG_APP_RX_FRAME)

    def __init__(self, segment_id: int):
        self.setpoints = wire.Rx(transport.SETPOINT, segment_id, transport.MODE_UC, sequenced=True)
        self.config = wire.Rx(transport.CONFIG, segment_id, 0, sequenced=False)

    def verdict(self, frame: bytes) -> str:
        if len(wire.cobs_encode(frame)) > self.CAP:
            return "overflow"
        rx = self.config if len(frame) >= 4 and frame[3] == transport.CONFIG else self.setpoints
        return rx.feed(frame)

    def counters(self, overflows: int) -> list:
        c = self.setpoints.state.counters.rejected, self.config.state.counters.rejected
        return [*c[0], *c[1], 0, overflows, 0, 0, 0, 0]


#: Fuzzed frames sent over the emulated UART (QEMU's STM32 USART takes one byte per round trip of
#: its I/O thread, some 20 KB/s here: 10 000 frames would take 40 s); all 10 000 go through the
#: board's receive path on the ARM build in the next test. TENTACLE_UART_FUZZ_FRAMES raises it.
UART_FUZZ_FRAMES = int(os.environ.get("TENTACLE_UART_FUZZ_FRAMES", "1000"))


def _rejected_frames(count: int, seed: int = 11, long_ones: int = 20) -> list:
    """``count`` fuzzed frames (the wire tests' generator) that the board rejects: those it would
    accept left out, and all but ``long_ones`` of those longer than its 256-byte receive buffer."""
    frames, longer = [], 0
    for frame in fuzz_frames(seed, 2 * count + 100):
        verdict = BoardModel(3).verdict(frame)  # a fresh receiver: nothing is ever accepted
        if verdict == "ok" or (verdict == "overflow" and longer >= long_ones):
            continue
        longer += verdict == "overflow"
        frames.append(frame)
        if len(frames) == count:
            return frames
    raise AssertionError(f"the generator gave fewer than {count} rejected frames")


def _reject_vectors() -> list:
    vectors = [frame for name, expect, frame in _vectors() if expect != "ok"]
    assert len(vectors) == 22 and all(BoardModel(3).verdict(f) not in ("ok", "overflow") for f in vectors)
    return vectors


def _expected(frames) -> tuple:
    """The board's counters after ``frames`` (in order), and the set of verdicts."""
    model = BoardModel(3)
    verdicts = [model.verdict(f) for f in frames]
    assert "ok" not in verdicts
    return model.counters(verdicts.count("overflow")), set(verdicts)


def test_reject_vectors_and_fuzzed_frames_over_the_uart_change_nothing_but_the_counters(board):
    """The 22 reject vectors and UART_FUZZ_FRAMES fuzzed frames go down the UART; the diagnostics
    counters then hold, reason by reason, what the host build of the codec says of each, and the
    board still waits with its boot settings."""
    proc, line, log = board
    assert line.wait_for(lambda f: f.type == transport.TELEMETRY, 60.0) is not None, log.read_text()
    frames = _reject_vectors() + _rejected_frames(UART_FUZZ_FRAMES)
    expected, verdicts = _expected(frames)
    assert len(verdicts) >= 10  # every kind of rejection is exercised
    sender = threading.Thread(target=line.send, args=(frames,))
    sender.start()
    try:
        diag = line.wait_for(lambda f: f.type == transport.DIAGNOSTICS and sum(f.body.rejected) >= sum(expected),
                             60.0 + len(frames) / 10.0)  # a hang's bound: some 5 s unloaded
    finally:
        sender.join(120.0)
    assert diag is not None, (log.read_text(), [f.body.rejected for _, f in line.frames if f.type == 4][-1:])
    assert list(diag.body.rejected) == expected, (list(diag.body.rejected), expected)
    assert diag.body.applied_setpoints == 0 and diag.body.state == 0 and diag.body.watchdog_trips == 0
    # still waiting, theta where it started, the boot settings: nothing but the counters changed
    line.send([transport.config_read_request(3, seq=7)])
    reply = line.wait_for(lambda f: f.type == transport.CONFIG and f.seq == 7, 30.0)
    boot = (0.0, 4000.0, 460.0, 100.0, 0.05, 30.0, 20.0, 80.0, 0.0, 10.0)  # gamma .. theta_max, as float32
    assert reply is not None
    assert reply.body == transport.Config(transport.CONFIG_APPLIED, 60000, *(float(np.float32(v)) for v in boot))
    last = line.wait_for(lambda f: f.type == transport.TELEMETRY, 30.0).body
    assert last.last_setpoint_seq == 0 and np.all(last.samples["theta"] == 1.0) and np.all(last.samples["x_m"] == 0.0)


def test_ten_thousand_fuzzed_frames_through_the_boards_receive_path_on_arm():
    """All 10 000 fuzzed frames and the 22 vectors through the ARM build of everything after the
    USART data register (the interrupt's splitter and frame queue, the tick's decoders): the
    counters say why each was rejected, and nothing was applied, tripped or answered."""
    frames = _reject_vectors() + _rejected_frames(10_000)
    expected, verdicts = _expected(frames)
    assert len(verdicts) >= 10
    result = fw.feed_frames(frames, 3)
    assert result["counters"] == expected
    assert result["applied"] == result["ever_set"] == result["trips"] == result["answers"] == 0


# -- in the loop: QEMU boards behind serial bridges, the Python coordinator ------------------------------------------

@contextlib.contextmanager
def _in_the_loop(out_dir, watchdog_ms: float, segments: int = 2):
    """Fresh QEMU boards behind bridges on a session the coordinator uses, all on loopback, each
    answering a config read; yields ``(tentacle, session, bridges, telemetry)``, ``telemetry[i]``
    the frames of segment ``i`` as they come; stops QEMU by its PIDs afterwards."""
    tentacle = resize(read_tentacle(None), segments, 0)
    out_dir.mkdir(parents=True, exist_ok=True)
    procs, ports = start_qemu_segments(tentacle, out_dir, watchdog_ms)
    stop = threading.Event()
    telemetry = {i: [] for i in range(segments)}
    try:
        with zenoh.open(transport.session_config(listen=["tcp/127.0.0.1:0"])) as session:
            subs = [session.declare_subscriber(transport.segment_key(tentacle.name, i, "telemetry"),
                                               lambda s, i=i: telemetry[i].append(transport.decode(s.payload.to_bytes())))
                    for i in range(segments)]
            bridges, thread = start_bridges(session, tentacle.name, ports, stop)
            try:
                assert wait_for_boards(session, tentacle.name, range(segments), 60.0)
                yield tentacle, session, bridges, telemetry
            finally:
                stop.set()
                thread.join(10)
                for sub in subs:
                    sub.undeclare()
    finally:
        codes = stop_processes(procs)
    assert codes == [0] * segments, [p.read_text() for p in sorted(out_dir.glob("firmware-*.log"))]


def _drive(tentacle, session, seconds: float, during=None) -> Coordinator:
    """The coordinator drives the knob for ``seconds`` (``during(coordinator, stop)`` runs
    meanwhile, and may end it early with ``stop``), then stops: no setpoint after it returns."""
    plan, _, _ = plan_path(tentacle, "knob", seconds + 2.0, 0)
    coordinator = Coordinator(tentacle, plan)
    coordinator.start(session)
    stop = threading.Event()
    driver = threading.Thread(target=coordinator.run, args=(stop, seconds))
    try:
        assert coordinator.wait_for_segments(len(tentacle.lengths_m), 60.0)
        driver.start()
        if during is not None:
            during(coordinator, stop)
        driver.join(seconds + 120.0)
    finally:
        stop.set()
        if driver.ident is not None:
            driver.join(10)
        coordinator.close()
    return coordinator


def _samples(frames) -> tuple:
    """A board's telemetry as one run: ``(first tick, samples)``; every batch since the first seen."""
    bodies = [f.body for f in frames]
    first = np.array([b.first_tick for b in bodies])
    assert np.all(np.diff(first) == [len(b.samples) for b in bodies[:-1]]), "telemetry lost"
    return bodies[0].first_tick, np.concatenate([b.samples for b in bodies])


def test_the_arm_segments_track_as_perfect_timing_plants_fed_their_setpoints_do(tmp_path):
    """Driven over a 1 Mbaud line, each board's RMS of x - x_m is that of the same plant
    simulated with perfect timing (the host SIL's plant: no drift, no sensor noise) and fed, tick
    for tick, the u_c the board applied (late setpoints, on a loaded host, change both alike):
    within the host SIL's 0.4 deg, and tick by tick within float rounding."""
    with _in_the_loop(tmp_path, 1000.0) as (tentacle, session, _, telemetry):  # tracking, not the watchdog
        coordinator = _drive(tentacle, session, 3.0)
        time.sleep(0.5)  # the last batches
    assert coordinator.updates + coordinator.skipped_updates == 300
    assert all(row["watchdog_trips"] == 0 and row["setpoints_sent"] > 0 for row in coordinator.summary())
    runs = [_samples(telemetry[i]) for i in (0, 1)]
    assert all(telemetry[i][0].body.last_setpoint_seq == 0 for i in (0, 1))  # seen from before the first setpoint
    ticks = max(first + len(s) for first, s in runs)
    u_c = np.zeros((ticks, 2), np.float32)  # waiting: u_c = 0, duty at the centre, as the MIT rule gives
    for i, (first, s) in enumerate(runs):
        u_c[first:first + len(s), i] = s["u_c"]
    plants, ctrl = hosted_params(tentacle, [0, 1])
    plants = plants._replace(noise_std_rad=0.0 * plants.noise_std_rad, drift_gain=np.ones_like(plants.drift_gain))
    ref = sims.rollout(segment.mrac(), ctrl, plants, sims.samples(u_c, 0.001), ticks / 1000.0, full_rate=True)
    for i, (first, s) in enumerate(runs):
        x, x_m = (np.asarray(a)[i, first:first + len(s)] for a in (ref.x, ref.x_m))
        k = np.argmax(s["u_c"] != 0.0)  # driven from this tick on
        rms = lambda a, b, k=k: float(np.degrees(np.sqrt(np.mean((a[k:] - b[k:]) ** 2))))
        board, perfect = rms(s["x"], s["x_m"]), rms(x, x_m)
        assert abs(board - perfect) < 0.4, (i, board, perfect)
        # the same loop: float32 rounding on two machines apart (JAX's plant and MRAC, the board's), some 0.05 deg
        assert np.degrees(np.abs(s["x"] - x).max()) < 0.25 and np.degrees(np.abs(s["x_m"] - x_m).max()) < 0.25


def test_a_config_write_and_read_round_trip_through_the_bridge(tmp_path):
    with _in_the_loop(tmp_path, 100.0) as (tentacle, session, _, _):
        key = transport.segment_key(tentacle.name, 1, "config")
        new = transport.Config(transport.CONFIG_WRITE, 250, 0.5, 4000.0, 460.0, 100.0, 0.05, 25.0, 22.0, 78.0, 0.0, 5.0,
                               **segment.law_gains("combined", gamma_lyapunov=0.25, bias_limit=7.5))  # every gain

        def ask(payload):
            for _ in range(5):  # the bridge answers an error while the line is busy; ask again
                replies = [r for r in session.get(key, payload=payload, timeout=5.0) if r.ok is not None]
                if replies:
                    return transport.decode(replies[0].ok.payload.to_bytes()).body
                time.sleep(0.05)
            return None

        applied = ask(transport.encode_config(1, 0, 0, new))
        as_sent = new._replace(op=transport.CONFIG_APPLIED,
                               **{f: float(np.float32(getattr(new, f))) for f in transport.CONFIG_FLOATS})
        assert applied == as_sent
        assert ask(transport.config_read_request(1)) == applied
        # a write the controller refuses (duty_min above the 50 % centre) gets no answer and changes nothing
        assert ask(transport.encode_config(1, 0, 0, new._replace(duty_min=55.0, sigma=0.0))) is None
        assert ask(transport.config_read_request(1)) == applied


def test_the_boards_apply_the_coordinators_law_and_its_u_ff(tmp_path):
    """A two-channel coordinator with the ``sigma`` law: the boards (booted on the MIT rule)
    answer its law write through the bridge with the law as sent, and each telemetry duty is
    ``(u_c theta + 50) + u_ff`` in float32 for a u_ff of the table, in the table's order: the
    ARM build decodes u_ff and the core adds it past the reference model."""
    with _in_the_loop(tmp_path, 1000.0) as (booted, session, _, telemetry):
        gains = segment.check_gains({k: np.full(2, v) for k, v in segment.law_gains("sigma", sigma=0.5).items()})
        tentacle = booted._replace(controllers=booted.controllers._replace(gains=gains), laws=("sigma",) * 2)
        plan, _, _ = plan_path(tentacle, "knob", 4.0, 0)
        coordinator = Coordinator(tentacle, plan, feedforward="two-channel")
        coordinator.start(session)
        try:
            assert coordinator.wait_for_segments(2, 60.0)
            applied = coordinator.write_laws(10.0)
            assert all(applied[i].sigma == np.float32(0.5) and applied[i].bias_limit == 6.0 for i in (0, 1))
            coordinator.run(threading.Event(), 2.0)
        finally:
            coordinator.close()
        time.sleep(0.3)  # the last batches
    u_ff, f32 = coordinator.feedforward_u_ff, np.float32
    for i in (0, 1):
        running = [f.body for f in telemetry[i]
                   if not f.body.flags & (transport.FLAG_SAFE | transport.FLAG_WATCHDOG_TRIPPED)]
        row = checked = 0
        for batch in running[1:]:
            for s in batch.samples:
                if not 20.0 < s["duty"] < 80.0:
                    continue
                base = f32(f32(f32(s["u_c"]) * f32(s["theta"])) + f32(50.0))
                ahead = np.flatnonzero(f32(base + (f32(0.0) + u_ff[row:, i])) == f32(s["duty"]))
                assert ahead.size, f"board {i}: duty {s['duty']!r} at u_c {s['u_c']!r}: no u_ff from row {row} on"
                row += int(ahead[0])
                checked += 1
        assert checked >= 300 and row >= 40 and np.abs(u_ff[:row, i]).max() > 0.1, (i, checked, row)


def _tripped(frames) -> list:
    """The batches whose ticks include a watchdog trip."""
    return [f.body for f in frames if f.body.flags & transport.FLAG_WATCHDOG_TRIPPED]


def test_stopping_the_coordinator_trips_each_watchdog_within_its_time_and_20_ms_of_the_emulated_clock(tmp_path):
    """After the coordinator's last setpoint each board's watchdog trips (a generous host timeout
    only catches a hang) into the safe state, valves at 50 % and theta frozen, within W + 20 ms
    of the last setpoint it applied on its emulated clock (the host parity tests' rule: at the
    tick W + 1 after it), and nothing is applied after."""
    watchdog_ms = 100
    with _in_the_loop(tmp_path, watchdog_ms) as (tentacle, session, _, telemetry):
        _drive(tentacle, session, 1.5)

        def final_trip(i):  # the trip after the last setpoint (a loaded host may delay one past W before), and 50 ticks
            last, trips = telemetry[i][-1].body, _tripped(telemetry[i])
            return trips and trips[-1].last_setpoint_seq == last.last_setpoint_seq \
                and last.first_tick > trips[-1].first_tick + 50

        assert wait_until(lambda: final_trip(0) and final_trip(1), 60.0)
    for i in (0, 1):
        trip = _tripped(telemetry[i])[-1]
        first, s = _samples(telemetry[i])
        safe = np.flatnonzero(s["duty"] != 50.0)[-1] + 1  # the valves at 50 % from this tick on
        trip_tick = first + safe
        assert trip.flags & transport.FLAG_SAFE and trip.first_tick <= trip_tick < trip.first_tick + len(trip.samples)
        assert watchdog_ms < trip_tick - trip.applied_tick <= watchdog_ms + 20, (trip_tick, trip.applied_tick)
        assert trip_tick - trip.applied_tick == watchdog_ms + 1
        assert np.all(s["theta"][safe:] == s["theta"][safe - 1]) and trip.last_setpoint_seq > 0
        after = [f.body for f in telemetry[i] if f.body.first_tick >= trip.first_tick]
        assert all(b.last_setpoint_seq == trip.last_setpoint_seq and b.flags & transport.FLAG_SAFE for b in after)


def test_closing_the_pty_marks_the_segment_gone_and_reopening_it_rejoins(tmp_path):
    """Pulling the cable of board 0 for 0.5 s: its bridge withdraws it, its watchdog trips on the
    board meanwhile, and plugged back it rejoins in that safe state and is driven again; board 1
    never leaves."""
    watchdog_ms = 100
    with _in_the_loop(tmp_path, watchdog_ms) as (tentacle, session, bridges, telemetry):
        frames = telemetry[0]

        def pull_and_plug(coordinator, stop):
            link = coordinator.links[0]
            assert wait_until(lambda: len(frames) > 50 and not frames[-1].body.flags & transport.FLAG_SAFE, 60.0)
            before = len(frames)
            bridges[0].pull_cable(0.5)
            assert wait_until(lambda: not link.present, 10.0)
            assert wait_until(lambda: link.present and link.joins == 2, 60.0)
            gap = lambda: next((f.body for f, g in zip(frames[before:], frames[before - 1:])
                                if f.body.first_tick > g.body.first_tick + 10), None)
            assert wait_until(lambda: gap() is not None, 60.0)
            back = gap()  # the first batch back: the safe state the watchdog put it in, on the board's clock
            assert back.flags & transport.FLAG_SAFE and back.first_tick - back.applied_tick > watchdog_ms
            assert wait_until(lambda: not frames[-1].body.flags & transport.FLAG_SAFE, 60.0)  # driven again
            assert frames[-1].body.last_setpoint_seq > back.last_setpoint_seq
            assert coordinator.links[1].joins == 1 and coordinator.links[1].present
            stop.set()

        _drive(tentacle, session, 120.0, pull_and_plug)


def test_demo_sil_qemu_reports_per_segment_tracking_and_link_statistics(tmp_path):
    """``tentacle demo --sil qemu --segments 4 --json``: four emulated boards behind a ``tentacle
    bridge`` process, the report Python nodes give (its rows and link figures), every QEMU stopped
    with status 0."""
    out = tmp_path / "qemu"
    result = subprocess.run([sys.executable, "-m", "tentacle", "demo", "--sil", "qemu", "--segments", "4",
                             "--duration", "2", "--watchdog-ms", "1000", "--trajectory", "knob", "--no-rrd",
                             "--out", str(out), "--json"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["sil"] is True and report["firmware"] == "qemu" and not report["interrupted"]
    link = report["link"]
    assert link["node_exit_codes"] == [0] * 4 and link["coordinator_updates"] + link["skipped_updates"] == 200
    assert {"telemetry_age_p50_ms", "telemetry_frames", "lost_telemetry", "sent_setpoints", "watchdog_trips",
            "rejected_frames"} <= set(link)
    assert 0.0 < link["telemetry_age_p50_ms"] < 60_000.0  # stamped on the host's clock, not since boot
    assert [row["segment"] for row in report["segments"]] == [0, 1, 2, 3]
    for row in report["segments"]:
        assert row["joins"] >= 1 and row["setpoints_sent"] > 0 and row["telemetry_frames"] > 0
        assert row["watchdog_trips"] == 0 and np.isfinite(row["model_rms_deg"]) and np.isfinite(row["rms_deg"])
    assert (out / "bridge.log").exists() and len(list(out.glob("firmware-*.log"))) == 4
    assert segment.read_trace(out / "trace.csv").t.size > 1000
