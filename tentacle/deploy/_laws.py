"""What a coordinator settles before it drives: the planned channels, and each segment's adaptive law.

* :func:`planned_channels`: with feedforward ``inverse`` or ``two-channel``, the ``(u_c, u_ff)``
  table row per update (:func:`tentacle.plan_channels`, as ``tentacle sim`` plans it), planned
  once; ``eq9-10`` plans u_c live on the mirror (``None``).
* :func:`write_laws`: the description's law of each segment (its MIT gain ``gamma`` and the six
  gains of :class:`segment.AdaptiveGains`, ``tentacle.controllers``) in a config write (wire
  format v3, ``docs/protocol.md`` section 4.3). Read-modify-write: each segment's settings in
  force are read first and written back with only the law replaced, so its watchdog, limits
  and reference model stay as its node set them. Every segment must answer with the applied
  settings, the law as sent; a refusal, a silence or another law applied is a
  :class:`DeployError` naming the segment, before any setpoint goes out.
* :class:`LawKeeper`: after that, a segment that joins (again: a restarted node boots on its own
  description's law) gets its law written before it is driven.
"""

from __future__ import annotations

import threading
import time

import numpy as np

import segment
import transport

from .._description import Tentacle
from .._feedforward import model_geometry, plan_channels
from ._errors import DeployError
from ._trace_writer import log

#: How long [s] a segment may take to answer each step of :func:`write_laws` (the read, the
#: write), its repeats included (a node applies a write at its next tick and answers within 1 s;
#: a firmware behind the serial bridge within 1 s).
LAW_REPLY_S = 5.0
#: The fields a law sets: the MIT gain and the adaptive family's gains.
LAW_FIELDS = ("gamma", *transport.CONFIG_GAINS)
#: Queries a segment is sent for each step of a law write (the read, the write) before it fails.
ASK_TRIES = 3
#: The pause [s] before a segment is asked again.
ASK_PAUSE_S = 0.1
#: Tries of a law write to a segment that joined during the run, before it is left undriven.
REWRITE_TRIES = 3


def planned_channels(tentacle: Tentacle, x_d, every: int, dt: float, feedforward: str):
    """``(u_c, u_ff)`` [duty units], float32 ``(T_c, S)`` each, for ``feedforward`` ``inverse``
    (u_ff zeros) or ``two-channel``; ``(None, None)`` for ``eq9-10``."""
    if feedforward == "eq9-10":
        return None, None
    u_c, u_ff = plan_channels(tentacle.controllers.model, model_geometry(tentacle), tentacle.plants, x_d, every, dt,
                              feedforward=feedforward)
    return np.asarray(u_c, np.float32), np.asarray(u_ff, np.float32)


def law_of(tentacle: Tentacle, sid: int) -> dict:
    """Segment ``sid``'s law in the description: ``gamma`` and the gains, as float32 values."""
    ctrl = tentacle.controllers
    values = {"gamma": ctrl.gamma, **ctrl.gains._asdict()}
    return {name: float(np.float32(np.asarray(v).reshape(-1)[sid if np.size(v) > 1 else 0]))
            for name, v in values.items()}


def law_name(tentacle: Tentacle, sid: int) -> str:
    laws = getattr(tentacle, "laws", ()) or ()
    return laws[sid] if sid < len(laws) else segment.LAWS[0]


def _ask(session, keys: dict, payloads: dict, timeout_s: float, tries: int = ASK_TRIES) -> dict:
    """One query per segment, all in flight at once: ``{sid: Config | error text}``. A segment
    that did not answer with its settings is asked again, up to ``tries`` queries in all within
    ``timeout_s`` [s] (a read, and a write of the same settings, may be repeated: a frame lost on
    a line, or a bridge held up on a loaded host, must not end a run)."""
    end = time.monotonic() + timeout_s
    out = {}
    for attempt in range(tries):
        ask = [sid for sid in keys if not isinstance(out.get(sid), transport.Config)]
        left = end - time.monotonic()
        if not ask or (attempt and left <= 0):
            break
        if attempt:
            time.sleep(min(ASK_PAUSE_S, left))
        wait_s = max(end - time.monotonic(), ASK_PAUSE_S)
        pending = {sid: session.get(keys[sid], payload=payloads.get(sid), timeout=wait_s) for sid in ask}
        for sid, replies in pending.items():
            out[sid] = f"no reply within {timeout_s:g} s"
            for reply in replies:
                if reply.ok is None:
                    out[sid] = reply.err.payload.to_string()
                    continue
                try:
                    frame = transport.decode(reply.ok.payload.to_bytes())
                except transport.WireError as exc:
                    out[sid] = f"an undecodable reply ({exc})"
                    continue
                if frame.type == transport.CONFIG and frame.segment_id == sid:
                    out[sid] = frame.body
    return out


def write_laws(session, name: str, tentacle: Tentacle, ids, timeout_s: float = LAW_REPLY_S, unfit=None) -> dict:
    """Write the description's law to segments ``ids`` of tentacle ``name`` (module docstring);
    returns ``{sid: the applied transport.Config}``. Raises :class:`DeployError` naming the first
    segment that did not answer the read, refused the write, or applied another law. ``unfit``:
    called before and after (and on a failure), it returns what makes a segment unfit to be driven
    (:meth:`Coordinator.mismatches`: another setpoint mode or wire version); if anything, that is
    the error, since it is the cause a user can act on."""
    def check_fit():
        problems = unfit() if unfit is not None else []
        if problems:
            raise DeployError("; ".join(problems))

    check_fit()
    try:
        applied = _write_laws(session, name, tentacle, ids, timeout_s)
    except DeployError:
        check_fit()
        raise
    check_fit()
    return applied


def _write_laws(session, name: str, tentacle: Tentacle, ids, timeout_s: float) -> dict:
    ids = sorted(int(i) for i in ids)
    keys = {sid: transport.segment_key(name, sid, "config") for sid in ids}
    began = time.monotonic()
    read = _ask(session, keys, {sid: transport.config_read_request(sid) for sid in ids}, timeout_s)
    for sid in ids:
        if not isinstance(read[sid], transport.Config):
            raise DeployError(f"segment {sid} did not report its settings before its law was written: {read[sid]}")
    wanted = {sid: read[sid]._replace(op=transport.CONFIG_WRITE, **law_of(tentacle, sid)) for sid in ids}
    frames = {}
    for sid in ids:
        try:
            frames[sid] = transport.encode_config(sid, 0, time.monotonic_ns(), wanted[sid])
        except transport.WireError as exc:
            raise DeployError(f"segment {sid}: its law {law_name(tentacle, sid)!r} does not fit a config frame: "
                              f"{exc}") from None
    applied = _ask(session, keys, frames, timeout_s)
    for sid in ids:
        got, law = applied[sid], law_name(tentacle, sid)
        if not isinstance(got, transport.Config):
            raise DeployError(f"segment {sid} refused its law {law!r} ({_law_text(wanted[sid])}): {got}")
        wrong = [f"{k} = {getattr(got, k):g}, not {getattr(wanted[sid], k):g}" for k in LAW_FIELDS
                 if np.float32(getattr(got, k)) != np.float32(getattr(wanted[sid], k))]
        if got.op != transport.CONFIG_APPLIED or wrong:
            raise DeployError(f"segment {sid} answered its law {law!r} with other settings: "
                              f"{'; '.join(wrong) or f'op {got.op}'}")
    log(f"wrote the law of {len(ids)} segments ({', '.join(sorted(set(law_name(tentacle, i) for i in ids)))}) in "
        f"{time.monotonic() - began:.2f} s")
    return applied


def _law_text(c: transport.Config) -> str:
    return ", ".join(f"{k} {getattr(c, k):g}" for k in LAW_FIELDS)


class LawKeeper:
    """Each segment's law during the run. Once :meth:`arm` is called (the start's
    :func:`write_laws`), a segment that joins (again) is :meth:`held`: it gets no setpoint until
    its law is written and acknowledged (:func:`write_laws`' read-modify-write, in a thread of its
    own, so the other segments' updates go on), at most :data:`REWRITE_TRIES` tries. A segment
    whose tries all fail stays held, in its safe state, and is logged; it is tried again when it
    next joins. ``rewrites``, ``rewrites_failed``: ``{segment id: count}`` (the coordinator's
    summary rows' ``law_rewrites``, ``law_rewrites_failed``); ``errors``: the last failure's;
    ``written_ns``: when each last write was acknowledged (this host's monotonic clock [ns]).

    ``session``, ``name``, ``tentacle``: the coordinator's (``session`` read when a write starts).
    """

    def __init__(self, coordinator):
        self._coordinator = coordinator
        self._armed = False
        self._held: set = set()
        self._lock = threading.Lock()
        self.rewrites: dict = {}
        self.rewrites_failed: dict = {}
        self.errors: dict = {}
        self.written_ns: dict = {}

    def arm(self) -> None:
        self._armed = True

    def held(self, sid: int) -> bool:
        return sid in self._held

    def joined(self, sid: int) -> None:
        """Segment ``sid`` joined: hold it and write its law (a no-op before :meth:`arm`, or while a
        write to it is under way)."""
        if not self._armed:
            return
        with self._lock:
            if sid in self._held and self.errors.get(sid) is None:
                return  # a write is under way; its retries reach the new node
            self._held.add(sid)
            self.errors[sid] = None
        threading.Thread(target=self._write, args=(sid,), name=f"law-{sid}", daemon=True).start()

    def _write(self, sid: int) -> None:
        c, error = self._coordinator, None
        for _ in range(REWRITE_TRIES):
            try:
                _write_laws(c.session, c.name, c.tentacle, [sid], LAW_REPLY_S)
            except Exception as exc:  # noqa: BLE001 - a refusal, a silence, or the session closing
                error = str(exc)
                continue
            with self._lock:
                self.rewrites[sid] = self.rewrites.get(sid, 0) + 1
                self.written_ns[sid] = time.monotonic_ns()
                self._held.discard(sid)
            return
        with self._lock:
            self.rewrites_failed[sid] = self.rewrites_failed.get(sid, 0) + 1
            self.errors[sid] = error
        log(f"segment {sid} joined during the run but its law was not written ({error}); it is not driven")
