"""What ``bench chaos`` sees of the run, beside the coordinator: every node's telemetry, straight
from the node, and every setpoint a coordinator sends, straight from the coordinator.

Both sessions run with zenoh's gossip off: a peer that gossips would tell a node whose link
is dropped where the coordinator listens, and the node would reconnect around the relay.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

import transport


def quiet_config(listen=(), connect=()) -> zenoh.Config:
    """:func:`transport.session_config` (loopback, no multicast scouting) with gossip off."""
    conf = transport.session_config(listen=listen, connect=connect)
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


class SegmentRecord:
    """One segment's telemetry as received here, per node incarnation (a node's ticks restart
    from 0: a batch whose first tick is below the last one's starts a new incarnation).

    * ``batches``: ``(received [ns], stamp [ns], first tick, count, flags, last setpoint seq,
      incarnation)`` per batch.
    * ``in_force``: ``(u_c as float32 bits, wall time [ns])`` at every tick whose u_c differs
      from the tick before (the tick's wall time: the batch's stamp less the ticks since).
    * ``trips``: ``(safe-state entry [ns], received [ns], last setpoint seq, incarnation)``
      of every batch flagged with a watchdog trip; the entry is the first tick from which the
      valves stay centred.
    * ``seq_gaps``: ``(received [ns], frames missing)`` of every telemetry sequence gap.
    """

    def __init__(self):
        self.batches: list = []
        self.in_force: list = []
        self.trips: list = []
        self.seq_gaps: list = []
        self.incarnation = -1
        self.last_tick = None
        self.last_seq = None
        self.last_u = None


class ChaosWatch:
    """A session listening on ``endpoint`` that every node also connects to (so it sees their
    telemetry whatever happens to the coordinator or to a node's link to it)."""

    def __init__(self, endpoint: str, tentacle_name: str, n_segments: int, dt_ns: int = 1_000_000,
                 duty_center: float = 50.0):
        self.dt_ns = int(dt_ns)
        self.duty_center = np.float32(duty_center)
        self.segments = [SegmentRecord() for _ in range(n_segments)]
        self.undecodable = 0
        self._lock = threading.Lock()
        self.session = zenoh.open(quiet_config(listen=[endpoint]))
        self._sub = self.session.declare_subscriber(transport.all_segments(tentacle_name, "telemetry"),
                                                    self._on_telemetry)

    def _on_telemetry(self, sample) -> None:
        now = time.monotonic_ns()
        try:
            frame = transport.decode(sample.payload.to_bytes())
        except transport.WireError:
            with self._lock:
                self.undecodable += 1
            return
        if not 0 <= frame.segment_id < len(self.segments):
            return
        tel = frame.body
        n = tel.samples.size
        rec = self.segments[frame.segment_id]
        with self._lock:
            if rec.last_tick is None or tel.first_tick < rec.last_tick:
                rec.incarnation += 1
                rec.last_seq = rec.last_u = None
            elif rec.last_seq is not None and frame.seq != rec.last_seq + 1:
                rec.seq_gaps.append((now, frame.seq - rec.last_seq - 1))
            rec.last_tick, rec.last_seq = tel.first_tick + n - 1, frame.seq
            rec.batches.append((now, frame.stamp_ns, tel.first_tick, n, tel.flags, tel.last_setpoint_seq,
                                rec.incarnation))
            tick_ns = frame.stamp_ns - (n - 1 - np.arange(n)) * self.dt_ns
            u = tel.samples["u_c"].view(np.uint32)
            changed = np.flatnonzero(np.diff(u, prepend=np.uint32(rec.last_u if rec.last_u is not None else ~u[0])))
            rec.in_force.extend(zip(u[changed].tolist(), tick_ns[changed].tolist()))
            rec.last_u = int(u[-1])
            if tel.flags & transport.FLAG_WATCHDOG_TRIPPED:
                off = np.flatnonzero(tel.samples["duty"] != self.duty_center)
                j = int(off[-1]) + 1 if off.size else 0
                rec.trips.append((int(tick_ns[min(j, n - 1)]), now, tel.last_setpoint_seq, rec.incarnation))

    def snapshot(self) -> list:
        """A copy of every :class:`SegmentRecord`'s lists, taken under the lock."""
        with self._lock:
            return [{"batches": list(r.batches), "in_force": list(r.in_force), "trips": list(r.trips),
                     "seq_gaps": list(r.seq_gaps)} for r in self.segments]

    def driven_since(self, segment_ids, t_ns: int) -> int | None:
        """When the last of ``segment_ids`` was first seen driven (a batch not in the safe
        state) in a batch received at or after ``t_ns`` [ns]; ``None`` until all have been."""
        latest = 0
        with self._lock:
            for sid in segment_ids:
                first = None
                for b in self.segments[sid].batches[::-1]:
                    if b[0] < t_ns:
                        break
                    if not b[4] & transport.FLAG_SAFE:
                        first = b[0]
                if first is None:
                    return None
                latest = max(latest, first)
        return latest

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


class SetpointWatch:
    """A session connected to one coordinator incarnation: every setpoint it sends, as
    ``(segment id, seq, value as float32 bits, sent [ns])``: the frame's own stamp, the
    coordinator's clock when it sent it (the same host's monotonic clock as ours)."""

    def __init__(self, endpoint: str, tentacle_name: str, incarnation: int):
        self.incarnation = incarnation
        self.sent: list = []
        self._lock = threading.Lock()
        self.session = zenoh.open(quiet_config(connect=[endpoint]))
        self._sub = self.session.declare_subscriber(transport.all_segments(tentacle_name, "setpoint"),
                                                    self._on_setpoint)

    def _on_setpoint(self, sample) -> None:
        try:
            frame = transport.decode(sample.payload.to_bytes())
        except transport.WireError:
            return
        value = int(np.float32(frame.body.value).view(np.uint32))
        with self._lock:
            self.sent.append((frame.segment_id, frame.seq, value, frame.stamp_ns))

    def records(self) -> list:
        with self._lock:
            return list(self.sent)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
