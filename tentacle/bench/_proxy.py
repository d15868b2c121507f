"""A TCP relay on 127.0.0.1 between one segment node and the coordinator, for ``bench chaos``:
it drops and restores that link, and corrupts a fraction of the frames that cross it.

zenoh's TCP link frames its stream as batches, each behind a little-endian u16 length; the
relay forwards whole batches, and finds the tentacle frames inside a batch by their magic
and a CRC that checks (``docs/protocol.md``). A corrupted frame has one bit flipped, after
the zenoh framing, so zenoh delivers it and the receiver's decoder must refuse it.
"""

from __future__ import annotations

import random
import socket
import struct
import threading
import time
import zlib

import transport

#: A frame's first bytes: the magic and the wire version (``docs/protocol.md``).
FRAME_HEAD = b"TN" + bytes([transport.VERSION])
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
#: The frame types the relay may corrupt: setpoints (to the node) and telemetry (to the coordinator).
CORRUPTIBLE = (transport.SETPOINT, transport.TELEMETRY)


def tentacle_frames(batch) -> list:
    """``(offset, length, type, segment id, seq)`` of every tentacle frame in a zenoh batch
    (a frame: the magic and version, a payload length that fits, and its CRC-32 correct)."""
    frames, start, head = [], 0, FRAME_HEAD
    while True:
        i = batch.find(head, start)
        if i < 0 or i + 24 > len(batch):
            return frames
        length = 20 + _U16.unpack_from(batch, i + 6)[0]
        if i + length + 4 <= len(batch) and zlib.crc32(batch[i:i + length]) == _U32.unpack_from(batch, i + length)[0]:
            frames.append((i, length + 4, batch[i + 3], _U16.unpack_from(batch, i + 4)[0],
                           _U32.unpack_from(batch, i + 8)[0]))
            start = i + length + 4
        else:
            start = i + 1


class LinkProxy:
    """Listens on a free port of 127.0.0.1 and relays each connection to ``upstream_port``.

    :meth:`drop` closes every relayed connection and refuses new ones until :meth:`restore`;
    with :attr:`corrupt_fraction` > 0 that fraction of the setpoint and telemetry frames
    crossing it get one bit flipped (chosen by a ``random.Random(seed)``), each recorded in
    :attr:`corrupted` as ``(monotonic ns, direction, type, segment id, seq)`` (direction
    ``"to_node"`` or ``"to_coordinator"``). :attr:`frames` counts the frames seen per
    ``(direction, type)``. :meth:`close` ends it.
    """

    def __init__(self, upstream_port: int, seed: int = 0):
        self.upstream_port = int(upstream_port)
        self.corrupt_fraction = 0.0
        self.corrupted: list = []
        self.frames: dict = {}
        self.connections = 0
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._pairs: set = set()
        self._up = True
        self._closed = False
        self._listener = socket.socket()
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind(("127.0.0.1", 0))
        self._listener.listen(16)
        self._listener.settimeout(0.1)
        self.port = self._listener.getsockname()[1]
        self._thread = threading.Thread(target=self._accept, name=f"proxy-{self.port}", daemon=True)
        self._thread.start()

    @property
    def endpoint(self) -> str:
        """The zenoh endpoint a node connects to: ``tcp/127.0.0.1:<port>``."""
        return f"tcp/127.0.0.1:{self.port}"

    def drop(self) -> None:
        """Close every relayed connection now and refuse new ones."""
        self._up = False
        self._close_all()

    def restore(self) -> None:
        """Relay new connections again."""
        self._up = True

    def close(self) -> None:
        self._closed = True
        self._up = False
        self._close_all()
        self._thread.join(2.0)
        self._listener.close()

    def _close_all(self) -> None:
        with self._lock:
            pairs, self._pairs = list(self._pairs), set()
        for pair in pairs:
            for s in pair:
                _shut(s)

    def _accept(self) -> None:
        while not self._closed:
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if not self._up:
                _shut(conn)
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=1.0)
            except OSError:  # the coordinator is down: the node retries
                _shut(conn)
                continue
            conn.settimeout(None)
            upstream.settimeout(None)
            for s in (conn, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            pair = (conn, upstream)
            with self._lock:
                self._pairs.add(pair)
                self.connections += 1
            for src, dst, direction in ((conn, upstream, "to_coordinator"), (upstream, conn, "to_node")):
                threading.Thread(target=self._pump, args=(src, dst, direction, pair), daemon=True).start()

    def _pump(self, src, dst, direction: str, pair) -> None:
        buf = bytearray()
        try:
            while True:
                data = src.recv(1 << 16)
                if not data:
                    break
                buf += data
                out = bytearray()
                while len(buf) >= 2:
                    n = _U16.unpack_from(buf, 0)[0]
                    if len(buf) < 2 + n:
                        break
                    batch = buf[2:2 + n]
                    self._inspect(batch, direction)
                    out += buf[:2] + batch
                    del buf[:2 + n]
                if out:
                    dst.sendall(out)
        except OSError:
            pass
        finally:
            with self._lock:
                self._pairs.discard(pair)
            for s in pair:
                _shut(s)

    def _inspect(self, batch: bytearray, direction: str) -> None:
        for offset, length, kind, sid, seq in tentacle_frames(batch):
            with self._lock:
                self.frames[(direction, kind)] = self.frames.get((direction, kind), 0) + 1
                corrupt = kind in CORRUPTIBLE and self.corrupt_fraction > 0 and \
                    self._rng.random() < self.corrupt_fraction
                if corrupt:
                    batch[offset + self._rng.randrange(length)] ^= 1 << self._rng.randrange(8)
                    self.corrupted.append((time.monotonic_ns(), direction, kind, sid, seq))


def _shut(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    s.close()
