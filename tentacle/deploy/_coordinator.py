"""The coordinator: inverse-dynamic setpoints at 100 Hz for the segments it finds (``tentacle coordinator``).

* Discovery: a liveliness subscriber on ``tentacle/*/segment/*/alive``. A segment of this
  tentacle whose token goes (its process died: soon after a SIGKILL, when its socket closes)
  is marked gone at once and no longer driven; the others go on. One that comes back gets its
  law written (:class:`LawKeeper`), is re-synced from its first telemetry and driven again.
  Mismatched roles are named (:meth:`Coordinator.discovery`): a segment whose role token
  (:func:`transport.role_key`) says another setpoint mode or wire version, or whose
  telemetry is of another version, fails the run at once (:class:`DeployError`); segments of
  other tentacles, and ids beyond the description, are said when the wait times out. A
  segment without a role token (a firmware segment behind a bridge) whose diagnostics count
  our setpoints rejected for their mode fails the run once it has been driven for
  :data:`MODE_CHECK_S`.
* The law, per segment and update c (10 ms): eq. (9)-(10) aiming the segment's reference
  model at ``x_d[c + 1]`` one horizon ahead, on a mirror of that model
  (:func:`segment.reference_model_step`, the segment's own function) re-synced from the
  newest telemetry: the mirror starts from the reported ``x_m, v_m`` at the last reported
  tick and runs forward, with the u_c the segment is applying, to the tick the new
  setpoint will be applied at. So a late, lost or duplicated setpoint, a watchdog trip or a
  restarted segment never lets the mirror drift from the segment.
* Telemetry goes to disk in the trace schema through a :class:`TraceWriter`
  (:mod:`tentacle.deploy._trace_writer`); a gap (lost telemetry) or a restart starts a new
  experiment, so every series is uniformly sampled.
* Rerun streaming is a separate process (:func:`tentacle.deploy._record.record_telemetry`, ``tentacle record``) that
  subscribes to the same telemetry: rerun's logging calls hold the GIL at times for longer
  than the segments' watchdog, which in this process would stall the 100 Hz loop past it.
"""

from __future__ import annotations

import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import zenoh

import segment
import segment.embedded
import transport

from .._description import Tentacle
from .._description_checks import check_feedforward
from .._payload import payload_observer
from ._errors import DeployError
from ._errors import id_ranges as _ids
from ._laws import LAW_REPLY_S, LawKeeper, planned_channels, write_laws
from ._link import (
    HISTORY_TICKS,
    MAX_PROPAGATION_TICKS,
    VERSION_EVIDENCE,
    SegmentLink,
    _crc_holds,
    _mirror_update,
    _MirrorInputs,
    summary_row,
)
from ._trace_writer import TraceWriter, log

#: Skipped updates in a row that are logged (50 ms at 100 Hz); fewer are only counted.
SKIPPED_UPDATES_LOGGED = 5
#: Driving time [s] after which a segment that applied none of our setpoints, and whose
#: diagnostics (1 Hz) count setpoints rejected for their mode, fails the run.
MODE_CHECK_S = 2.5


class Coordinator:
    """Drives the segments of ``tentacle`` along ``plan`` (a :class:`tentacle._plan.Plan`).

    Attach it to an open session with :meth:`start`, wait for the segments, write their laws
    (:meth:`write_laws`), then call :meth:`run` (blocking, until the plan ends, ``duration_s``
    passes or ``stop`` is set) and :meth:`close`.
    """

    def __init__(self, tentacle: Tentacle, plan, *, name: str | None = None, trace_path=None, mode: str = "u_c",
                 replace_trace: bool = False, feedforward: str | None = None):
        if mode not in segment.embedded.MODES:
            raise segment.ParameterError("setpoint_mode", f"setpoint_mode must be one of "
                                                          f"{sorted(segment.embedded.MODES)}, got {mode!r}")
        self.feedforward = check_feedforward(tentacle.feedforward if feedforward is None else feedforward, mode)
        self.tentacle = tentacle
        self.name = name or tentacle.name
        self.plan = plan
        self.mode = mode
        self.wire_mode = transport.MODE_UC if mode == "u_c" else transport.MODE_XD
        s = len(tentacle.lengths_m)
        self.links = [SegmentLink(i) for i in range(s)]
        self.model = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a, jnp.float32), (s,)),
                                  tentacle.controllers.model)
        self.dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
        self.dt_ns = int(round(self.dt * 1e9))
        self.every = int(round(plan.dt_s / self.dt))
        #: ``feedforward`` ``inverse`` or ``two-channel``: u_c and u_ff per plan row [duty units]
        #: ``(T_c, S)`` each, planned once as ``tentacle sim`` plans them (:func:`tentacle.plan_channels`;
        #: u_ff 0 but for ``two-channel``); row c is sent at update c. None for ``eq9-10``.
        self.feedforward_table, self.feedforward_u_ff = planned_channels(tentacle, plan.x_d, self.every, self.dt,
                                                                         self.feedforward)
        #: The tip-payload estimate correcting u_ff (:class:`tentacle.PayloadObserver`), or None.
        self.payload = payload_observer(tentacle, plan.x_d, self.every, self.dt, self.feedforward)
        # The frame's id is checked against its key's (``_key_sid``, set per frame on the
        # receiving thread) before its seq: a frame of another id cannot advance that id's seq.
        self._key_sid = threading.local()
        self.decoder = transport.Decoder(transport.TELEMETRY, check=self._check_key)
        self.diagnostics_decoder = transport.Decoder(transport.DIAGNOSTICS, sequenced=False)
        self.diagnostics: dict[int, transport.Diagnostics] = {}
        self.telemetry_age_ns = segment.embedded.RingStats(1 << 18)
        self._telemetry_keys: dict[str, int] = {}  # key -> segment id, parsed once per key
        self._sample_ages_s: dict[int, np.ndarray] = {}  # batch size n -> how long before the last each sample ran [s]
        #: How long each update took [ns] (wall time: the GIL shared with the telemetry callbacks included).
        self.update_ns = segment.embedded.RingStats(1 << 16)
        self._lock = threading.Lock()
        self._declared, self._pubs = [], {}
        #: Where telemetry goes on disk (``None``: nowhere); a run appended to an existing
        #: trace continues its experiment numbering.
        self.trace = None if trace_path is None else TraceWriter(trace_path, self.dt, replace=replace_trace)
        first_experiment = 0 if self.trace is None else self.trace.first_experiment
        for link in self.links:
            link.experiment = first_experiment - 1
        self.start_ns, self.updates, self.skipped_updates = None, 0, 0
        self.driving = threading.Event()
        #: Segments alive under other tentacle names {name: ids}, and alive ids beyond the description.
        self.other_tentacles: dict[str, set] = {}
        self.unknown_ids: set = set()
        self.laws = LawKeeper(self)  # a segment that joins after the start gets its law before its setpoints
        zeros = _MirrorInputs.zeros(s)
        self._mirror(zeros, np.zeros(s, np.float32))  # compiled now: a first update must not stall the segments

    def _mirror(self, m: _MirrorInputs, target) -> np.ndarray:
        return np.asarray(_mirror_update(self.model, m.x_m0, m.v_m0, m.u_rep, m.u_sent, m.switch, m.steps, m.tick0,
                                         m.past, target, np.float32(self.dt), horizon=self.every))

    # -- session ----------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        self.session = session
        key = lambda channel: transport.all_segments(self.name, channel)
        for sid in range(len(self.links)):
            self._pubs[sid] = session.declare_publisher(
                transport.segment_key(self.name, sid, "setpoint"), congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME)
        # Telemetry in a callback: its arrival time is what the mirror's re-sync and the
        # telemetry age are measured from (a channel drained at 100 Hz would add up to 10 ms).
        self._declared = [
            session.declare_subscriber(key("telemetry"), self._on_telemetry),
            session.declare_subscriber(key("diagnostics"), self._on_diagnostics),
            session.liveliness().declare_token(transport.coordinator_key(self.name)),
            *self._pubs.values(),
        ]
        # Roles first: a segment's role token is declared before its alive token, and a
        # history query of each delivers what is there already.
        self._declared.append(session.liveliness().declare_subscriber(transport.all_roles(self.name), self._on_role,
                                                                      history=True))
        # Every tentacle's segments: those of another name are said when the wait times out.
        self._declared.append(session.liveliness().declare_subscriber(transport.ALL_ALIVE, self._on_alive,
                                                                      history=True))
        if self.trace is not None:  # opened here, so that a bad path is an error before driving
            self.trace.open()

    def write_laws(self, timeout_s: float = LAW_REPLY_S) -> dict:
        """Write each present segment's law of the description (gamma and :class:`segment.AdaptiveGains`)
        in a config write, acknowledged by its applied settings (:func:`tentacle.deploy.write_laws`;
        :class:`DeployError` if one refuses); ``{segment id: applied transport.Config}``. From
        here on, a segment that joins gets its law before its setpoints (:class:`LawKeeper`)."""
        self.laws.arm()  # first: a segment joining while these are written is written too
        with self._lock:
            ids = [link.segment_id for link in self.links if link.present]
        return write_laws(self.session, self.name, self.tentacle, ids, timeout_s, unfit=self.mismatches)

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self._declared = []
        if self.trace is not None:
            self.trace.close()

    # -- callbacks (zenoh threads) ----------------------------------------------------------
    def _on_role(self, sample) -> None:
        try:
            name, sid, mode, version = transport.parse_role_key(str(sample.key_expr))
        except ValueError:
            return
        if name != self.name or sid >= len(self.links):
            return
        with self._lock:
            self.links[sid].role = (mode, version) if sample.kind == zenoh.SampleKind.PUT else None

    def _on_alive(self, sample) -> None:
        try:
            name, sid, _ = transport.parse_segment_key(str(sample.key_expr))
        except ValueError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        if name != self.name:
            with self._lock:
                ids = self.other_tentacles.setdefault(name, set())
                if alive:
                    ids.add(sid)
                else:
                    ids.discard(sid)
            return
        if sid >= len(self.links):
            with self._lock:
                if alive:
                    self.unknown_ids.add(sid)
                else:
                    self.unknown_ids.discard(sid)
            if alive:
                log(f"segment {sid} is alive but the description has {len(self.links)} segments; ignored")
            return
        link = self.links[sid]
        now = time.monotonic_ns()
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT and not link.present:
                link.present, link.joined_ns, link.joins = True, now, link.joins + 1
                link.tick = -1  # re-sync from its first telemetry
                link.expected_tick = None
                link.last_telemetry_seq = None
                self.decoder.resync(sid)  # a restarted node numbers its telemetry from 1 again
                log(f"segment {sid} joined" + (" again" if link.joins > 1 else ""))
                self.laws.joined(sid)
            elif sample.kind == zenoh.SampleKind.DELETE and link.present:
                link.present, link.left_ns = False, now
                log(f"segment {sid} gone; driving the others")

    def _on_diagnostics(self, sample) -> None:
        frame = self.diagnostics_decoder.feed(sample.payload.to_bytes())
        if frame is not None and frame.segment_id < len(self.links):
            self.diagnostics[frame.segment_id] = frame.body

    def _on_telemetry(self, sample) -> None:
        now = time.monotonic_ns()
        key = str(sample.key_expr)
        key_sid = self._telemetry_keys.get(key)
        if key_sid is None:
            try:
                _, key_sid, _ = transport.parse_segment_key(key)
            except ValueError:
                return
            if key_sid < len(self.links):  # ours: the dict stays as small as the tentacle
                self._telemetry_keys[key] = key_sid
        self._key_sid.value = key_sid
        raw = sample.payload.to_bytes()
        frame = self.decoder.feed(raw)
        if frame is None:
            if self.decoder.last_reason == "version" and key_sid < len(self.links):
                link = self.links[key_sid]
                # A flipped version bit (checked before the CRC: protocol section 9) must not end the run:
                # believe another version from an intact frame, or from VERSION_EVIDENCE in a row.
                link.version_rejects += 1
                if _crc_holds(raw) or link.version_rejects >= VERSION_EVIDENCE:
                    link.version_error = self.decoder.last_error
            return
        tel = frame.body
        link = self.links[key_sid]
        link.version_error = None  # (a segment restarted at this version)
        link.version_rejects = 0
        n = tel.samples.size
        last_tick = tel.first_tick + n - 1
        with self._lock:
            if link.last_telemetry_seq is not None:
                link.telemetry_lost += ((frame.seq - link.last_telemetry_seq) & 0xFFFFFFFF) - 1
            link.last_telemetry_seq = frame.seq
            if link.expected_tick != tel.first_tick:
                link.experiment += 1  # a gap or a restart: a new uniformly sampled series
            link.expected_tick = last_tick + 1
            at = tel.first_tick % HISTORY_TICKS
            if at + n <= HISTORY_TICKS:  # the common case: a slice, not an index array
                link.history[at:at + n] = tel.samples["x_m"]
            else:
                link.history[np.arange(tel.first_tick, last_tick + 1) % HISTORY_TICKS] = tel.samples["x_m"]
            last = tel.samples[-1]
            link.tick, link.x_m, link.v_m, link.u_c = last_tick, float(last["x_m"]), float(last["v_m"]), float(last["u_c"])
            link.received_ns = now
            link.last_applied_seq = tel.last_setpoint_seq
            link.telemetry_frames += 1
            link.safe = bool(tel.flags & transport.FLAG_SAFE)
            if self.driving.is_set():
                link.watchdog_trips += bool(tel.flags & transport.FLAG_WATCHDOG_TRIPPED)
                self._score(link, tel, now)
            experiment = link.experiment
        if self.driving.is_set():
            self.telemetry_age_ns.add(now - frame.stamp_ns)
        if self.trace is not None:
            self.trace.put(key_sid, experiment, tel.first_tick, tel.samples)

    def _check_key(self, frame):
        key_sid = self._key_sid.value
        if frame.segment_id != key_sid or key_sid >= len(self.links):
            return "segment", f"telemetry of segment {frame.segment_id} on segment {key_sid}'s key"
        return None

    def _score(self, link: SegmentLink, tel: transport.Telemetry, now: int) -> None:
        """Tracking error against the plan: sample j ran about ``(n - 1 - j)`` ticks before receipt."""
        if link.safe or self.start_ns is None:
            return
        n = tel.samples.size
        before = self._sample_ages_s.get(n)
        if before is None:
            before = self._sample_ages_s[n] = (n - 1 - np.arange(n)) * self.dt
        t = (now - self.start_ns) / 1e9 - before  # the plan's time at each sample
        x_d = np.interp(t, self.plan.t, self.plan.x_d[:, link.segment_id])
        x = tel.samples["x"].astype(np.float64)
        error, model_error = x - x_d, x - tel.samples["x_m"]
        if self.payload is not None:  # the update in force at plan time t is row t / h's
            self.payload.add(link.segment_id, (t / self.plan.dt_s).astype(int), -model_error)
        link.sq_error += float(error @ error)
        link.sq_model_error += float(model_error @ model_error)
        link.samples += n

    # -- discovery --------------------------------------------------------------------------
    def mismatches(self) -> list:
        """What makes a present segment unfit to be driven by this coordinator, in words: its
        role token names another setpoint mode or wire version, or its telemetry is of
        another wire version. Empty when nothing is wrong (or nothing is known yet)."""
        problems = []
        with self._lock:
            for link in self.links:
                if not link.present and link.role is None and link.version_error is None:
                    continue
                if link.role is not None:
                    mode, version = link.role
                    if mode != self.mode:
                        problems.append(f"segment {link.segment_id} runs {mode} setpoints and this coordinator sends "
                                        f"{self.mode} (give both the same --setpoint-mode)")
                    if version != transport.VERSION:
                        problems.append(f"segment {link.segment_id} speaks wire version {version} and this coordinator "
                                        f"{transport.VERSION}")
                if link.version_error is not None and (link.role is None or link.role[1] == transport.VERSION):
                    problems.append(f"segment {link.segment_id}'s telemetry was refused: {link.version_error}")
        return problems

    def discovery(self, expected: int | None = None) -> str:
        """What discovery found, in words, for a wait that timed out: the segments present and
        missing, those of other tentacles and the ids beyond the description."""
        with self._lock:
            present = [link.segment_id for link in self.links if link.present]
            silent = [link.segment_id for link in self.links if link.present and link.tick < 0]
            missing = [link.segment_id for link in self.links if not link.present]
            others = {name: sorted(ids) for name, ids in self.other_tentacles.items() if ids}
            unknown = sorted(self.unknown_ids)
        parts = [f"present: {_ids(present) or 'none'}", f"missing: {_ids(missing) or 'none'}"]
        if silent:
            parts.append(f"alive but no telemetry yet: {_ids(silent)}")
        if unknown:
            parts.append(f"alive beyond the description's {len(self.links)} segments: {_ids(unknown)} "
                         "(a node with other --ids or --resize?)")
        for name, ids in others.items():
            parts.append(f"segments {_ids(ids)} of tentacle {name!r} are alive (this coordinator drives "
                         f"{self.name!r}: give --tentacle {name} if they are these)")
        return "; ".join(parts)

    def mode_rejections(self, min_driven_s: float = MODE_CHECK_S) -> list:
        """Segments driven for ``min_driven_s`` that applied none of our setpoints while their
        diagnostics count setpoints rejected for their mode: a role mismatch that a segment
        without a role token (firmware behind a bridge) shows only this way."""
        if self.start_ns is None or time.monotonic_ns() - self.start_ns < min_driven_s * 1e9:
            return []
        mode_index = transport.REJECT_REASONS.index("mode")
        other = "x_d" if self.mode == "u_c" else "u_c"
        problems = []
        with self._lock:
            for link in self.links:
                diag = self.diagnostics.get(link.segment_id)
                if link.present and link.sent and link.last_applied_seq <= 0 and diag is not None \
                        and len(diag.rejected) > mode_index and diag.rejected[mode_index] > 0:
                    problems.append(f"segment {link.segment_id} rejects every setpoint for its mode (it runs {other}; "
                                    f"this coordinator sends {self.mode}: give both the same --setpoint-mode)")
        return problems

    # -- the 100 Hz loop --------------------------------------------------------------------
    def wait_for_segments(self, count: int, timeout_s: float, stop: threading.Event | None = None,
                          give_up=lambda: False) -> bool:
        """Wait until ``count`` segments are present and reporting telemetry (or ``give_up()``);
        a segment unfit to be driven (:meth:`mismatches`) raises :class:`DeployError` at once."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not (stop is not None and stop.is_set()) and not give_up():
            problems = self.mismatches()
            if problems:
                raise DeployError("; ".join(problems))
            with self._lock:
                ready = sum(1 for link in self.links if link.present and link.tick >= 0)
            if ready >= count:
                return True
            time.sleep(0.01)
        return False

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Drive the segments for ``duration_s`` of wall time (default: the plan's length).

        Update ``c`` runs in the ``c``-th 10 ms slot after the start and aims at plan row
        ``c + 1``. An update that wakes late runs for the slot that wall time is in, and the
        slots it passed are skipped (counted in ``skipped_updates``): running them late, one
        after another, would aim the segments at a path already behind them."""
        duration_s = float(self.plan.t[-1]) if duration_s is None else float(duration_s)
        sched = segment.embedded.Scheduler(self.plan.dt_s, skip_missed=True)
        self.start_ns = sched.start_ns  # the plan's time origin, for the aim and the score alike
        self.driving.set()
        updates = int(round(duration_s / self.plan.dt_s))
        try:
            while not stop.is_set():
                if self.writer_error is not None:
                    raise OSError(f"cannot record telemetry: {self.writer_error}")
                problems = self.mismatches() + (self.mode_rejections() if self.updates % 50 == 0 else [])
                if problems:
                    raise DeployError("; ".join(problems))
                missed = sched.missed
                sched.wait()
                c = sched.n - 1
                skipped = sched.missed - missed  # slots c - skipped .. c - 1
                self.skipped_updates += max(0, min(c, updates) - (c - skipped))
                if c >= updates:
                    break
                if skipped >= SKIPPED_UPDATES_LOGGED:
                    log(f"woke late: skipped updates {c - skipped}..{c - 1}; update {c} aims at the plan's row for now")
                began = time.monotonic_ns()
                self.update(min(c + 1, len(self.plan.t) - 1))
                took_ns = time.monotonic_ns() - began
                self.update_ns.add(took_ns)
                took_ms = took_ns / 1e6
                if took_ms > 0.5 * self.plan.dt_s * 1e3 * 10:
                    log(f"update {c} took {took_ms:.0f} ms (segments time out after 100 ms without setpoints)")
                self.updates += 1
        finally:
            self.driving.clear()
        self.scheduler = sched

    def update(self, target_row: int) -> None:
        """Compute and send every present segment's setpoint aiming at plan row ``target_row``."""
        now = time.monotonic_ns()
        s = len(self.links)
        m = _MirrorInputs.zeros(s)
        active = []
        with self._lock:
            for link in self.links:
                i = link.segment_id
                if not link.present or link.tick < 0 or self.laws.held(i):
                    continue
                active.append(i)
                now_tick = link.tick + 1 + (now - link.received_ns) // self.dt_ns
                apply_tick = now_tick + 1
                # Python's min/max: np.clip's per-call overhead on a scalar was a large part of a
                # 64-segment update (measured: docs/benchmarks.md).
                m.steps[i] = min(max(apply_tick - link.tick, 1), MAX_PROPAGATION_TICKS)
                if link.last_applied_seq == link.sent_seq or link.sent == 0 or link.safe:
                    m.switch[i] = MAX_PROPAGATION_TICKS + 1  # the reported u_c is the one in force
                else:
                    lag = (link.sent_ns + 300_000 - link.received_ns) // self.dt_ns + 2
                    m.switch[i] = min(max(lag, 1), int(m.steps[i]))
                m.x_m0[i], m.v_m0[i], m.u_rep[i], m.u_sent[i] = link.x_m, link.v_m, link.u_c, link.sent_u_c
                m.tick0[i] = link.tick
                m.past[i] = link.history[(link.tick + m.steps[i] - self.every) % HISTORY_TICKS]
        if not active:
            return
        target = np.asarray(self.plan.x_d[target_row], np.float32)
        u_ff = np.zeros(s, np.float32)
        if self.feedforward_table is not None:  # update c aims at row c + 1; the table's row c is for update c
            row = max(target_row - 1, 0)
            values, u_ff = self.feedforward_table[row], self.feedforward_u_ff[row]
            if self.payload is not None:
                u_ff = u_ff + self.payload.correction(row)
        elif self.mode == "u_c":
            values = self._mirror(m, target)
        else:  # x_d on the wire: within the largest float32 angle the decoder accepts (float32(pi) > pi)
            bound = np.nextafter(np.float32(transport.ANGLE_BOUND), np.float32(0.0))
            values = np.clip(target, -bound, bound)
        for i in active:
            link = self.links[i]
            if not link.present:  # it left while this update was computed: nothing more goes to it
                continue
            link.sent_seq = (link.sent_seq + 1) & 0xFFFFFFFF
            stamp = time.monotonic_ns()
            frame = transport.encode_setpoint(i, link.sent_seq, stamp, self.wire_mode, self.every, float(values[i]),
                                              float(u_ff[i]))
            self._pubs[i].put(frame)
            link.sent_u_c, link.sent_ns = float(values[i]), stamp
            link.sent += 1

    trace_path = property(lambda self: None if self.trace is None else self.trace.path)  #: the trace file, or None

    @property
    def writer_error(self) -> str | None:
        """Why the trace stopped being written (a full disk), or ``None``."""
        return None if self.trace is None else self.trace.error

    # -- results ----------------------------------------------------------------------------
    def untracked(self) -> list:
        """The segments of :meth:`summary` with no tracking error (no sample scored: never
        driven out of the safe state, or every setpoint refused)."""
        return [row["segment"] for row in self.summary() if not np.isfinite(row["rms_deg"])]

    def summary(self) -> list:
        """One row per segment that joined (:func:`tentacle.deploy._link.summary_row`)."""
        return [summary_row(link, self.laws) for link in self.links if link.joins]

