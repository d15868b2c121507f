"""``tentacle record``: every segment's telemetry into a rerun recording, in its own process.

It subscribes to the telemetry the coordinator receives; rerun's logging calls hold the GIL
for 100-200 ms at times, which in the coordinator's process stalled its 100 Hz loop past the
segments' watchdog (:mod:`tentacle._coordinator`).
"""

from __future__ import annotations

import threading
import time

import zenoh

import transport

from ._coordinator import FLUSH_S, log


def record_telemetry(session: zenoh.Session, name: str, dt: float, rrd_path, stop: threading.Event,
                     duration_s: float | None = None) -> int:
    """``tentacle record``: every segment's telemetry into a rerun recording until ``stop``
    (or ``duration_s``); returns the number of frames recorded. Run it in its own process."""
    from ._rerun import TelemetryRecorder

    decoder = transport.Decoder(transport.TELEMETRY, sequenced=False)
    recorder = TelemetryRecorder(rrd_path, dt)
    frames = 0
    end = None if duration_s is None else time.monotonic() + duration_s
    sub = session.declare_subscriber(transport.all_segments(name, "telemetry"), zenoh.handlers.FifoChannel(1 << 16))
    log(f"recording the telemetry of {name!r} into {rrd_path}")
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            time.sleep(FLUSH_S)
            while (sample := sub.try_recv()) is not None:
                frame = decoder.feed(sample.payload.to_bytes())
                if frame is not None:
                    recorder.log(frame.segment_id, frame.body.first_tick, frame.body.samples)
                    frames += 1
            recorder.flush()
    finally:
        sub.undeclare()
        recorder.close()
    return frames
