"""``tentacle record``: every segment's telemetry into a rerun recording, in its own process.

It subscribes to the telemetry the coordinator receives; rerun's logging calls hold the GIL
at times for longer than the segments' watchdog, which in the coordinator's process would stall
its 100 Hz loop past it (:mod:`tentacle.deploy._coordinator`).
"""

from __future__ import annotations

import threading
import time

import zenoh

import transport

from ._trace_writer import FLUSH_S, log

#: How often the recorder looks for the segments it waits for [s] (then every ``FLUSH_S``).
READY_POLL_S = 0.02
#: What the recorder logs (then " N segments") once it receives every expected segment's telemetry.
RECORDER_READY = "receiving telemetry from all"


def record_telemetry(session: zenoh.Session, name: str, dt: float, rrd_path, stop: threading.Event,
                     duration_s: float | None = None, expect_segments: int | None = None) -> int:
    """``tentacle record``: every segment's telemetry into a rerun recording until ``stop``
    (or ``duration_s``); returns the number of frames recorded. Run it in its own process.

    With ``expect_segments``, it logs "receiving telemetry from all N segments" once frames
    of that many segments have come: a declared subscriber is not yet a subscription the
    nodes know of (a peer reaches them only once it has connected to each), and a caller
    that waits for this line records the run from its first tick.

    The recording is made only with the first frame (:class:`tentacle.viz.TelemetryRecorder`
    writes ``<rrd_path>.part`` and renames it to ``rrd_path`` when it closes): a recorder that
    receives nothing leaves ``rrd_path`` as it was."""
    from ..viz import TelemetryRecorder

    decoder = transport.Decoder(transport.TELEMETRY, sequenced=False)
    recorder = None
    frames = 0
    seen = set()
    end = None if duration_s is None else time.monotonic() + duration_s
    sub = session.declare_subscriber(transport.all_segments(name, "telemetry"), zenoh.handlers.FifoChannel(1 << 16))
    log(f"recording the telemetry of {name!r} into {rrd_path}")
    waiting = expect_segments is not None

    def drain() -> None:
        nonlocal frames, recorder
        while (sample := sub.try_recv()) is not None:
            frame = decoder.feed(sample.payload.to_bytes())
            if frame is not None:
                if recorder is None:
                    recorder = TelemetryRecorder(rrd_path, dt)
                recorder.log(frame.segment_id, frame.body.first_tick, frame.body.samples)
                frames += 1
                seen.add(frame.segment_id)

    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            time.sleep(READY_POLL_S if waiting else FLUSH_S)  # the first frames are looked for sooner
            drain()
            if waiting and len(seen) >= expect_segments:
                log(f"{RECORDER_READY} {expect_segments} segments")
                waiting = False
            if recorder is not None:
                recorder.flush()
        drain()  # what came since the last flush: up to FLUSH_S of every segment's telemetry
    finally:
        sub.undeclare()
        if recorder is not None:
            recorder.close()
    return frames
