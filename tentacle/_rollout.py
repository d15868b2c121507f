"""Closed-loop rollouts of B tentacles x S segments on the coupled plant: one ``lax.scan``.

Per 1 kHz tick n, for every segment of every tentacle at once (arrays ``(S, B)``)::

    u_c(n) = setpoints[n // every]                 (the coordinator's, held between updates)
    y(n) = q(n) + noise;  output, ctrl = controller.step(ctrl_params, ctrl, SegmentObs(u_c, y))
    m = sims.plant_actuate(...)                     (valves, PWM, dead time, ... per segment)
    m += tick_coupling(geometry, q, q', ...)            (the coupling as an input correction)
    (q, q') = sims.plant_core_step(model, q, q', m)    (exact ZOH core)

With ``payload`` the coordinator's tip-payload estimate runs in the loop too
(:func:`_coordinated_tick`, :mod:`tentacle._payload`): ``u_ff`` of each update corrected by the
estimate, which each tick's tracking errors ``x_m - y`` move.

The controllers are :mod:`segment`'s (MRAC on the coordinator's u_c, as a deployed
segment runs), the plant chain is :mod:`sims`' unchanged, and the coupling is
:mod:`tentacle._dynamics`. Recording is decimated (40 Hz by default, as the paper logged);
long runs are cut into equal chunks that reuse one compiled program (a progress bar).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

import segment
import sims
import sims.internal
from segment.internal import ParameterError, check_positive, check_positive_int, check_seed

from ._chain import Geometry
from ._dynamics import COUPLINGS, tick_coupling
from ._payload import payload_increment

#: Signals recorded per segment, each ``(R, S, B)``: measured angle, true angle, model
#: angle, u_c, duty, theta.
RECORDED = ("x", "q", "x_m", "u_c", "duty", "theta")
#: Below this many tentacles per CPU device the batch is not split over devices.
MIN_TENTACLES_PER_SHARD = 64


#: Bytes a recorded sample of one segment of one tentacle costs: the six float32 signals on the
#: device, copied to the host and joined into one array (three copies at the end of a run).
RECORD_SAMPLE_BYTES = 3 * 4 * len(RECORDED)
#: Bytes per segment of one tentacle for the loop's state and inputs: the dead-time line and
#: about 64 other values (controller and plant state, parameters, geometry), float32, on the host
#: and on the device, the carry twice (donated in, returned out).
STATE_BYTES = 4 * 3 * (sims.DELAY_LINE_LEN + 64)
#: Memory compiling the loop takes [bytes] per segment (``none``) or per pair of segments: the
#: tick is unrolled over the segments, the full coupling's mass matrix and solve and the gravity
#: moment over pairs of them. Fitted to the peak resident memory of ``tentacle sim --trajectory
#: knob`` beyond a small run's 0.4 GB (2 shared CPU cores, jax 0.10.2, 2026-12-24): full coupling
#: 0.35 GB at 8 segments, 0.8 at 16, 2.6 at 32 (87 s to compile); gravity 0.55 at 16, 2.3 at 32;
#: none 0.29 at 16.
#: The distributed-mass coupling: 1.0e7 per segment pair at 8 and 8.9e6 at 16 segments.
PROGRAM_BYTES = {"full": 2.5e6, "gravity": 2.2e6, "none": 18e6, "distributed": 1.0e7}
#: The full coupling's growth steepens (x2.3 from 8 to 16 segments, x3.25 from 16 to 32): beyond
#: this many segments (unmeasured: 64 did not finish compiling in 10 minutes) its estimate grows
#: as S^2.5, on the safe side.
PROGRAM_MEASURED_SEGMENTS = 32
#: The share of the available memory a run may plan to take: the rest is the estimates' margin
#: and the machine's (a run that fills it makes every process on the machine crawl).
MEMORY_FRACTION = 0.8


def program_bytes(n_seg: int, coupling: str) -> float:
    """The estimated memory of compiling the loop of ``n_seg`` segments [bytes] (:data:`PROGRAM_BYTES`)."""
    if coupling == "none":
        return PROGRAM_BYTES["none"] * n_seg
    steeper = max(1.0, n_seg / PROGRAM_MEASURED_SEGMENTS) ** 0.5 if coupling in ("full", "distributed") else 1.0
    return PROGRAM_BYTES[coupling] * n_seg * n_seg * steeper


def check_ticks(name: str, duration_s, dt: float) -> int:
    """:func:`sims.tick_count` of ``duration_s`` [s], its error naming the parameter ``name``
    (``ParameterError``: the command line names the flag)."""
    try:
        return sims.tick_count(duration_s, dt)
    except ValueError as exc:
        message = str(exc)
        if message.startswith("duration_s"):
            message = name + message[len("duration_s"):]
        raise ParameterError(name, message) from None



def rollout_memory(n_seg: int, n_batch: int, n_records: int, coupling: str) -> dict:
    """What a rollout of ``n_batch`` tentacles x ``n_seg`` segments recording ``n_records``
    samples holds at its peak [bytes], by part: records, state and compiling the loop
    (:func:`program_bytes`)."""
    return {"records": float(RECORD_SAMPLE_BYTES) * n_seg * n_batch * n_records,
            "state": float(STATE_BYTES) * n_seg * n_batch,
            "compiling the loop": program_bytes(n_seg, coupling)}


def check_memory(parts: dict, what: str, advice: str = "simulate fewer segments or tentacles, or a shorter run") -> None:
    """``ValueError`` before anything is allocated when ``parts`` (name -> bytes) add up to more
    than :data:`MEMORY_FRACTION` of the memory the machine has available; the message names the
    largest parts."""
    need = sum(parts.values())
    have = sims.internal.available_memory_bytes()
    if have is None or need <= MEMORY_FRACTION * have:
        return
    largest = sorted(parts.items(), key=lambda item: -item[1])
    detail = ", ".join(f"{name} {_gib(value)}" for name, value in largest if value >= 0.01 * need)
    raise ValueError(f"{what} needs about {_gib(need)}, and this machine has {_gib(have)} available, of which a run "
                     f"may take {MEMORY_FRACTION:.0%} ({detail}): {advice}")


def _gib(n_bytes: float) -> str:
    gib = n_bytes / 2**30
    return f"{gib:,.0f} GiB" if gib >= 1000 else f"{gib:.3g} GiB"


class TentacleTrace(NamedTuple):
    """What :func:`tentacle_rollout` returns (NumPy arrays).

    Attributes:
        t: sample times [s], ``(R,)``.
        x, q, x_m, u_c, duty, theta: ``(R, S, B)``: measured angle [rad], true angle [rad],
            reference-model angle [rad], nominal input [duty units], duty [%], theta [-].
        n_ticks, dt, record_every: ticks simulated, tick [s], decimation.
        payload_kg: the coordinator's payload estimate ``dm_hat`` [kg] at the end, ``(B,)``, where
            one ran (``payload``), else None.
    """

    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    x_m: np.ndarray
    u_c: np.ndarray
    duty: np.ndarray
    theta: np.ndarray
    n_ticks: int
    dt: float
    record_every: int
    payload_kg: np.ndarray | None = None


class _Fixed(NamedTuple):
    """Loop invariants; per-segment pytrees are tuples of S (one per segment, leaves ``(B,)``)."""

    ctrl_params: tuple
    models: tuple
    geometry: Geometry
    setpoints: jnp.ndarray  # (T_c, S, B)
    feedforward: jnp.ndarray | None = None  # u_ff (T_c, S, B), the second channel, or None
    geometry_after: Geometry | None = None  # the plant's geometry from switch_tick on, or None
    switch_tick: jnp.ndarray | None = None  # int32 scalar
    payload: object = None  # the coordinator's payload estimate (tentacle.PayloadAdaptation, (T_c, S, B)), or None


def _tick(controller, coupling: str, switched: bool, every: int, fixed: _Fixed, carry, noise):
    """One tick of every segment of every tentacle. ``carry`` is a tuple of S
    ``(ControllerState, PlantState)`` pairs: per-segment arrays, never stacked inside the
    loop (see :func:`tentacle._dynamics.coupling_terms`)."""
    n_seg = len(carry)
    tick = carry[0][0].tick
    row = jnp.minimum(tick // every, fixed.setpoints.shape[0] - 1)
    u_rows = jax.lax.dynamic_index_in_dim(fixed.setpoints, row, 0, keepdims=False)
    ff_rows = (None if fixed.feedforward is None
               else jax.lax.dynamic_index_in_dim(fixed.feedforward, row, 0, keepdims=False))
    outs, ctrls, moments, lines, drifts = [], [], [], [], []
    for i in range(n_seg):
        ctrl_state, plant_state = carry[i]
        model = fixed.models[i]
        y = plant_state.x + model.params.noise_std_rad * noise[i]
        obs = segment.SegmentObs(u_rows[i], y) if ff_rows is None else segment.SegmentObs(u_rows[i], y, ff_rows[i])
        out, ctrl = controller.step(fixed.ctrl_params[i], ctrl_state, obs)
        moment, line, drift = sims.plant_actuate(model, plant_state, out.duty, tick, switched)
        outs.append((y, plant_state.x, out.x_m, out.u_c, out.duty, out.theta))
        ctrls.append(ctrl)
        moments.append(moment)
        lines.append(line)
        drifts.append(drift)
    q = [c[1].x for c in carry]
    v = [c[1].v for c in carry]
    if coupling != "none":
        free = [sims.plant_core_step(fixed.models[i], q[i], v[i], moments[i])[1] for i in range(n_seg)]
        gain_v = [fixed.models[i].gam[1] for i in range(n_seg)]
        b = [fixed.models[i].params.b for i in range(n_seg)]
        dt = fixed.models[0].dt_s
        geo = fixed.geometry
        if fixed.geometry_after is not None:  # e.g. a payload that changes mid-run
            geo = jax.tree.map(lambda before, after: jnp.where(tick >= fixed.switch_tick, after, before), geo,
                               fixed.geometry_after)
        correction = tick_coupling(geo, q, v, free, gain_v, b, dt, coupling, token=tick >= 0)
        moments = [moments[i] + correction[i] for i in range(n_seg)]
    new = []
    for i in range(n_seg):
        model = fixed.models[i]
        x_next, v_next = sims.plant_core_step(model, q[i], v[i], moments[i])
        new.append((ctrls[i], sims.PlantState(x_next, v_next, drifts[i], lines[i], carry[i][1].noise_seed)))
    signals = tuple(jnp.stack([o[k] for o in outs]) for k in range(len(RECORDED)))
    return tuple(new), signals


def _coordinated_tick(controller, coupling: str, switched: bool, every: int, fixed: _Fixed, state, noise):
    """:func:`_tick` with the coordinator's payload estimate in the loop (:mod:`tentacle._payload`):
    ``state = (carry, coordinator)``, ``coordinator`` ``()`` without one, else ``(dm_hat,
    pending, held)`` ``(B,)`` each [kg]. Each tick adds the errors' share to ``dm_hat``; each
    update (every ``every`` ticks) applies the estimate of the update before it (the telemetry
    of a 10-tick batch arrives after the batch), ``u_ff + held s``."""
    carry, coordinator = state
    if fixed.payload is None:
        carry, signals = _tick(controller, coupling, switched, every, fixed, carry, noise)
        return (carry, coordinator), signals
    estimate, pending, held = coordinator
    tick = carry[0][0].tick
    row = jnp.minimum(tick // every, fixed.setpoints.shape[0] - 1)
    at = lambda a: jax.lax.dynamic_index_in_dim(a, row, 0, keepdims=False)  # noqa: E731
    update = tick % every == 0
    held = jnp.where(update, pending, held)
    pending = jnp.where(update, estimate, pending)
    p = fixed.payload
    u_ff = at(fixed.feedforward) + held * at(p.sensitivity)
    now = fixed._replace(setpoints=at(fixed.setpoints)[None], feedforward=u_ff[None], payload=None)
    carry, signals = _tick(controller, coupling, switched, every, now, carry, noise)
    error = signals[RECORDED.index("x_m")] - signals[RECORDED.index("x")]  # what the telemetry reports
    estimate = jnp.clip(estimate + payload_increment(at(p.weights), error, p.gain, fixed.models[0].dt_s), p.low, p.high)
    return (carry, (estimate, pending, held)), signals


def _chunk(controller, coupling, switched, setpoint_every, every, capacity, fixed, carry, counts):
    """Up to ``capacity`` blocks of ``every`` ticks, the first tick of each recorded; the
    sensor noise of a block is drawn in one vectorized pass (see :mod:`sims._rollout`).
    ``counts = (n_blocks, last_ticks)`` (traced) say how many blocks run and how many
    ticks the last one has, so one program serves runs of similar lengths and the end
    of a run (:func:`sims.internal.chunk_plan`); the records are ``(capacity, S, B)``.

    With full coupling the tick appears once in the program: the recorded first tick runs
    in the same inner loop as the others, its signals kept in the carry (a select per
    signal and tick). Traced a second time outside the loop, as for the other couplings,
    the large full-model tick doubles its compile time (B = 1000: 13.6-16.5 s -> 11.6-12.2
    s, runtime unchanged); the small gravity tick runs 30 % slower with the selects (the
    signals of every tick must then be materialized), so it keeps the second trace.
    """
    n_blocks, last_ticks = counts
    tick_fn = functools.partial(_coordinated_tick, controller, coupling, switched, setpoint_every, fixed)
    seeds = jnp.stack([c[1].noise_seed for c in carry[0]])  # (S, B), fixed for the run
    offsets = jnp.arange(every, dtype=jnp.int32)

    def block_noise(c):
        return sims.sensor_noise(seeds, (c[0][0][0].tick + offsets)[:, None, None])

    def tick_keeping_the_first(noise):
        def step(k, state):
            c, kept = state
            c, signals = tick_fn(c, noise[k])
            return c, tuple(jnp.where(k == 0, new, old) for new, old in zip(signals, kept))
        return step

    def block(i, state):
        c, records = state
        noise = block_noise(c)
        ticks_here = jnp.where(i == n_blocks - 1, last_ticks, every)
        if coupling in ("full", "distributed"):  # the large ticks: traced once (see above)
            empty = tuple(jnp.zeros(seeds.shape, jnp.float32) for _ in RECORDED)
            c, signals = jax.lax.fori_loop(0, ticks_here, tick_keeping_the_first(noise), (c, empty))
        else:
            c, signals = tick_fn(c, noise[0])
            if every > 1:
                c = jax.lax.fori_loop(1, ticks_here, lambda k, c: tick_fn(c, noise[k])[0], c)
        return c, tuple(rec.at[i].set(sig) for rec, sig in zip(records, signals))

    records = tuple(jnp.zeros((capacity,) + seeds.shape, jnp.float32) for _ in RECORDED)
    return jax.lax.fori_loop(0, n_blocks, block, (carry, records))


def _spec(ndim: int):
    return P() if ndim == 0 else P(*([None] * (ndim - 1)), "batch")


@functools.lru_cache(maxsize=32)
def _compiled(controller, coupling, switched, setpoint_every, every, capacity, n_shards, treedef, ndims,
              processes: int = 1):
    def body(fixed, carry, counts):
        return _chunk(controller, coupling, switched, setpoint_every, every, capacity, fixed, carry, counts)

    options = sims.internal.CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
    if n_shards == 1:
        return jax.jit(body, donate_argnums=1, compiler_options=options)
    fixed_specs, carry_specs = jax.tree.unflatten(treedef, [_spec(nd) for nd in ndims])
    out_specs = (carry_specs, tuple(P(None, None, "batch") for _ in RECORDED))
    mesh = sims.internal.batch_mesh(n_shards)
    mapped = jax.shard_map(body, mesh=mesh, in_specs=(fixed_specs, carry_specs, (P(), P())), out_specs=out_specs,
                           check_vma=False)
    return jax.jit(mapped, donate_argnums=1, compiler_options=options)


def _joined(parts):
    """The parts of a batch (on its last axis) as one array; one part as it is (a device array,
    or a global one in a job of several processes)."""
    return parts[0] if len(parts) == 1 else np.concatenate([np.asarray(p) for p in parts], axis=-1)


def segment_columns(tree):
    """Per-segment leaves ``(S,)`` as columns ``(S, 1)``, shared by every tentacle of a batch
    (scalars stay scalars): the form :func:`tentacle_rollout` broadcasts to ``(S, B)``."""
    return jax.tree.map(lambda a: np.asarray(a)[:, None] if np.ndim(a) == 1 else np.asarray(a), tree)


def _full(tree, shape):
    """Every leaf broadcast to ``shape`` (the ``(S, B)`` batch), as float32 NumPy (host-side:
    eager JAX ops here would each compile a program of their own, about 0.05 s apiece)."""
    return jax.tree.map(lambda a: np.broadcast_to(np.asarray(a, np.float32), shape), tree)


def _full_geometry(geometry: Geometry, shape) -> Geometry:
    """``geometry``'s per-segment leaves as :func:`_full` ``(S, B)``, gravity ``(3, B)`` (batch last)."""
    gravity = np.asarray(geometry.gravity, np.float32)
    gravity = np.broadcast_to(gravity.reshape((3,) + (1,) * (gravity.ndim == 1)), (3, shape[1]))
    return geometry._replace(**{f: _full(getattr(geometry, f), shape) for f in Geometry._fields
                                if f != "gravity"}, gravity=gravity)


def tentacle_rollout(ctrl_params: segment.ControllerParams, plant_params: sims.PlantParams, geometry: Geometry,
                     setpoints, setpoint_every: int, duration_s: float, *, coupling: str = "full", seed: int = 0,
                     record_hz: float = segment.RECORD_HZ_PAPER, pwm: str = "averaged", chunk_s: float | None = None,
                     shards: int | None = None, progress=None, feedforward=None,
                     controller: segment.SegmentController | None = None, geometry_after: Geometry | None = None,
                     switch_s: float | None = None, noise_seeds=None, payload=None) -> TentacleTrace:
    """Simulate B tentacles of S segments under MRAC on the coordinator's setpoints.

    Args:
        ctrl_params, plant_params: per segment and tentacle, each leaf ``(S, B)`` or
            broadcastable to it (``(S, 1)``, scalars).
        geometry: :class:`tentacle.Geometry`, leaves ``(S, B)`` (gravity ``(3,)``).
        setpoints: u_c [duty units], ``(T_c, S)`` or ``(T_c, S, B)``, one row per coordinator
            update, held for ``setpoint_every`` ticks (the last row after the end).
        duration_s: simulated time [s]; ``coupling``: ``full``, ``gravity`` or ``none``.
        shards: equal parts to split the tentacles into (default: one per
            :data:`MIN_TENTACLES_PER_SHARD` tentacles, up to the devices JAX sees; a count that
            does not divide ``B`` runs one part). On CPU each part runs in its own thread on one
            single-device program (one device per core); on accelerators the parts are the
            devices, under ``shard_map``. In a
            multi-process job (:mod:`sims._distributed`) the tentacles are split over every
            device of every process (``B`` must be a multiple of their number) and the
            trace is gathered, whole, on every process.
        progress: called as ``progress(done_s, total_s)`` after each chunk.
        feedforward: the second channel u_ff [duty units], shaped as ``setpoints``, or None.
        controller: the segments' (a u_c controller: :func:`segment.mrac`, the default, or
            :func:`segment.adaptive_mrac`, which the laws beyond the MIT rule and u_ff need).
        geometry_after, switch_s: the plant's geometry from ``switch_s`` [s] on (the first tick
            at or after it), shaped as ``geometry`` (a payload that changes mid-run; the
            setpoints stay what they are; the coupling feels it, ``none`` feels no geometry); both or
            neither (default: no switch, the run unchanged).
        noise_seeds: uint32 sensor-noise seeds ``(S, B)`` instead of ``seed``'s (the same noise
            for runs that should differ only in their controllers), or None.
        payload: the coordinator's payload estimate in the loop (a
            :class:`tentacle.PayloadAdaptation`, its rows shaped as ``setpoints``, its gain and
            bounds scalars or ``(B,)``; it corrects ``feedforward``, which it needs), or None.
    """
    if coupling not in COUPLINGS:
        raise ValueError(f"unknown coupling {coupling!r}; choose one of {', '.join(COUPLINGS)}")
    if pwm not in sims.PWM_MODES:
        raise ValueError(f"pwm must be one of {sims.PWM_MODES}, got {pwm!r}")
    seed = check_seed(seed)
    dt = float(np.asarray(ctrl_params.dt_s).reshape(-1)[0])
    n_ticks = sims.tick_count(duration_s, dt)
    every = max(1, int(round(1.0 / (check_positive("record_hz", record_hz) * dt))))
    setpoints = np.asarray(setpoints, np.float32)
    if setpoints.ndim not in (2, 3) or setpoints.shape[0] < 1:
        raise ValueError(f"setpoints must be (T_c, S) or (T_c, S, B) with T_c >= 1, got shape {setpoints.shape}")
    setpoint_every = check_positive_int("setpoint_every", setpoint_every)
    n_seg = setpoints.shape[1]
    per_segment = jax.tree.leaves((ctrl_params, plant_params, geometry._replace(gravity=0.0)))
    n_batch = int(np.broadcast_shapes(*(np.shape(a) for a in per_segment), (n_seg, 1),
                                      setpoints.shape[1:] if setpoints.ndim == 3 else ())[-1])
    check_memory(rollout_memory(n_seg, n_batch, -(-n_ticks // every), coupling),
                 f"a rollout of {n_batch} tentacles x {n_seg} segments over {n_ticks * dt:g} s")
    shape = (n_seg, n_batch)
    if setpoints.ndim == 2:
        setpoints = setpoints[:, :, None]
    setpoints = np.broadcast_to(setpoints, setpoints.shape[:2] + (n_batch,))
    if feedforward is not None:
        feedforward = np.asarray(feedforward, np.float32)
        feedforward = feedforward[:, :, None] if feedforward.ndim == 2 else feedforward
        feedforward = np.broadcast_to(feedforward, setpoints.shape)
    ctrl_params, plant_params = _full(ctrl_params, shape), _full(plant_params, shape)
    if (geometry_after is None) != (switch_s is None):
        raise ParameterError("switch_s", "switch_s and geometry_after go together: give both or neither")
    switch_tick = None if switch_s is None else np.int32(round(check_positive("switch_s", switch_s) / dt))
    geometry = _full_geometry(geometry, shape)
    geometry_after = None if geometry_after is None else _full_geometry(geometry_after, shape)
    controller = segment.mrac() if controller is None else controller
    if controller.reference_kind != "u_c":
        raise ValueError(f"the segments run a u_c controller on the coordinator's setpoints, got {controller.name!r}")
    prepared = sims.internal.prepare(controller, ctrl_params, plant_params, np.uint32(check_seed(seed)))
    models, (ctrl_state, plant_state) = jax.tree.map(np.asarray, prepared)
    if noise_seeds is not None:
        plant_state = plant_state._replace(noise_seed=np.broadcast_to(np.asarray(noise_seeds, np.uint32), shape))

    def split(tree, i):
        # Leaves are (S, B), or (k, S, B) with a component or time axis first (Phi, Gamma,
        # the dead-time and x_m rings), or shared scalars (the tick counter). Host-side, as _full.
        return jax.tree.map(lambda a: {2: lambda: a[i], 3: lambda: a[:, i]}.get(np.ndim(a), lambda: np.array(a))(), tree)

    carry = tuple((split(ctrl_state, i), split(plant_state, i)) for i in range(n_seg))
    coordinator = ()
    if payload is not None:
        if feedforward is None:
            raise ParameterError("payload", "the payload estimate corrects the second channel: give feedforward too")
        rows = lambda a: np.broadcast_to(np.asarray(a, np.float32).reshape(  # noqa: E731
            np.shape(a) + (1,) * (3 - np.ndim(a))), setpoints.shape)
        per_tentacle = lambda a: np.broadcast_to(np.asarray(a, np.float32), (n_batch,))  # noqa: E731
        payload = type(payload)(rows(payload.sensitivity), rows(payload.weights), per_tentacle(payload.gain),
                                per_tentacle(payload.low), per_tentacle(payload.high))
        coordinator = tuple(np.zeros(n_batch, np.float32) for _ in range(3))
    carry = (carry, coordinator)
    fixed = _Fixed(tuple(split(ctrl_params, i) for i in range(n_seg)), tuple(split(models, i) for i in range(n_seg)),
                   geometry, setpoints, feedforward, geometry_after, switch_tick, payload)
    processes = jax.process_count()
    if processes > 1:
        n_shards = len(jax.devices())
        if n_batch % n_shards:
            raise ValueError(f"a job of {processes} processes splits the tentacles over its {n_shards} devices: "
                             f"{n_batch} tentacles do not divide evenly")
    else:
        devices = len(jax.local_devices())
        n_shards = shards or max(1, min(devices, n_batch // MIN_TENTACLES_PER_SHARD))
        if n_batch % n_shards:
            n_shards = 1
    leaves, treedef = jax.tree.flatten((fixed, carry))
    ndims = tuple(jnp.ndim(leaf) for leaf in leaves)
    if processes > 1:  # every process holds the whole inputs; each keeps the slices of its devices
        specs = jax.tree.unflatten(treedef, [_spec(nd) for nd in ndims])
        fixed, carry = sims.internal.distributed.to_global((fixed, carry), sims.internal.batch_mesh(n_shards), specs)
    total_blocks = -(-n_ticks // every)
    chunk_blocks = total_blocks
    if chunk_s is not None:
        chunk_blocks = max(1, min(chunk_blocks, int(round(check_positive("chunk_s", chunk_s) / (every * dt)))))
    plan = sims.internal.chunk_plan(n_ticks, every, chunk_blocks)
    capacity = sims.internal.plan_capacity(plan, n_seg * n_batch)  # one program for the whole run, as sims.rollout
    # One process on CPU: the parts run in threads on one single-device program (sims.internal.run_parts);
    # accelerators, and a job of several processes: one program partitioned over the devices.
    threaded = sims.internal.threaded_parts()
    parts = n_shards if threaded else 1
    run = _compiled(controller, coupling, pwm == "switched", int(setpoint_every), every, capacity,
                    1 if threaded else n_shards, treedef, ndims, processes)
    fixed_parts, carries = [fixed], [carry]  # a job's global arrays stay whole
    if parts > 1:
        fixed_parts = [sims.internal.batch_part(fixed, k, parts) for k in range(parts)]
        carries = [sims.internal.batch_part(carry, k, parts) for k in range(parts)]
    pieces, done = [], 0
    for n_blocks, last_ticks in plan:
        counts = (np.int32(n_blocks), np.int32(last_ticks))
        if processes > 1:
            counts = sims.internal.distributed.to_global(counts, sims.internal.batch_mesh(n_shards), (P(), P()))
        outs = sims.internal.run_parts(run, [(f, c, counts) for f, c in zip(fixed_parts, carries)])
        carries = [c for c, _ in outs]
        pieces.append(tuple(_joined([r[k] for _, r in outs]) for k in range(len(RECORDED))))
        done += every * (n_blocks - 1) + last_ticks
        if progress is not None:
            progress(done * dt, n_ticks * dt)
    if processes > 1:
        pieces = sims.internal.distributed.gather(pieces)
    fields = [np.concatenate([np.asarray(p[k]) for p in pieces], axis=0)[:total_blocks] for k in range(len(RECORDED))]
    estimate = None
    if payload is not None:
        estimate = _joined([c[1][0] for c in carries])
        estimate = np.asarray(estimate if processes == 1 else sims.internal.distributed.gather(estimate), float)
    return TentacleTrace(np.arange(fields[0].shape[0]) * every * dt, *fields, n_ticks=n_ticks, dt=dt,
                         record_every=every, payload_kg=estimate)
