"""The serial bridge: a firmware segment on a UART, seen on zenoh as any segment node is.

A segment MCU speaks the wire format (``docs/protocol.md``) in COBS frames on its UART. The
bridge, on the host at the other end of the line, maps them onto the segment's keys:

* ``.../setpoint`` (subscribed) -> the frame, as it is, down the line;
* frames up the line: telemetry -> ``.../telemetry``; config replies -> the pending query;
* ``.../config`` (a queryable) -> a config frame down, the MCU's reply back (or an error after
  1 s: an MCU answers at its next tick, but a loaded host may hold the bridge up for longer);
* ``.../alive``: declared while the line carries valid frames, undeclared after 200 ms of
  silence (a frame counts when the bridge reads it), so a pulled cable looks to the
  coordinator like a segment that left, and its return like one that rejoined. The MCU's own
  watchdog takes it to its safe state meanwhile.

The line is modelled at ``baud`` (10 bits a byte): a frame is handed on only once it would have
finished crossing a real UART, in each direction, so a pty behaves like the wire it stands for.
A port that fails or disappears is closed and reopened every 100 ms.
"""

from __future__ import annotations

import heapq
import os
import threading
import time

import zenoh

from segment.embedded import FrameSplitter, cobs_decode, cobs_encode

from . import _keys, _wire

#: Silence on the line [s] after which the segment counts as gone.
LINK_TIMEOUT_S = 0.2
REOPEN_S = 0.1
#: How long [s] a config query waits for the MCU's reply.
CONFIG_REPLY_S = 1.0


def check_serial_port(port) -> str:
    """``port`` if it is a serial line now (a character device that is a terminal: a UART, a
    USB adapter, a pty); ``OSError``/``ValueError`` naming it otherwise. A bridge reopens a
    line that goes away, so one that was never there (a typo, ``/dev/null``) would otherwise
    be retried for ever without a word."""
    path = str(port)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)  # OSError: the file and the reason
    try:
        if not os.isatty(fd):
            raise ValueError(f"{path}: not a serial line (not a terminal device)")
    finally:
        os.close(fd)
    return path


class _Line:
    """One direction of a UART at ``baud``: when each frame has finished crossing it."""

    def __init__(self, baud: float):
        self.byte_s = 10.0 / float(baud)
        self.free_at = 0.0

    def done_at(self, n_bytes: int, now: float) -> float:
        self.free_at = max(now, self.free_at) + n_bytes * self.byte_s
        return self.free_at


class SerialBridge:
    """Bridge segment ``segment_id`` of tentacle ``name`` on the serial port ``port``."""

    #: How long [s] a config query waits for the MCU's reply (:data:`CONFIG_REPLY_S`).
    config_reply_s = CONFIG_REPLY_S

    def __init__(self, port: str, name: str, segment_id: int, baud: float = 1_000_000):
        if not float(baud) > 0:
            raise ValueError(f"baud must be > 0, got {baud!r}")
        self.port_path = str(port)
        self.name = name
        self.segment_id = int(segment_id)
        self.baud = float(baud)
        self.down, self.up = _Line(baud), _Line(baud)
        self._fd = None
        self._serial = None
        self._next_open = 0.0
        # The longest frame up the line: a full telemetry batch, COBS-encoded.
        longest = _wire.HEADER.size + 16 + 24 * _wire.MAX_TELEMETRY_SAMPLES + _wire.CRC.size
        self._splitter = FrameSplitter(longest + longest // 254 + 1)
        self._last_telemetry_seq = None
        self._outgoing: list = []  # (ready time, order, bytes)
        self._incoming: list = []
        self._order = 0
        self._lock = threading.Lock()
        self._config_waiters: dict[int, tuple] = {}
        self._config_seq = 0
        self.telemetry_decoder = _wire.Decoder(_wire.TELEMETRY, self.segment_id, sequenced=False)
        self.counts = {"down_frames": 0, "up_frames": 0, "bad_frames": 0, "port_errors": 0, "reopened": 0}
        self.link_up = False
        self.last_rx = 0.0
        self.pulled_until = 0.0

    # -- the port ---------------------------------------------------------------------------
    def _open(self, now: float) -> None:
        if self._fd is not None or now < self._next_open or now < self.pulled_until:
            return
        import serial

        try:
            self._serial = serial.Serial(self.port_path, baudrate=int(self.baud), timeout=0, exclusive=True)
            self._fd = self._serial.fileno()
            os.set_blocking(self._fd, False)
            self.counts["reopened"] += 1
        except (OSError, serial.SerialException):
            self._serial = None
            self._next_open = now + REOPEN_S

    def _close(self, now: float) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except OSError:
                pass
        self._serial, self._fd = None, None
        self._next_open = now + REOPEN_S

    def pull_cable(self, seconds: float) -> None:
        """Unplug the line for ``seconds`` (tests, and the docs' recipe for a cable test)."""
        with self._lock:
            self.pulled_until = time.monotonic() + float(seconds)
            self._close(time.monotonic())

    # -- zenoh side -------------------------------------------------------------------------
    def _on_setpoint(self, sample) -> None:
        self._send(sample.payload.to_bytes())

    def _send(self, frame: bytes) -> None:
        data = b"\x00" + cobs_encode(frame) + b"\x00"
        with self._lock:
            ready = self.down.done_at(len(data), time.monotonic())
            self._order += 1
            heapq.heappush(self._outgoing, (ready, self._order, data))

    def _on_config(self, query) -> None:
        payload = query.payload
        data = b"" if payload is None else payload.to_bytes()
        if not data:
            data = _wire.config_read_request(self.segment_id)
        if _wire.Decoder(_wire.CONFIG, self.segment_id, sequenced=False).feed(data) is None:
            query.reply_err("rejected config frame")
            return
        with self._lock:
            self._config_seq += 1
            seq = self._config_seq
            # Answered from the bridge's loop (the reply, or an error once the wait is over): a
            # callback that waited here would hold zenoh's thread, and every other line's setpoints.
            self._config_waiters[seq] = (query, time.monotonic() + self.config_reply_s)
        header = bytearray(data[:-4])
        header[8:12] = seq.to_bytes(4, "little")  # the MCU answers with the query's seq
        self._send(_wire.reseal(bytes(header)))

    def _answer(self, seq: int, frame_bytes: bytes | None = None) -> None:
        with self._lock:
            query, _ = self._config_waiters.pop(seq, (None, None))
        if query is None:
            return  # a late reply, its query already answered
        if frame_bytes is not None:
            query.reply(query.key_expr, frame_bytes)
        else:
            query.reply_err("the segment did not answer (config refused, or the line is down)")
        query.drop()  # the querier's get ends now, not when the query is garbage-collected

    def _expire_config(self, now: float) -> None:
        with self._lock:
            late = [seq for seq, (_, deadline) in self._config_waiters.items() if deadline <= now]
        for seq in late:
            self._answer(seq)

    # -- the loop ---------------------------------------------------------------------------
    def _write_due(self, now: float) -> None:
        while self._outgoing and self._outgoing[0][0] <= now:
            _, _, data = heapq.heappop(self._outgoing)
            if self._fd is None:
                continue  # the line is down: the frame is lost, as on a real cable
            try:
                os.write(self._fd, data)
                self.counts["down_frames"] += 1
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self.counts["port_errors"] += 1
                self._close(now)

    def _read(self, now: float) -> None:
        with self._lock:
            fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            with self._lock:
                self.counts["port_errors"] += 1
                self._close(now)
            return
        for encoded in self._splitter.feed(data):
            ready = self.up.done_at(len(encoded) + 1, now)
            try:
                frame_bytes = cobs_decode(encoded)
                frame = _wire.decode(frame_bytes)
            except ValueError:
                self.counts["bad_frames"] += 1
                continue
            if frame.segment_id != self.segment_id:
                self.counts["bad_frames"] += 1
                continue
            # Heard when read, not when its modelled crossing ends: a bridge that was itself held
            # up (a loaded host) then finds the frames the line carried meanwhile, and must not
            # take its own stall for the segment's silence.
            self.last_rx = now
            self._order += 1
            heapq.heappush(self._incoming, (ready, self._order, frame_bytes, frame))

    def _deliver_due(self, now: float, telemetry) -> None:
        while self._incoming and self._incoming[0][0] <= now:
            _, _, frame_bytes, frame = heapq.heappop(self._incoming)
            if frame.type == _wire.TELEMETRY:
                last, self._last_telemetry_seq = self._last_telemetry_seq, frame.seq
                if last is not None and not _wire.seq_newer(frame.seq, last) and self._token is not None:
                    # The MCU restarted behind a live line: leave and rejoin, so that the
                    # coordinator re-syncs it instead of taking its new numbering for replays.
                    self._token.undeclare()
                    self._token = None
                    self.counts["restarts"] = self.counts.get("restarts", 0) + 1
            self.counts["up_frames"] += 1
            if frame.type == _wire.TELEMETRY:
                telemetry.put(frame_bytes)
            elif frame.type == _wire.CONFIG:
                self._answer(frame.seq, frame_bytes)

    def start(self, session: zenoh.Session) -> None:
        """Declare the segment's keys on ``session`` (its token follows the line, in :meth:`step`)."""
        key = lambda channel: _keys.segment_key(self.name, self.segment_id, channel)
        self._session, self._alive_key, self._token = session, key("alive"), None
        self._telemetry = session.declare_publisher(key("telemetry"), congestion_control=zenoh.CongestionControl.BLOCK,
                                                    priority=zenoh.Priority.REAL_TIME)
        self._declared = [session.declare_subscriber(key("setpoint"), self._on_setpoint),
                          session.declare_queryable(key("config"), self._on_config), self._telemetry]

    def step(self, now: float) -> None:
        """Move what is due across the line, both ways, and follow the line with the token."""
        with self._lock:
            self._open(now)
            self._write_due(now)
        self._read(now)
        self._deliver_due(now, self._telemetry)
        self._expire_config(now)
        alive = self.last_rx > 0 and now - self.last_rx < LINK_TIMEOUT_S
        if alive and self._token is None:
            self._token = self._session.liveliness().declare_token(self._alive_key)
        elif not alive and self._token is not None:
            self._token.undeclare()
            self._token = None
        self.link_up = alive

    def close(self) -> dict:
        for seq in list(self._config_waiters):
            self._answer(seq)
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared = []
        with self._lock:
            self._close(time.monotonic())
        return dict(self.counts)


def run_bridges(bridges, session: zenoh.Session, stop: threading.Event, poll_s: float = 0.0005) -> list:
    """Run ``bridges`` on ``session`` in this thread until ``stop`` (one loop for all of them:
    one Python thread polling many lines costs less than a thread per line)."""
    for b in bridges:
        b.start(session)
    try:
        while not stop.is_set():
            now = time.monotonic()
            for b in bridges:
                b.step(now)
            time.sleep(poll_s)
    finally:
        counts = [b.close() for b in bridges]
    return counts
