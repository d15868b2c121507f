"""The coordinator's planned feedforwards on real zenoh with a real segment node process: the
``inverse`` table and the ``two-channel`` (u_c, u_ff) table with a non-default adaptive law,
what goes on the wire row for row, and what the segment applies."""

import contextlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

import segment
import transport
from tentacle import plan_path, read_tentacle, resize
from tentacle.deploy import Coordinator
from tentacle.internal import stop_processes
from tests.helpers import free_endpoint, wait_until

pytestmark = pytest.mark.slow
NAME = "tentacle8"  # the shipped description's name: the keys the processes use


def spawn(args, log_path):
    out = open(log_path, "wb")
    proc = subprocess.Popen([sys.executable, "-m", "tentacle", *args], stdout=out, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    out.close()
    return proc


@contextlib.contextmanager
def driving(ep, tentacle, plan, frames, **kwargs):
    """A :class:`Coordinator` of ``tentacle`` on a session listening at ``ep``, started, each list
    of ``frames`` (``{channel: list}``) collecting segment 0's decoded frames of that channel;
    yields ``(session, coordinator, drive)``, ``drive()`` starting its 30 s run in a thread. On
    exit the run is stopped and joined, and everything is closed."""
    stop = threading.Event()
    with zenoh.open(transport.session_config(listen=[ep])) as session:
        coordinator = Coordinator(tentacle, plan, name=NAME, **kwargs)
        watch = [session.declare_subscriber(transport.segment_key(NAME, 0, channel),
                                            lambda s, out=out: out.append(transport.decode(s.payload.to_bytes())))
                 for channel, out in frames.items()]
        coordinator.start(session)
        driver = threading.Thread(target=coordinator.run, args=(stop, 30.0))
        try:
            yield session, coordinator, driver.start
        finally:
            stop.set()
            if driver.is_alive():
                driver.join(30.0)
            for w in watch:
                w.undeclare()
            coordinator.close()


def described_law(tentacle) -> dict:
    """Segment 0's law in ``tentacle``: gamma and the adaptive gains, as float32 values."""
    return {"gamma": float(np.float32(tentacle.controllers.gamma[0])),
            **{k: float(np.float32(v[0])) for k, v in tentacle.controllers.gains._asdict().items()}}


def test_a_coordinator_on_the_inverse_feedforward_sends_the_sims_table(tmp_path):
    """``feedforward="inverse"``: what goes on the wire is row for row the table ``tentacle sim``
    plans (:func:`tentacle.plan_feedforward`), and the segment applies it (its telemetry's u_c);
    with x_d setpoints it is refused by name, before anything is opened."""
    import tentacle as tentacle_lib

    ep = free_endpoint()
    tentacle = resize(read_tentacle(None), 1, 0)
    plan, _, _ = plan_path(tentacle, "knob", 30.0, 0)
    with pytest.raises(segment.ParameterError, match="feedforward 'inverse' sends u_c"):
        Coordinator(tentacle, plan, name=NAME, mode="x_d", feedforward="inverse")
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    table = tentacle_lib.plan_feedforward(tentacle.controllers.model, tentacle_lib.model_geometry(tentacle),
                                          tentacle.plants, plan.x_d, 10, dt, feedforward="inverse")
    procs = [spawn(["segment", "--ids", "0", "--resize", "1", "--connect", ep], tmp_path / "node-0.log")]
    sent = []
    try:
        with driving(ep, tentacle, plan, {"setpoint": sent}, feedforward="inverse") as (_, coordinator, drive):
            np.testing.assert_array_equal(coordinator.feedforward_table, table)
            assert coordinator.wait_for_segments(1, 90.0), (tmp_path / "node-0.log").read_text()
            drive()
            assert wait_until(lambda: len(sent) >= 50, 60.0)
            applied = lambda: np.float32(coordinator.links[0].u_c) in table[:, 0]  # noqa: E731
            assert wait_until(applied, 10.0), coordinator.links[0].u_c
    finally:
        stop_processes(procs)
    column, row = np.asarray(table[:, 0], np.float32), 0
    for value in (frame.body.value for frame in sent):  # the table's rows in order (updates may skip), none invented
        ahead = np.flatnonzero(column[row:] == value)
        assert ahead.size, f"sent {value!r}: no row of the table from row {row} on"
        row += int(ahead[0])
    assert row >= 40, row


def _law_tentacle(law: str, n: int = 1, **overrides):
    """The shipped description resized to ``n`` segments, every segment on ``law`` (as a
    description's ``controller = { law = ... }`` gives it)."""
    tentacle = resize(read_tentacle(None), n, 0)
    gains = segment.check_gains({k: np.full(n, v) for k, v in segment.law_gains(law, **overrides).items()
                                 if k in segment.AdaptiveGains._fields})
    return tentacle._replace(controllers=tentacle.controllers._replace(gains=gains), laws=(law,) * n)


def test_a_two_channel_coordinator_writes_the_law_and_sends_u_c_and_u_ff_that_the_segment_applies(tmp_path):
    """``feedforward="two-channel"`` and a non-default law (``sigma``, with a normalization): the
    coordinator writes the law to a real node process at start (the node reads it back as sent),
    puts on the wire row for row the (u_c, u_ff) table of :func:`tentacle.plan_channels`, and the
    node applies both: each telemetry duty is ``(u_c theta + 50) + u_ff`` in float32 for a u_ff of
    the table, in the table's order."""
    import tentacle as tentacle_lib

    ep = free_endpoint()
    tentacle = _law_tentacle("sigma", sigma=0.5, normalization=2.0)
    plan, _, _ = plan_path(tentacle, "knob", 30.0, 0)
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    u_c, u_ff = tentacle_lib.plan_channels(tentacle.controllers.model, tentacle_lib.model_geometry(tentacle),
                                           tentacle.plants, plan.x_d, 10, dt, feedforward="two-channel")
    assert np.abs(u_ff).max() > 0.5  # a second channel that does something
    procs = [spawn(["segment", "--ids", "0", "--resize", "1", "--connect", ep], tmp_path / "node-0.log")]
    sent, telemetry = [], []
    key = transport.segment_key(NAME, 0, "config")
    try:
        with driving(ep, tentacle, plan, {"setpoint": sent, "telemetry": telemetry},
                     feedforward="two-channel") as (session, coordinator, drive):
            np.testing.assert_array_equal(coordinator.feedforward_table, u_c)
            np.testing.assert_array_equal(coordinator.feedforward_u_ff, u_ff)
            assert coordinator.wait_for_segments(1, 90.0), (tmp_path / "node-0.log").read_text()
            before = transport.decode(next(iter(session.get(key, timeout=5.0))).ok.payload.to_bytes()).body
            assert before.sigma == 0.0  # the node's own description: the MIT rule
            applied = coordinator.write_laws()
            law = described_law(tentacle)
            now = transport.decode(next(iter(session.get(key, timeout=5.0))).ok.payload.to_bytes()).body
            for got in (applied[0], now):
                assert {k: getattr(got, k) for k in law} == law
                assert got._replace(**{k: getattr(before, k) for k in law}, op=before.op) == before  # law only
            drive()
            assert wait_until(lambda: len(sent) >= 50, 60.0)
    finally:
        stop_processes(procs)
    row = 0
    for frame in sent:  # the table's rows in order (updates may skip), both channels of one row, none invented
        ahead = np.flatnonzero((u_c[row:, 0] == frame.body.value) & (u_ff[row:, 0] == frame.body.u_ff))
        assert ahead.size, f"sent ({frame.body.value!r}, {frame.body.u_ff!r}): no row of the table from row {row} on"
        row += int(ahead[0])
    assert row >= 40, row
    f32 = np.float32
    running = [f.body for f in telemetry if not f.body.flags & (transport.FLAG_SAFE | transport.FLAG_WATCHDOG_TRIPPED)]
    row, checked = 0, 0
    for batch in running[1:]:  # (the first running batch may begin with ticks before the first setpoint)
        for s in batch.samples:
            if not 20.0 < s["duty"] < 80.0:
                continue  # clipped: it says nothing of u_ff
            base = f32(f32(f32(s["u_c"]) * f32(s["theta"])) + f32(50.0))
            ahead = np.flatnonzero(f32(base + (f32(0.0) + u_ff[row:, 0])) == f32(s["duty"]))
            assert ahead.size, f"duty {s['duty']!r} at u_c {s['u_c']!r}: no u_ff of the table from row {row} on"
            row += int(ahead[0])
            checked += 1
    assert checked >= 300 and row >= 40, (checked, row)


def test_a_segment_that_joins_again_gets_its_law_before_its_setpoints(tmp_path):
    """A node SIGKILLed mid-run and started again boots on its own description's law (the MIT
    rule); the coordinator holds it until its law is written again (acknowledged), then drives
    it: no setpoint goes to it in between, and the node then runs the described law."""
    import os
    import signal

    ep = free_endpoint()
    tentacle = _law_tentacle("sigma", sigma=0.5, normalization=2.0)
    plan, _, _ = plan_path(tentacle, "knob", 30.0, 0)
    node = ["segment", "--ids", "0", "--resize", "1", "--connect", ep]
    procs = [spawn(node, tmp_path / "node-0.log")]
    sent = []
    key = transport.segment_key(NAME, 0, "config")
    try:
        with driving(ep, tentacle, plan, {"setpoint": sent}) as (session, coordinator, drive):
            assert coordinator.wait_for_segments(1, 90.0), (tmp_path / "node-0.log").read_text()
            coordinator.write_laws()
            drive()
            assert wait_until(lambda: len(sent) >= 20, 60.0)
            os.kill(procs[0].pid, signal.SIGKILL)
            procs[0].wait()
            assert wait_until(lambda: not coordinator.links[0].present, 10.0)
            killed_ns = time.monotonic_ns()
            procs.append(spawn(node, tmp_path / "node-0-again.log"))
            assert wait_until(lambda: coordinator.laws.rewrites.get(0) == 1, 90.0), \
                (tmp_path / "node-0-again.log").read_text()
            assert wait_until(lambda: sum(f.stamp_ns > killed_ns for f in sent) >= 20, 30.0)
            now = transport.decode(next(iter(session.get(key, timeout=5.0))).ok.payload.to_bytes()).body
    finally:
        stop_processes(procs)
    law = described_law(tentacle)
    assert {k: getattr(now, k) for k in law} == law  # the restarted node runs the described law
    after = [f.stamp_ns for f in sent if f.stamp_ns > killed_ns]
    assert min(after) > coordinator.laws.written_ns[0]  # and was sent nothing before it was written
    row = coordinator.summary()[0]
    assert row["joins"] == 2 and row["law_rewrites"] == 1 and row["law_rewrites_failed"] == 0


def test_a_two_channel_coordinator_with_a_payload_gain_corrects_u_ff_by_its_estimate(tmp_path):
    """A description with ``payload_gain_per_s`` (two-channel): the coordinator's observer takes
    every scored telemetry sample, and every setpoint it sends is the table's row (u_c as
    planned) with u_ff moved by ``dm_hat s`` of that row: the estimates the frames imply move
    (the lone segment's plant is not the plan's model), stay within the bounds, and the last one
    is the observer's final estimate."""
    import tentacle as tentacle_lib

    ep = free_endpoint()
    tentacle = _law_tentacle("mit-bias")._replace(feedforward="two-channel", payload_gain_per_s=4.0)
    plan, _, _ = plan_path(tentacle, "knob", 30.0, 0)
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    u_c, u_ff = tentacle_lib.plan_channels(tentacle.controllers.model, tentacle_lib.model_geometry(tentacle),
                                           tentacle.plants, plan.x_d, 10, dt, feedforward="two-channel")
    s = np.asarray(tentacle_lib.payload_adaptation(tentacle, plan.x_d, 10, dt).sensitivity, float)[:, 0]
    procs = [spawn(["segment", "--ids", "0", "--resize", "1", "--connect", ep], tmp_path / "node-0.log")]
    sent = []
    try:
        with driving(ep, tentacle, plan, {"setpoint": sent}) as (session, coordinator, drive):
            assert coordinator.payload is not None
            assert coordinator.wait_for_segments(1, 90.0), (tmp_path / "node-0.log").read_text()
            coordinator.write_laws()
            drive()
            assert wait_until(lambda: len(sent) >= 150, 60.0)
            observer = coordinator.payload
    finally:
        stop_processes(procs)
    assert observer.samples >= 1000 and observer.samples == coordinator.links[0].samples
    assert np.isfinite(observer.estimate_kg) and observer.estimate_kg != 0.0
    row, implied = 0, []
    for frame in sent:
        ahead = np.flatnonzero(u_c[row:, 0] == frame.body.value)
        assert ahead.size, f"sent u_c {frame.body.value!r}: no row of the table from row {row} on"
        row += int(ahead[0])
        if abs(s[row]) > 0.2:  # where the correction is large enough to read back
            implied.append((frame.stamp_ns, (frame.body.u_ff - float(u_ff[row, 0])) / s[row]))
    values = np.array([v for _, v in implied])
    assert values.size >= 30 and np.ptp(values) > 1e-3  # a live correction, not the table
    low, high = -tentacle.tip_payload_kg, 100.0 - tentacle.tip_payload_kg
    assert np.all((values > low - 1e-4) & (values < high)), values
    assert values[-1] == pytest.approx(observer.estimate_kg, abs=0.005)
