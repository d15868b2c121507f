"""The segment node: :class:`segment.embedded.EmbeddedLoop` at 1 kHz, on zenoh (``tentacle segment``).

One process hosts one or many segments (the loop is vectorized over them), each with its own
keys (:mod:`transport._keys`):

* ``.../setpoint``: subscribed; frames go through a :class:`transport.Decoder` (malformed,
  stale, replayed or foreign frames are dropped and counted) and are applied, the value and
  the second channel u_ff, at the next tick boundary.
* ``.../telemetry``: every ``1 / telemetry_hz`` the segment's batch of ticks (x, x_m, v_m,
  theta, u_c, duty), the last applied setpoint's seq and tick, and flags. The batches of
  different segments are staggered over the ticks, so no tick publishes them all.
* ``.../diagnostics``: once a second: ticks, missed ticks, lateness p50/p99/max, setpoint
  latency, watchdog trips, rejection counters, state.
* ``.../config``: a queryable. An empty query or a read frame answers the settings in
  force, the adaptive law's gains included; a write frame (a law's gains too) is validated
  (:func:`segment.controller_params`), applied at a tick boundary, and answered with what was
  applied (or an error saying why not).
* ``.../alive``: a liveliness token, and beside it ``.../role/<mode>/v<version>``
  (:func:`transport.role_key`, declared first) so that a coordinator of another setpoint
  mode or wire version names the mismatch when it finds the segment. The coordinator's
  token is watched and its coming and going logged; the watchdog, not the token, puts the
  segments in their safe state.

The watchdog runs on the wall clock as well as on the tick count
(:class:`segment.embedded.EmbeddedLoop` with ``wall_clock``): a node whose ticks fall behind
(a loaded machine) still puts its valves in the safe state within the timeout of the last
setpoint, plus the gap to the next tick that runs; each trip's delay in wall time is in
the stats (``watchdog_trip_delay_*``) beside the missed ticks.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import threading
import time

import jax
import numpy as np
import zenoh

import segment
import segment.embedded
import sims
import transport
from segment.internal import ParameterError

from .._description import Tentacle, read_tentacle
from ._errors import check_count, check_finite, check_output_file, check_seconds, check_watchdog_ms

#: Ticks between two diagnostics frames of a segment (1 s at 1 kHz).
DIAGNOSTICS_EVERY = 1000


def log(message: str) -> None:
    print(f"tentacle segment [{os.getpid()}]: {message}", file=sys.stderr, flush=True)


def hosted_params(tentacle: Tentacle, ids) -> tuple:
    """The plants and controllers of segments ``ids`` of a description, rows in that order."""
    ids = np.asarray(ids, int)
    if ids.size == 0 or np.any(ids < 0) or np.any(ids >= len(tentacle.lengths_m)):
        raise ValueError(f"segment ids must be in 0..{len(tentacle.lengths_m) - 1}, got {ids.tolist()}")
    if len(set(ids.tolist())) != ids.size:
        raise ValueError(f"segment ids repeat: {ids.tolist()}")

    def rows(tree):
        return jax.tree.map(lambda a: np.asarray(a)[ids] if np.ndim(a) else np.full(ids.size, a), tree)

    return rows(tentacle.plants), rows(tentacle.controllers)


def parse_ids(text: str) -> list:
    """``"0-3,7"`` -> ``[0, 1, 2, 3, 7]``: ids 0..65535, each range ascending, none twice;
    ``segment.ParameterError`` naming the part for anything else (``7-5`` would otherwise
    name no segment, and the node would host fewer than asked)."""
    ids = []
    for part in str(text).split(","):
        low, dash, high = part.strip().partition("-")
        if not low.isdigit() or (dash and not high.isdigit()):
            raise ParameterError("ids", f"ids must be a list like 0-3,7 (ids >= 0), got {text!r}")
        first, last = int(low), int(high or low)
        if last < first:
            raise ParameterError("ids", f"ids range {part.strip()!r} runs backwards (write {last}-{first})")
        if last > 0xFFFF:
            raise ParameterError("ids", f"ids must be in 0..65535 (the wire's u16), got {part.strip()!r}")
        ids.extend(range(first, last + 1))
    repeated = sorted({i for i in ids if ids.count(i) > 1}) if len(set(ids)) != len(ids) else []
    if repeated:
        raise ParameterError("ids", f"ids name segment{'s' if len(repeated) > 1 else ''} "
                                    f"{', '.join(map(str, repeated[:5]))} twice: {text!r}")
    return ids


class SegmentNode:
    """The hosted segments' loop, keys and counters; :meth:`run` until ``stop`` is set."""

    def __init__(self, tentacle_name: str, ids, plants, controllers, *, mode: str = "u_c",
                 watchdog_s: float = segment.embedded.DEFAULT_WATCHDOG_S, telemetry_hz: float = 100.0,
                 adapter=None, seed: int = 0, spin_s: float = 0.0, realtime: bool = False, cpu: int | None = None):
        self.name = tentacle_name
        self.ids = [int(i) for i in ids]
        dt = float(np.asarray(controllers.dt_s).reshape(-1)[0])
        self.adapter = adapter if adapter is not None else sims.SimulatedHardware(plants, dt, seed)
        if self.adapter.n_segments != len(self.ids):
            raise ValueError(f"the adapter drives {self.adapter.n_segments} segments, not {len(self.ids)}")
        self.loop = segment.embedded.EmbeddedLoop(controllers, self.adapter, mode, watchdog_s, wall_clock=True)
        self.wire_mode = transport.MODE_UC if mode == "u_c" else transport.MODE_XD
        if not float(telemetry_hz) > 0:
            raise ParameterError("telemetry_hz", f"telemetry_hz must be > 0, got {telemetry_hz!r}")
        self.every = max(1, int(round(1.0 / (telemetry_hz * dt))))
        if self.every > transport.MAX_TELEMETRY_SAMPLES:
            raise ParameterError("telemetry_hz", f"telemetry_hz = {telemetry_hz:g} batches more than "
                                                 f"{transport.MAX_TELEMETRY_SAMPLES} ticks")
        self.decoders = [transport.Decoder(transport.SETPOINT, sid, check=self._check_mode) for sid in self.ids]
        self.config_decoder = transport.Decoder(transport.CONFIG, sequenced=False)
        self.rejected_since_report = np.zeros(len(self.ids), bool)
        self.seq_gaps = np.zeros(len(self.ids), np.int64)
        self._ring = np.zeros((2 * self.every, len(segment.embedded.SAMPLE_FIELDS), len(self.ids)), np.float32)
        self._config_lock = threading.Lock()
        self._config_pending: dict = {}
        self.telemetry_seq = np.zeros(len(self.ids), np.int64)
        self.scheduler = None
        self.coordinator_present = False
        self._coordinator_seen = False  # once: a later appearance is a return, and is logged as one
        self.spin_s = float(spin_s)
        self.realtime = bool(realtime)
        if cpu is not None and not 0 <= cpu < (os.cpu_count() or 1):
            raise ParameterError("cpu", f"cpu must be a CPU number in 0..{(os.cpu_count() or 1) - 1}, got {cpu}")
        self.cpu = cpu
        if not 0.0 <= self.spin_s <= self.loop.dt:
            raise ParameterError("spin_s", f"spin_s must be in [0, {self.loop.dt:g}] s (one tick), got {self.spin_s:g}")

    # -- received frames (setpoints: the loop thread; config and liveliness: zenoh threads) --
    def on_setpoint(self, i: int, sample) -> None:
        decoder = self.decoders[i]
        last = decoder.last_seq.get(self.ids[i])
        frame = decoder.feed(sample.payload.to_bytes())
        if frame is None:
            self.rejected_since_report[i] = True
            return
        if last is not None:
            self.seq_gaps[i] += ((frame.seq - last) & 0xFFFFFFFF) - 1
        self.loop.offer_setpoint(i, frame.body.value, frame.seq, frame.stamp_ns, feedforward=frame.body.u_ff)

    def _check_mode(self, frame):
        if frame.body.mode != self.wire_mode:
            return "mode", (f"a {transport.SETPOINT_MODES[frame.body.mode]} setpoint on a "
                            f"{transport.SETPOINT_MODES[self.wire_mode]} segment")
        return None

    def on_config(self, i: int, query) -> None:
        try:
            payload = query.payload
            data = b"" if payload is None else payload.to_bytes()
            if data:
                frame = self.config_decoder.feed(data)
                if frame is None:
                    query.reply_err(f"rejected config frame: {self.config_decoder.last_error}")
                    return
                if frame.segment_id != self.ids[i]:
                    query.reply_err(f"config frame for segment {frame.segment_id} sent to segment {self.ids[i]}")
                    return
                if frame.body.op == transport.CONFIG_WRITE:
                    row = self._validated(i, frame.body)
                    done = threading.Event()
                    with self._config_lock:
                        self._config_pending[i] = (row, frame.body.watchdog_ms, done)
                    if not done.wait(1.0):
                        with self._config_lock:
                            if self._config_pending.get(i, (None, None, None))[2] is done:
                                del self._config_pending[i]  # never applied after we said it was not
                        if not done.is_set():
                            query.reply_err("the loop did not apply the config within 1 s")
                            return
            query.reply(query.key_expr, transport.encode_config(self.ids[i], 0, time.monotonic_ns(), self.config(i)))
        except ValueError as exc:
            query.reply_err(f"config not applied: {exc}")

    def _validated(self, i: int, c: transport.Config) -> segment.ControllerParams:
        """Segment ``i``'s new settings from ``c``, checked by the rules a description's controller
        table obeys too (:func:`segment.check_controller_config`: the frame's bounds, ordered
        bounds, the reference model stable at this tick), then as any controller params are."""
        dt = float(self.loop.params.dt_s[i])
        segment.check_controller_config({name: getattr(c, name) for name in transport.CONFIG_FLOATS}, dt)
        return segment.controller_params(gamma_si=c.gamma, a1m=c.a1m, a2m=c.a2m, bm=c.bm, hold_s=c.hold_s,
                                        uc_limit=c.uc_limit, duty_min=c.duty_min, duty_max=c.duty_max,
                                        theta_min=c.theta_min, theta_max=c.theta_max,
                                        theta_init=float(np.clip(1.0, c.theta_min, c.theta_max)),
                                        duty_center=float(self.loop.params.duty_center[i]),
                                        dt=float(self.loop.params.dt_s[i]),
                                        **{name: getattr(c, name) for name in transport.CONFIG_GAINS})

    def config(self, i: int) -> transport.Config:
        p = self.loop.params
        m = p.model
        return transport.Config(transport.CONFIG_APPLIED, int(round(self.loop.watchdog_ticks[i] * self.loop.dt * 1e3)),
                                *(float(np.asarray(a)[i]) for a in (p.gamma, m.a1m, m.a2m, m.bm, m.hold_s, m.uc_limit,
                                                                    p.duty_min, p.duty_max, p.theta_min, p.theta_max,
                                                                    *p.gains)))

    def _apply_config(self) -> None:
        with self._config_lock:
            pending, self._config_pending = self._config_pending, {}
        for i, (row, watchdog_ms, done) in pending.items():
            self.loop.set_params(_replace_row(self.loop.params, row, i))
            self.loop.watchdog_ticks[i] = max(1, int(round(watchdog_ms * 1e-3 / self.loop.dt)))
            done.set()

    def on_coordinator(self, sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive != self.coordinator_present:
            self.coordinator_present = alive
            returning, self._coordinator_seen = self._coordinator_seen, self._coordinator_seen or alive
            log("coordinator is back; resuming on its setpoints" if alive and returning
                else "coordinator present" if alive
                else f"coordinator gone; segments enter the safe state after {self.loop.watchdog_s * 1e3:g} ms "
                     "without setpoints and reconnect by themselves")

    # -- the loop ---------------------------------------------------------------------------
    def run(self, session: zenoh.Session, stop: threading.Event, duration_s: float | None = None) -> dict:
        key = lambda sid, channel: transport.segment_key(self.name, sid, channel)
        declared = []
        try:
            pubs, diag_pubs, subs = [], [], []
            for i, sid in enumerate(self.ids):
                # A channel, drained by the loop at each tick boundary, rather than a callback:
                # zenoh then queues setpoints without taking the GIL from the running tick.
                subs.append(session.declare_subscriber(key(sid, "setpoint"), zenoh.handlers.FifoChannel(64)))
                declared.append(session.declare_queryable(key(sid, "config"), lambda q, i=i: self.on_config(i, q)))
                # The role before the alive token: a coordinator that finds the segment knows its role.
                declared.append(session.liveliness().declare_token(
                    transport.role_key(self.name, sid, self.loop.mode, transport.VERSION)))
                declared.append(session.liveliness().declare_token(key(sid, "alive")))
                pubs.append(session.declare_publisher(key(sid, "telemetry"),
                                                      congestion_control=zenoh.CongestionControl.BLOCK,
                                                      priority=zenoh.Priority.REAL_TIME))
                diag_pubs.append(session.declare_publisher(key(sid, "diagnostics")))
            declared.extend(subs + pubs + diag_pubs)
            declared.append(session.liveliness().declare_subscriber(transport.coordinator_key(self.name),
                                                                    self.on_coordinator, history=True))
            log(f"running segments {self.ids} of {self.name!r} at {1.0 / self.loop.dt:g} Hz "
                f"(watchdog {self.loop.watchdog_s * 1e3:g} ms, telemetry every {self.every} ticks)")
            return self._loop(subs, pubs, diag_pubs, stop, duration_s)
        finally:
            self.adapter.safe_state()
            for entity in reversed(declared):
                entity.undeclare()

    def _loop(self, subs, pubs, diag_pubs, stop, duration_s) -> dict:
        segment.embedded.lower_timer_slack()
        if self.realtime:
            log(f"loop thread: {segment.embedded.request_realtime()}")
        if self.cpu is not None:
            os.sched_setaffinity(0, {self.cpu})
            log(f"loop thread pinned to CPU {self.cpu}")
        # zenoh's callbacks run on other threads and need the GIL: hand it back to the loop
        # within 0.2 ms instead of Python's default 5 ms, or a tick waits behind them.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(2e-4)
        try:
            with segment.embedded.collector_off():  # no collection in the middle of a tick
                self.scheduler = sched = segment.embedded.Scheduler(self.loop.dt, spin_s=self.spin_s)
                self.cpu_at_start = cpu_seconds()
                n = len(self.ids)
                timing = self._timing()
                end_tick = None if duration_s is None else int(round(duration_s / self.loop.dt))
                batch_flags = np.zeros(n, np.uint16)
                while not stop.is_set() and (end_tick is None or self.loop.tick_index < end_tick):
                    sched.wait()
                    for i, sub in enumerate(subs):
                        while (sample := sub.try_recv()) is not None:
                            self.on_setpoint(i, sample)
                    self._apply_config()
                    tick = self.loop.tick_index
                    sample, trips = self.loop.tick()
                    if trips.any():
                        self._log_trips(trips, tick)
                    self._ring[tick % self._ring.shape[0]] = sample
                    batch_flags |= np.where(trips, transport.FLAG_WATCHDOG_TRIPPED, 0).astype(np.uint16)
                    due = np.flatnonzero((tick - np.arange(n)) % self.every == self.every - 1)
                    if due.size:
                        self._publish(pubs, due, tick, batch_flags)
                    phase = tick % DIAGNOSTICS_EVERY
                    if phase == 0:
                        timing = self._timing()
                    if phase < n:  # spread over the ticks after it: no tick pays for every segment
                        diag_pubs[phase].put(transport.encode_diagnostics(self.ids[phase], 0, time.monotonic_ns(),
                                                                          self.diagnostics(phase, timing)))
        finally:
            sys.setswitchinterval(switch_interval)
        return self.stats()

    def _log_trips(self, trips, tick: int) -> None:
        now = time.monotonic_ns()
        for i in np.flatnonzero(trips):
            self.decoders[i].resync()  # a new coordinator may start its sequence anywhere
            ran = tick - int(self.loop.last_rx_tick[i])
            waited_ms = (now - int(self.loop.last_rx_ns[i])) / 1e6
            behind = f", {waited_ms - ran * self.loop.dt * 1e3:.0f} ms of ticks behind" \
                if waited_ms > (ran + 2) * self.loop.dt * 1e3 else ""
            log(f"segment {self.ids[i]}: watchdog tripped at tick {tick}, {waited_ms:.0f} ms after its last setpoint "
                f"(tick {self.loop.last_rx_tick[i]}; {ran} ticks run{behind}): safe state")

    def _publish(self, pubs, due, tick: int, batch_flags) -> None:
        first = max(0, tick - self.every + 1)
        rows = np.arange(first, tick + 1) % self._ring.shape[0]
        block = self._ring[rows]  # (K, fields, n)
        for i in due:
            # (K, fields) float32 rows are exactly the wire's sample layout.
            samples = np.ascontiguousarray(block[:, :, i]).view(transport.TELEMETRY_DTYPE).reshape(rows.size)
            flags = int(batch_flags[i])
            if self.loop.safe[i]:
                flags |= transport.FLAG_SAFE
            if self.loop.sensor_fault[i]:
                flags |= transport.FLAG_SENSOR_FAULT
                self.loop.sensor_fault[i] = False
            if self.rejected_since_report[i]:
                flags |= transport.FLAG_SETPOINT_REJECTED
                self.rejected_since_report[i] = False
            batch_flags[i] = 0
            self.telemetry_seq[i] += 1
            pubs[i].put(transport.encode_telemetry(self.ids[i], int(self.telemetry_seq[i]), time.monotonic_ns(), first,
                                                   flags, int(self.loop.last_seq[i]), int(self.loop.applied_tick[i]),
                                                   samples))

    def _timing(self) -> tuple:
        """Lateness p50, p99, max and setpoint latency p50, p99 [us] over the last second (once
        per diagnostics round for all hosted segments: a percentile costs more than a tick)."""
        late, lat, last = self.scheduler.lateness_ns, self.loop.latency_ns, DIAGNOSTICS_EVERY
        return late.summary_us((50, 99, 100), last) + lat.summary_us((50, 99), last)

    def diagnostics(self, i: int, timing: tuple) -> transport.Diagnostics:
        loop = self.loop
        state = (transport.STATE_WAITING if not loop.ever_set[i] else
                 transport.STATE_SAFE if loop.safe[i] else transport.STATE_RUNNING)
        return transport.Diagnostics(loop.tick_index, self.scheduler.missed, int(loop.trips[i]), int(loop.applied[i]),
                                     *timing, state, self.decoders[i].rejected_counts())

    def stats(self) -> dict:
        sched, loop = self.scheduler, self.loop
        rejected = transport.merge_counts(*(d.counts for d in self.decoders))
        late = sched.lateness_ns.summary_us((50, 99, 100)) if sched else (-1e3,) * 3  # one sort each
        latency = loop.latency_ns.summary_us((50, 99))
        trip_delay = loop.trip_delay_ns.summary_us((50, 99, 100))
        return {
            "segments": self.ids, "ticks": loop.tick_index, "missed_ticks": sched.missed if sched else 0,
            "lateness_p50_ms": late[0] / 1e3, "lateness_p99_ms": late[1] / 1e3, "lateness_max_ms": late[2] / 1e3,
            "setpoint_latency_p50_ms": latency[0] / 1e3, "setpoint_latency_p99_ms": latency[1] / 1e3,
            "applied_setpoints": loop.applied.tolist(), "accepted_setpoints": [d.accepted for d in self.decoders],
            "setpoint_seq_gaps": self.seq_gaps.tolist(), "watchdog_trips": loop.trips.tolist(),
            "rejected": rejected, "cpu_s": cpu_seconds() - getattr(self, "cpu_at_start", 0.0),
            # wall time from a setpoint's arrival to the trip it was the last before [ms]
            "watchdog_trip_delay_p50_ms": trip_delay[0] / 1e3, "watchdog_trip_delay_p99_ms": trip_delay[1] / 1e3,
            "watchdog_trip_delay_max_ms": trip_delay[2] / 1e3,
            "watchdog_trip_delays_ms": (loop.trip_delay_ns.window() / 1e6).tolist(),
            "watchdog_trip_ticks": loop.trip_ticks.window().tolist(),
        }


def keep_threads_off(cpu: int) -> None:
    """Move this process's threads, and those it starts from now on, off ``cpu``, for the loop
    thread to have it alone (:meth:`SegmentNode._loop` then pins itself there).

    zenoh's runtime threads are started when the session opens and inherit the mask of the
    thread that opens it; left free, the scheduler may run them on the loop's CPU, in the way
    of a loop thread that never sleeps (``--spin-us 1000``). Nothing is done on a one-CPU
    machine, or where Linux's per-thread affinity is not available.
    """
    if not hasattr(os, "sched_setaffinity") or not os.path.isdir("/proc/self/task"):
        return
    others = set(os.sched_getaffinity(0)) - {cpu}
    if not others:
        return
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), others)
        except OSError:  # a thread that ended meanwhile
            pass


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _replace_row(params, row, i: int):
    def put(all_rows, new):
        out = np.array(all_rows, np.float32, copy=True)
        out[i] = np.asarray(new, np.float32)
        return out

    return jax.tree.map(put, params, row)


def run_segment_node(tentacle_path, ids, zenoh_options: transport.ZenohOptions, *, tentacle_name: str | None = None,
                     mode: str = "u_c", watchdog_s: float = segment.embedded.DEFAULT_WATCHDOG_S,
                     telemetry_hz: float = 100.0, duration_s: float | None = None, stats_path=None, seed: int = 0,
                     serial_port: str | None = None, resize_to: int | None = None, spin_s: float = 0.0,
                     realtime: bool = False, cpu: int | None = None,
                     stop: threading.Event | None = None) -> dict:
    """``tentacle segment``: host segments ``ids`` of a description until stopped (``stop``,
    SIGINT or SIGTERM, or ``duration_s`` [s] of ticks); returns the node's stats.

    Every argument is checked, and the description read, before the serial port, the zenoh
    session or the stats file is touched; a node logged in (``zenoh_options.user``) as a user
    that does not cover ``ids`` (:func:`transport.check_segment_user`) is refused
    (``ParameterError`` of ``ids``). ``watchdog_s`` [s] is the setpoint timeout
    (:data:`tentacle.deploy.MIN_WATCHDOG_MS` .. :data:`tentacle.deploy.MAX_WATCHDOG_MS` ms);
    ``stats_path`` is written at exit (atomically: a killed node leaves the previous file as it was).
    """
    from segment.internal import atomic_path, check_seed

    from .._description import resize
    from ._demo import stop_on_signals

    ids = [int(i) for i in ids]
    check_watchdog_ms(float(watchdog_s) * 1e3, "watchdog_ms")
    if mode not in segment.embedded.MODES:
        raise ParameterError("mode", f"mode must be one of {sorted(segment.embedded.MODES)}, got {mode!r}")
    seed = check_seed(seed)
    if resize_to is not None:
        resize_to = check_count(resize_to, "resize_to")
    if stats_path is not None:
        check_output_file(stats_path, "stats_path")
    options = zenoh_options.check()
    if options.user is not None:  # (with another user the router's ACL drops the node's frames, silently)
        try:
            transport.check_segment_user(options.user, ids)
        except ValueError as exc:
            raise ParameterError("ids", f"ids: {exc}") from None
    tentacle = read_tentacle(tentacle_path)
    if resize_to is not None:
        tentacle = resize(tentacle, resize_to, seed)
    name = tentacle_name or tentacle.name
    transport.segment_key(name, 0, "alive")  # a name the keys can hold
    plants, controllers = hosted_params(tentacle, ids)
    dt = float(np.asarray(controllers.dt_s).reshape(-1)[0])
    if duration_s is not None:
        duration_s = check_seconds(duration_s, "duration_s", dt, (2**32 - 1) * dt)
    if not 0.0 < check_finite(telemetry_hz, "telemetry_hz") <= 1.0 / dt:
        raise ParameterError("telemetry_hz", f"telemetry_hz must be in (0, {1.0 / dt:g}] (one batch a tick at "
                                             f"most), got {telemetry_hz!r}")
    if serial_port is not None:
        transport.check_serial_port(serial_port)
    stop = stop if stop is not None else threading.Event()
    with stop_on_signals(stop):
        adapter = None if serial_port is None else segment.embedded.SerialHardware(serial_port, len(ids))
        node = None
        try:
            node = SegmentNode(name, ids, plants, controllers, mode=mode, watchdog_s=watchdog_s,
                               telemetry_hz=telemetry_hz, adapter=adapter, seed=seed, spin_s=spin_s,
                               realtime=realtime, cpu=cpu)
            if cpu is not None:
                keep_threads_off(cpu)
            with options.open() as session:
                stats = node.run(session, stop, duration_s)
        finally:
            owned = node.adapter if node is not None else adapter
            if owned is not None:
                owned.close()
    if stats_path is not None:
        with atomic_path(stats_path) as tmp:
            tmp.write_text(json.dumps(stats, indent=2) + "\n")
    log(f"stopped after {stats['ticks']} ticks: {stats['missed_ticks']} missed, lateness p99 "
        f"{stats['lateness_p99_ms']:.3f} ms, {sum(stats['watchdog_trips'])} watchdog trips")
    return stats

