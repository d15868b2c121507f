"""``bench chaos``'s figures from what the run recorded (:mod:`tentacle.bench._chaos_watch`), the
faults it injected and the coordinators' trace: safe-state entry and rejoin per fault, and the
setpoints, telemetry and trace rows lost outside the fault windows.

Every time is this host's monotonic clock [ns]; a segment's tick is placed in wall time by the
telemetry batch that holds it (its stamp, taken at the batch's last tick, less 1 ms a tick).
"""

from __future__ import annotations

import numpy as np

import transport

#: Setpoint timing slack [ns]: a setpoint counts as in force if its value ruled a tick from
#: this long before its send stamp to this long after. A tick's wall time is estimated from
#: its batch's stamp at 1 ms a tick, early by as much as the node's ticks fell behind (a
#: starved node misses ticks), and late by as long as the node stalled before it published the
#: batch (seconds, on a VM at a load of 20); u_c values are floats that seldom repeat.
IN_FORCE_BEFORE_NS, IN_FORCE_WITHIN_NS = 200_000_000, 5_000_000_000
#: A setpoint that never ruled a tick counts as replaced if one of the next this many did.
REPLACED_WITHIN = 10


def summary(values) -> dict:
    """``{"n", "p50", "p99", "max"}`` of ``values`` [ms] (``None`` entries for none)."""
    v = np.asarray([x for x in values if x is not None], float)
    if not v.size:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def windows(faults, n_segments: int, lead_ns: dict, tail_ns: int) -> list:
    """Per segment, the merged ``[(start, end)]`` [ns] of the faults that touched it: from the
    fault less its kind's lead (``lead_ns[kind]``) to its recovery (or its end) plus ``tail_ns``."""
    spans = [[] for _ in range(n_segments)]
    for f in faults:
        end = f["recovered_ns"] if f["recovered_ns"] is not None else f["lifted_ns"] + 120_000_000_000
        for sid in f["segments"]:
            spans[sid].append((f["start_ns"] - lead_ns.get(f["kind"], 0), end + tail_ns))
    merged = []
    for s in spans:
        out = []
        for a, b in sorted(s):
            if out and a <= out[-1][1]:
                out[-1] = (out[-1][0], max(out[-1][1], b))
            else:
                out.append((a, b))
        merged.append(out)
    return merged


def overrun_ns(spans, a: int, b: int) -> int | None:
    """How far ``[a, b]`` reaches out of the first of ``spans`` it meets [ns] (0: within it);
    ``None`` when it meets none."""
    for s, e in spans:
        if a <= e and s <= b:
            return max(0, s - a, b - e)
    return None


def inside(spans, a: int, b: int | None = None) -> bool:
    """Whether ``[a, b]`` (or the instant ``a``) lies within one of ``spans``."""
    b = a if b is None else b
    return any(s <= a and b <= e for s, e in spans)


def last_send_stamp(sent: dict, sid: int, seq: int) -> tuple:
    """The send stamp [ns] of segment ``sid``'s setpoint ``seq``, and whether it was estimated.

    The watch can miss the very setpoint a node applied last: SIGKILL can end the coordinator
    after its frame left on the node's link but before the watch's copy did, and a loaded host
    can drop a sample. Then the newest earlier setpoint the watch saw stands in; it was sent
    sooner, so the safe-state time it gives is longer than the true one (conservative).
    ``(None, False)`` when the watch saw none at or before ``seq``.
    """
    stamp = sent.get((sid, seq))
    if stamp is not None:
        return stamp, False
    earlier = [k for k in sent if k[0] == sid and k[1] < seq]
    if not earlier:
        return None, False
    return sent[max(earlier)], True


def fault_figures(fault, records, sent_by_incarnation) -> dict:
    """Safe-state entry and rejoin of one fault, per affected segment.

    ``safe_ms``: from the last setpoint the segment applied before it (its send stamp) to its
    safe state, for the faults that cut its setpoints (coordinator restart, link drop; see
    :func:`last_send_stamp` for a setpoint the watch missed). For a
    SIGSTOP (a stopped process runs no tick): ``after_resume_ms``, from SIGCONT to the safe
    state, or ``resumed_on_setpoint_age_ms``, how old the setpoint it resumed on was at SIGCONT.
    ``rejoin_ms``: from the fault's end (restart, SIGCONT, restore) to the segments being driven
    again; ``outage_ms`` from its start.
    """
    kind, start, lifted, recovered = fault["kind"], fault["start_ns"], fault["lifted_ns"], fault["recovered_ns"]
    row = {k: v for k, v in fault.items() if not k.endswith("_ns")}
    row["rejoin_ms"] = None if recovered is None else (recovered - lifted) / 1e6
    row["outage_ms"] = None if recovered is None else (recovered - start) / 1e6
    sent = sent_by_incarnation.get(fault.get("coordinator"), {})
    until = recovered if recovered is not None else lifted + 10_000_000_000
    if kind in ("coordinator_restart", "link_drop"):
        values, unseen, n_estimated = [], [], 0
        for sid in fault["segments"]:
            trip = next((t for t in records[sid]["trips"] if start - 50_000_000 <= t[0] <= until), None)
            if trip is None:
                unseen.append(sid)
            else:
                last_sent, estimated = last_send_stamp(sent, sid, trip[2])
                values.append(None if last_sent is None else (trip[0] - last_sent) / 1e6)
                n_estimated += estimated
        row["safe_ms"], row["not_seen_safe"] = values, unseen
        row["safe_ms_from_earlier_setpoint"] = n_estimated
    if kind == "node_stop":
        # On SIGCONT the node's first tick trips, unless a setpoint that arrived meanwhile (the
        # coordinator kept sending) is drained first: it then resumes on that one, as it should
        # if the setpoint is younger than the watchdog.
        after, ages, unseen = [], [], []
        for sid in fault["segments"]:
            trip = next((t for t in records[sid]["trips"] if start - 50_000_000 <= t[0] <= until), None)
            first = next((b for b in records[sid]["batches"] if b[0] >= lifted), None)
            if trip is not None:
                after.append((trip[0] - lifted) / 1e6)
            elif first is not None and sent.get((sid, first[5])) is not None:
                ages.append((lifted - sent[(sid, first[5])]) / 1e6)
            else:
                unseen.append(sid)
        row["after_resume_ms"], row["resumed_on_setpoint_age_ms"], row["not_seen_safe"] = after, ages, unseen
    if kind == "node_kill":
        firsts = []
        for sid in fault["segments"]:
            new = [b for b in records[sid]["batches"] if b[6] > fault["incarnations"][str(sid)]]
            firsts.append(bool(new and new[0][4] & transport.FLAG_SAFE))
        row["restarted_safe"] = all(firsts)
    if kind == "corrupt":
        row["trips"] = sum(1 for sid in fault["segments"] for t in records[sid]["trips"] if start <= t[0] <= until)
    return row


def setpoint_accounting(sent_records, records, spans, t0: int, t1: int, uc_limit) -> dict:
    """Every setpoint the watches saw sent in ``[t0, t1]`` outside its segment's fault windows:
    ``in_force`` (its saturated value ruled one of the segment's ticks soon after, by the
    telemetry), ``replaced`` (it never ruled a tick, but one of the next :data:`REPLACED_WITHIN`
    did within :data:`IN_FORCE_WITHIN_NS`: the node's loop took both between two ticks, as a
    starved loop that misses ticks does), or ``lost`` (neither)."""
    ruled = []
    for rec in records:
        pairs = rec["in_force"]
        ruled.append((np.asarray([t for _, t in pairs], np.int64), np.asarray([b for b, _ in pairs], np.uint32)))
    limit_bits = [(int(np.float32(lim).view(np.uint32)), int(np.float32(-lim).view(np.uint32))) for lim in uc_limit]

    def ruled_soon(sid, bits, t) -> bool:
        """Whether the value ruled a tick in the window: a change to it there, or it ruling
        already when the window opens."""
        value = float(np.uint32(bits).view(np.float32))
        if abs(value) >= uc_limit[sid]:
            bits = limit_bits[sid][0 if value > 0 else 1]
        times, values = ruled[sid]
        lo = max(0, int(np.searchsorted(times, t - IN_FORCE_BEFORE_NS)) - 1)
        hi = int(np.searchsorted(times, t + IN_FORCE_WITHIN_NS, "right"))
        return bool(np.any(values[lo:hi] == bits))

    counts = {"sent": 0, "inside_windows": 0, "outside_windows": 0, "in_force": 0, "replaced": 0, "lost": 0}
    lost_examples = []
    for records_k in sent_records:
        per_segment: dict = {}
        for sid, seq, bits, t in records_k:
            if sid < len(ruled):
                per_segment.setdefault(sid, []).append((t, seq, bits))
        for sid, rows in per_segment.items():
            found = [ruled_soon(sid, bits, t) for t, _, bits in rows]
            for j, (t, seq, _) in enumerate(rows):
                if not t0 <= t <= t1:
                    continue
                counts["sent"] += 1
                if inside(spans[sid], t):
                    counts["inside_windows"] += 1
                    continue
                counts["outside_windows"] += 1
                if found[j]:
                    counts["in_force"] += 1
                elif any(found[j + 1:j + 1 + REPLACED_WITHIN]):
                    counts["replaced"] += 1
                else:
                    counts["lost"] += 1
                    if len(lost_examples) < 10:
                        lost_examples.append({"segment": sid, "seq": seq, "t_s": (t - t0) / 1e9})
    counts["lost_examples"] = lost_examples
    return counts


def read_trace_columns(path):
    """The trace's tick time [s], segment and experiment columns, in file order."""
    text = path.read_text()
    body = text.split("\n", 1)[1] if "\n" in text else ""
    body = body.strip()
    values = np.fromstring(body.replace("\n", ","), sep=",") if body else np.zeros(0)
    if values.size % 9:
        values = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2).reshape(-1)
    values = values.reshape(-1, 9)
    return values[:, 0], values[:, 3].astype(int), values[:, 4].astype(int)


def _tick_clock(batches):
    """Per incarnation: (first ticks, counts, stamps) of its batches, for :func:`_wall`."""
    clocks: dict = {}
    for b in batches:
        clocks.setdefault(b[6], []).append((b[2], b[3], b[1]))
    return {k: tuple(np.asarray(c, np.int64).T) for k, c in clocks.items()}


def _wall(clock, tick: int, dt_ns: int) -> int | None:
    if clock is None:
        return None
    first, count, stamp = clock
    i = max(0, int(np.searchsorted(first, tick, "right")) - 1)
    return int(stamp[i] - (first[i] + count[i] - 1 - tick) * dt_ns)


def trace_gaps(path, records, spans, t0: int, t1: int, dt: float) -> dict:
    """The trace's gaps: where a segment's series breaks (a new experiment: lost telemetry, a
    restarted node or coordinator), placed in wall time. A gap that meets a fault window of
    that segment is the fault's; ``gap_overrun_max_ms`` says how far such a gap reached out of
    its window (telemetry still in flight to, or not yet written by, a coordinator that was
    killed or cut off is lost with it). Gaps before ``t0`` or after ``t1`` are left out."""
    t, sid, experiment = read_trace_columns(path)
    dt_ns = int(round(dt * 1e9))
    ticks = np.rint(t / dt).astype(np.int64)
    gaps, outside, unmapped, missing_outside, overruns, splits = 0, [], 0, 0, [], 0
    for s in range(len(records)):
        rows = np.flatnonzero(sid == s)
        if rows.size < 2:
            continue
        tk, ex = ticks[rows], experiment[rows]
        incarnation = np.concatenate([[0], np.cumsum(np.diff(tk) < 0)])
        clocks = _tick_clock(records[s]["batches"])
        for j in np.flatnonzero(np.diff(ex) != 0):
            a_inc, b_inc = int(incarnation[j]), int(incarnation[j + 1])
            a = _wall(clocks.get(a_inc), int(tk[j]), dt_ns)
            b = _wall(clocks.get(b_inc), int(tk[j + 1]), dt_ns)
            if a is None or b is None:
                unmapped += 1
                continue
            if a < t0 or b > t1:
                continue
            if a_inc == b_inc and tk[j + 1] == tk[j] + 1:
                splits += 1  # a new series without a missing tick (a segment that rejoined): no gap
                continue
            gaps += 1
            over = overrun_ns(spans[s], a + dt_ns, b - dt_ns)
            if over is not None:
                overruns.append(over / 1e6)
                continue
            missing = int(tk[j + 1] - tk[j] - 1) if a_inc == b_inc else None
            missing_outside += missing or 0
            outside.append({"segment": s, "from_s": (a - t0) / 1e9, "to_s": (b - t0) / 1e9, "missing_ticks": missing})
    return {"rows": int(t.size), "gaps": gaps, "gaps_outside_windows": len(outside),
            "missing_ticks_outside_windows": missing_outside, "outside_examples": outside[:10],
            "unmapped_gaps": unmapped, "gap_overrun_max_ms": max(overruns, default=0.0),
            "splits_without_gap": splits}


def telemetry_accounting(records, spans, t0: int, t1: int) -> dict:
    """Telemetry batches the watch missed (sequence gaps), inside and outside the fault windows."""
    lost_in = lost_out = batches = 0
    for s, rec in enumerate(records):
        batches += sum(1 for b in rec["batches"] if t0 <= b[0] <= t1)
        for now, missing in rec["seq_gaps"]:
            if t0 <= now <= t1:
                if inside(spans[s], now):
                    lost_in += missing
                else:
                    lost_out += missing
    return {"batches": batches, "lost_outside_windows": lost_out, "lost_inside_windows": lost_in}


def spurious_trips(records, spans, t0: int, t1: int) -> int:
    """Watchdog trips outside every fault window of their segment."""
    return sum(1 for s, rec in enumerate(records) for trip in rec["trips"]
               if t0 <= trip[0] <= t1 and not inside(spans[s], trip[0]))
