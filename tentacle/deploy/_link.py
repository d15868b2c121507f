"""What the coordinator keeps per segment: its link state, and the mirror of its reference model.

The mirror (eq. 6-8, :func:`segment.reference_model_step`, the segment's own function) starts
from the reported ``x_m, v_m`` at the last reported tick and runs forward, with the u_c the
segment is applying, to the tick the next setpoint will be applied at (see
:mod:`tentacle.deploy._coordinator`).
"""

from __future__ import annotations

import functools
import zlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import segment

#: Longest stretch [ticks] the mirror runs forward from the newest telemetry.
MAX_PROPAGATION_TICKS = 64
#: Ticks of reported x_m kept per segment (eq. 9 needs x_m(n - k)).
HISTORY_TICKS = 256


@functools.partial(jax.jit, static_argnames=("horizon",))
def _mirror_update(model: segment.ReferenceModelParams, x_m0, v_m0, u_c_reported, u_c_sent, switch, steps, tick0,
                   x_m_past_reported, target, dt, horizon: int):
    """Eq. (9)-(10) for every segment from its newest telemetry (arrays ``(S,)``).

    From ``(x_m0, v_m0)`` at tick ``tick0``, the mirror runs ``steps`` ticks: step j uses
    ``u_c_sent`` from ``j >= switch`` on and ``u_c_reported`` before. ``x_m(n_a - k)`` comes
    from the run when ``n_a - k >= tick0``, else from ``x_m_past_reported``. Returns u_c.
    """
    def one(j, carry):
        state, xs = carry
        u = jnp.where(j >= switch, u_c_sent, u_c_reported)
        nxt = segment.reference_model_step(model, state, u, (tick0 + j).astype(jnp.float32) * dt, dt)
        keep = j < steps
        state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), nxt, state)
        return state, xs.at[j + 1].set(state.x_m)

    xs = jnp.zeros((MAX_PROPAGATION_TICKS + 1,) + x_m0.shape, jnp.float32).at[0].set(x_m0)
    state, xs = jax.lax.fori_loop(0, MAX_PROPAGATION_TICKS, one, (segment.ReferenceModelState(x_m0, v_m0), xs))
    back = steps - horizon
    from_run = jnp.take_along_axis(xs, jnp.clip(back, 0, MAX_PROPAGATION_TICKS)[None], 0)[0]
    x_m_past = jnp.where(back >= 0, from_run, x_m_past_reported)
    return segment.inverse_dynamics_uc(model, target, state.x_m, state.v_m, x_m_past, horizon * dt)


class _MirrorInputs(NamedTuple):
    """What :func:`_mirror_update` takes per segment, ``(S,)`` each (see its docstring)."""

    x_m0: np.ndarray
    v_m0: np.ndarray
    u_rep: np.ndarray
    u_sent: np.ndarray
    past: np.ndarray
    switch: np.ndarray
    steps: np.ndarray
    tick0: np.ndarray

    @classmethod
    def zeros(cls, s: int) -> _MirrorInputs:
        return cls(*(np.zeros(s, np.float32) for _ in range(5)), *(np.zeros(s, np.int32) for _ in range(3)))


#: Telemetry frames of another wire version in a row, CRC or not, that prove a segment speaks it.
VERSION_EVIDENCE = 5


def _crc_holds(raw: bytes) -> bool:
    """The frame's last 4 bytes are the CRC-32 of the rest: intact, whatever its header says."""
    return len(raw) > 4 and zlib.crc32(raw[:-4]) == int.from_bytes(raw[-4:], "little")


class SegmentLink:
    """What the coordinator knows of one segment."""

    def __init__(self, segment_id: int):
        self.segment_id = segment_id
        self.present = False
        self.joins = 0
        self.left_ns = None
        self.joined_ns = None
        self.tick = -1  # last reported tick
        self.x_m = self.v_m = self.u_c = 0.0
        self.received_ns = 0
        self.last_applied_seq = -1
        self.history = np.zeros(HISTORY_TICKS, np.float32)  # x_m by tick % HISTORY_TICKS
        self.sent_seq = 0
        self.sent_u_c = 0.0
        self.sent_ns = 0
        self.sent = 0
        self.expected_tick = None
        self.experiment = -1
        self.telemetry_frames = 0
        self.telemetry_lost = 0
        self.last_telemetry_seq = None
        self.watchdog_trips = 0
        self.safe = True
        self.sq_error = 0.0
        self.sq_model_error = 0.0
        self.samples = 0
        self.role = None  # (setpoint mode, wire version) from its role token; None: not declared
        self.version_error = None  # why its telemetry was refused as another wire version
        self.version_rejects = 0  # telemetry frames of another version in a row


def summary_row(link: SegmentLink, laws) -> dict:
    """A segment's line of the coordinator's summary: its tracking RMS against the plan and
    against its reference model [deg], its link's counters and its law rewrites (``laws``: the
    coordinator's :class:`tentacle.deploy._laws.LawKeeper`)."""
    rms = np.sqrt(link.sq_error / link.samples) if link.samples else float("nan")
    rms_model = np.sqrt(link.sq_model_error / link.samples) if link.samples else float("nan")
    return {"segment": link.segment_id, "rms_deg": float(np.degrees(rms)), "model_rms_deg": float(np.degrees(rms_model)),
            "watchdog_trips": int(link.watchdog_trips), "setpoints_sent": link.sent,
            "telemetry_frames": link.telemetry_frames, "telemetry_lost": int(link.telemetry_lost), "joins": link.joins,
            "present": link.present,
            **{f"law_{k}": getattr(laws, k).get(link.segment_id, 0) for k in ("rewrites", "rewrites_failed")}}
