"""Batched closed-loop rollouts: ``lax.scan`` over 1 kHz ticks, batched over actuators.

The loop per tick, for every actuator at once (the laws are elementwise, so the
single-segment step runs a whole batch; buffers are time-first)::

    r(n) = reference.value(n dt);  y(n) = plant.measure(...)
    output, ctrl_state = controller.step(ctrl_params, ctrl_state, SegmentObs(r, y))
    plant_state = plant.step(plant_model, plant_state, output.duty, n)

The tick counter ``n`` is shared by all actuators, so ring-buffer writes are row
updates in place. Repeats and parameter grids are flattened into the batch.

Recording is decimated: one sample every ``round(1 / (record_hz dt))`` ticks (40 Hz
by default, as the paper logged), so a trace takes ``N * T / decimation`` memory.
Long runs are cut into equal chunks (for a progress bar); one compiled program runs them
all, the shorter last chunk and a final partial block included (their counts are traced),
so exactly ``duration_s`` is simulated, and runs of similar lengths share it
(:func:`sims._chunks.chunk_capacity`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from segment import (
    RECORD_HZ_PAPER,
    ControllerParams,
    ControllerState,
    SegmentController,
    SegmentObs,
    SegmentTrace,
    duty_to_shifted,
    make_trace,
)
from segment.internal import as_float_array, check_positive, check_seed, leading_size

from . import _distributed, _plant
from ._chunks import chunk_plan, plan_capacity
from ._plant import PWM_MODES, PlantParams
from ._references import batch_reference, check_reference
from ._shards import batch_mesh, batch_specs, local_rows, pad_batch, padded_size, shard_count

#: XLA options for the loop on CPU: LLVM otherwise keeps to 256-bit vectors even where
#: the CPU has AVX-512 (measured 5 % faster on this machine's Sapphire Rapids cores;
#: no effect where the CPU lacks it).
CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}
#: Fields a trace records, each ``(N, R)``.
TRACE_FIELDS = ("reference", "x", "x_m", "u_c", "duty", "theta")


class Trace(NamedTuple):
    """The result of :func:`rollout` (NumPy arrays).

    Attributes:
        t: sample times [s], ``(R,)``.
        reference, x, x_m, u_c, duty, theta: recorded signals, ``(N, R)``: the
            reference (u_c [duty units] or x_d [rad]), measured angle [rad], model
            angle [rad], nominal input [duty units], duty [%], adaptive gain [-].
        rms_model_error: RMS of ``y - x_m`` over the recorded samples [rad], ``(N,)``
            (the paper's metric, from its 40 Hz log).
        rms_reference_error: RMS of ``y - r`` over the recorded samples [rad],
            ``(N,)`` (meaningful for angle references).
        theta_range: min and max recorded theta, ``(N, 2)``.
        duty_saturated: fraction of recorded samples with the duty at a clamp, ``(N,)``.
        final_x: true plant angle at the end [rad], ``(N,)``.
        n_ticks: ticks simulated; ``dt``: tick [s]; ``record_every``: decimation.
        actuators: the population indices of the recorded rows, ``(N_rows,)``: all of
            them, except in a multi-process run with ``gather=False``, where each
            process holds its own shard's rows (the metrics always cover everyone).
    """

    t: np.ndarray
    reference: np.ndarray
    x: np.ndarray
    x_m: np.ndarray
    u_c: np.ndarray
    duty: np.ndarray
    theta: np.ndarray
    rms_model_error: np.ndarray
    rms_reference_error: np.ndarray
    theta_range: np.ndarray
    duty_saturated: np.ndarray
    final_x: np.ndarray
    n_ticks: int
    dt: float
    record_every: int
    actuators: np.ndarray | None = None

    def to_segment_trace(self, segments=None, experiment=0) -> SegmentTrace:
        """The recorded input and measured angle in the shared trace schema (:mod:`segment._trace`).

        ``u = duty - 50`` [shifted duty units], ``x`` the measured angle [rad];
        ``segments`` gives the ids (default ``0 .. N-1``), ``experiment`` one id or ``(N,)``.
        """
        n, r = self.x.shape
        ids = (np.arange(n) if self.actuators is None else self.actuators) if segments is None else np.asarray(segments)
        if ids.shape != (n,):
            raise ValueError(f"segments must have {n} ids, got shape {ids.shape}")
        exp = np.broadcast_to(np.asarray(experiment), (n,))
        return make_trace(np.tile(self.t, n), duty_to_shifted(self.duty).ravel(), self.x.ravel(),
                          np.repeat(ids, r), np.repeat(exp, r), source="simulated trace")


class _Carry(NamedTuple):
    ctrl: ControllerState
    plant: _plant.PlantState


def _tick(controller: SegmentController, switched: bool, ctrl_params, model, reference, dt, carry: _Carry, inputs):
    """One tick for the whole batch; ``inputs`` = (r, noise): this tick's reference
    (``None`` to evaluate it here, see :func:`_chunk`) and unit sensor noise."""
    r, noise = inputs
    tick = carry.ctrl.tick
    if r is None:
        r = reference.value(tick.astype(jnp.float32) * dt)
    y = carry.plant.x + model.params.noise_std_rad * noise  # == plant.measure(model, state, tick)
    out, ctrl = controller.step(ctrl_params, carry.ctrl, SegmentObs(r, y))
    plant = _plant.step(model, carry.plant, out.duty, tick, switched)
    return _Carry(ctrl, plant), (r, y, out.x_m, out.u_c, out.duty, out.theta)


#: The tick counter is int32 (shared by the batch); a run must end before it wraps.
MAX_TICKS = 2**31 - 1
#: Bytes a recorded sample of one actuator costs: the trace's float32 fields, on the device
#: and again on the host.
RECORD_BYTES = 2 * 4 * len(TRACE_FIELDS)


def tick_count(duration_s, dt) -> int:
    """The ticks a run of ``duration_s`` [s] takes at ``dt`` [s]; ``ValueError`` for less than
    one tick or more than the int32 tick counter holds (:data:`MAX_TICKS`)."""
    duration_s = float(as_float_array("duration_s", duration_s))
    n_ticks = round(duration_s / float(dt))
    if n_ticks < 1:
        raise ValueError(f"duration_s = {duration_s:g} s is shorter than one tick (dt = {float(dt):g} s)")
    if n_ticks > MAX_TICKS:
        raise ValueError(f"duration_s = {duration_s:g} s is {n_ticks} ticks; the tick counter holds at most "
                         f"{MAX_TICKS} ({MAX_TICKS * float(dt) / 86400:.1f} days at dt = {float(dt):g} s)")
    return int(n_ticks)


def available_memory_bytes() -> int | None:
    """Memory the system has available now [bytes] (``MemAvailable`` of ``/proc/meminfo``;
    ``None`` where it cannot say: no such file, or a line it cannot read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_trace_memory(n: int, n_records: int) -> None:
    """``ValueError`` before allocating when the records of ``n`` actuators x ``n_records``
    samples need more memory than the machine has available."""
    need = RECORD_BYTES * int(n) * int(n_records)
    have = available_memory_bytes()
    if have is not None and need > have:
        raise ValueError(f"recording {n} actuators x {n_records} samples needs about {need / 2**30:.3g} GiB, "
                         f"and this machine has {have / 2**30:.3g} GiB available: shorten the run, record at a "
                         f"lower rate or simulate fewer actuators")


def noise_seeds(seed, n: int):
    """The per-actuator sensor-noise seeds (uint32, ``(n,)``) a rollout with ``seed`` uses."""
    return _seed_bits(jax.random.key(seed), n)


@functools.partial(jax.jit, static_argnums=1)
def _seed_bits(key, n: int):
    # one program (eagerly, the bits' four operations compile one each: a segment node's start)
    return jax.random.bits(key, (n,), jnp.uint32)


def prepare(controller: SegmentController, ctrl_params, plant_params, seed):
    """The plants discretized on the host (:func:`sims.discretize_on_host`: no matrix
    exponential to compile) and the initial ``(ControllerState, PlantState)`` of a batch
    of any shape (``(N,)`` actuators here, ``(S, B)`` segments of tentacles in
    :func:`tentacle.tentacle_rollout`): one small compiled program per controller and
    shape. The sensor-noise seeds are :func:`noise_seeds` of ``seed``, in C order."""
    shape = np.shape(plant_params.a1)
    models = _plant.discretize_on_host(plant_params, np.broadcast_to(np.asarray(ctrl_params.dt_s, np.float32), shape))
    return models, _initial_state(controller, ctrl_params, models, seed)


@functools.partial(jax.jit, static_argnames=("controller",))
def _initial_state(controller: SegmentController, ctrl_params, models, seed):
    shape = models.params.a1.shape
    batched = ctrl_params._replace(theta_init=jnp.broadcast_to(ctrl_params.theta_init, shape))
    seeds = noise_seeds(seed, math.prod(shape)).reshape(shape)
    return _Carry(controller.init(batched), _plant.init(models, seeds))


def _chunk(controller, switched, every, capacity, ctrl_params, models, carry, reference, dt, counts):
    """Up to ``capacity`` blocks of ``every`` ticks; the first tick of each block is recorded.

    ``counts = (n_blocks, last_ticks)`` (traced int32 scalars) say how many blocks this
    chunk runs and how many ticks its last block has (``every`` but at the end of a
    run): one compiled program serves every duration whose chunks fit in ``capacity``
    (:func:`sims._chunks.chunk_capacity`), the leftover blocks and a final partial block included.
    The records are ``(capacity, N)`` per field; rows past ``n_blocks`` stay 0.

    Per block, the sensor noise of all its ticks (a hash per sample) is computed in
    one vectorized pass and read row by row by the tick loop: inside a loop body XLA on
    CPU often recomputes a cheap value in each of its consumers instead of storing
    it once, and a hash left inside the tick was evaluated several times per tick.
    A reference that is a table lookup (``per_tick``: knob, steps, samples) is read
    inside the tick instead: a shared scalar index makes that a few contiguous row
    reads, where the per-block form is a gather of rows (measured 20 % of the whole
    loop for the knob). A sine is evaluated per block, like the noise. Nothing is
    accumulated per tick; metrics come from the recorded samples, as the paper
    computed them from its 40 Hz log.
    """
    n_blocks, last_ticks = counts
    tick_fn = functools.partial(_tick, controller, switched, ctrl_params, models, reference, dt)
    offsets = jnp.arange(every, dtype=jnp.int32)
    per_tick = type(reference).per_tick

    def row(rows, k):
        return jax.tree.map(lambda a: a[k], rows)

    def block_inputs(c: _Carry):
        ticks = c.ctrl.tick + offsets
        r = None if per_tick else reference.value(ticks.astype(jnp.float32) * dt)
        return r, _plant.sensor_noise(c.plant.noise_seed, ticks[:, None])  # None: read in the tick

    def block(i, state):
        c, records = state
        rows = block_inputs(c)
        c, signals = tick_fn(c, row(rows, 0))
        if every > 1:
            ticks_here = jnp.where(i == n_blocks - 1, last_ticks, every)
            c = jax.lax.fori_loop(1, ticks_here, lambda k, c: tick_fn(c, row(rows, k))[0], c)
        return c, tuple(rec.at[i].set(sig) for rec, sig in zip(records, signals))

    # every recorded signal is one float32 per actuator, as the plant's angle
    records = tuple(jnp.zeros((capacity,) + carry.plant.x.shape, jnp.float32) for _ in TRACE_FIELDS)
    return jax.lax.fori_loop(0, n_blocks, block, (carry, records))  # records: tuple of (capacity, N)


@functools.lru_cache(maxsize=64)
def _compiled_chunk(controller, switched: bool, every: int, capacity: int, n_shards: int, treedef, ndims: tuple,
                    processes: int = 1):
    """The jitted chunk for one configuration, cached so repeated calls never retrace.

    With ``n_shards > 1`` the batch is split over that many devices with ``shard_map``:
    every shard runs the same scan on its own actuators with no communication, one
    shard per CPU core (see :func:`sims.configure_host_devices`). In a job of several
    ``processes`` the mesh spans all of their devices (:mod:`sims._distributed`).
    """
    def body(fixed, carry, counts):
        ctrl_params, models, reference, dt = fixed
        return _chunk(controller, switched, every, capacity, ctrl_params, models, carry, reference, dt, counts)

    options = CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
    if n_shards == 1:
        return jax.jit(body, donate_argnums=1, compiler_options=options)
    mesh = batch_mesh(n_shards)
    fixed_specs, carry_specs = batch_specs(treedef, ndims)
    out_specs = (carry_specs, tuple(P(None, "batch") for _ in TRACE_FIELDS))
    mapped = jax.shard_map(body, mesh=mesh, in_specs=(fixed_specs, carry_specs, (P(), P())), out_specs=out_specs,
                           check_vma=False)
    return jax.jit(mapped, donate_argnums=1, compiler_options=options)


def _as_float32(tree):
    """Floating leaves as float32 NumPy arrays (integer leaves, such as step counts, stay as they
    are); cast on the host, where JAX would compile a conversion for every shape."""
    def cast(leaf):
        leaf = np.asarray(leaf)
        return leaf.astype(np.float32) if np.issubdtype(leaf.dtype, np.floating) else leaf
    return jax.tree.map(cast, tree)


def _check_shared_or_batched(ctrl_params, n: int) -> None:
    """Controller fields are scalars (shared by the batch) or one value per actuator."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(ctrl_params):
        shape = jnp.shape(leaf)
        if shape not in ((), (n,)):
            name = "ctrl_params" + jax.tree_util.keystr(path)
            raise ValueError(f"mismatched batch sizes: {name} has shape {shape}, plant_params has {n} actuators")


def _check_inputs(controller, ctrl_params, plant_params, reference, duration_s, record_hz, pwm):
    if not isinstance(controller, SegmentController):
        raise ValueError(f"controller must be a segment.SegmentController, got {type(controller).__name__}")
    if pwm not in PWM_MODES:
        raise ValueError(f"pwm must be one of {PWM_MODES}, got {pwm!r}")
    check_positive("duration_s", duration_s)
    check_positive("record_hz", record_hz)
    check_reference(reference)
    for name, tree in (("ctrl_params", ctrl_params), ("plant_params", plant_params)):
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            as_float_array(name + jax.tree_util.keystr(path), np.asarray(leaf))
    dts = check_positive("dt", np.asarray(ctrl_params.dt_s))
    if np.any(np.asarray(ctrl_params.gamma) < 0):
        raise ValueError("gamma must be >= 0")
    if dts.size and np.ptp(dts) > 0:
        raise ValueError("all actuators in one rollout must share the tick dt")
    return float(dts.reshape(-1)[0])


@functools.partial(jax.jit, static_argnames=("n", "total_blocks"))
def _metrics(fields, duty_min, duty_max, n: int, total_blocks: int):
    """On device, over the time-major records ``(R, N_padded)``: the Trace's metrics from
    their first ``total_blocks`` rows and ``n`` columns (the real actuators)."""
    signals = {k: v[:total_blocks, :n] for k, v in zip(TRACE_FIELDS, fields)}
    duty_min, duty_max = (limit if jnp.ndim(limit) == 0 else limit[:n] for limit in (duty_min, duty_max))

    def mean(values):
        # Summed row by row, in order: the result of each actuator then does not depend on how
        # many actuators share the reduction (a batch split over 1, 2 or P devices or processes
        # gives the same bits; XLA's own reduction regroups the sum with the batch width).
        total, _ = jax.lax.scan(lambda acc, row: (acc + row, None), jnp.zeros(values.shape[1:], values.dtype), values)
        return total / values.shape[0]

    def rms(error):
        return jnp.sqrt(mean(jnp.square(error)))

    duty = signals["duty"]
    at_clamp = ((duty <= duty_min) | (duty >= duty_max)).astype(jnp.float32)
    theta = signals["theta"]
    return (rms(signals["x"] - signals["x_m"]), rms(signals["x"] - signals["reference"]),
            jnp.stack([theta.min(axis=0), theta.max(axis=0)], axis=-1), mean(at_clamp))


def rollout(
    controller: SegmentController,
    ctrl_params: ControllerParams,
    plant_params: PlantParams,
    reference,
    duration_s: float,
    *,
    seed: int = 0,
    record_hz: float = RECORD_HZ_PAPER,
    full_rate: bool = False,
    pwm: str = "averaged",
    chunk_s: float | None = None,
    progress: Callable[[float, float], None] | None = None,
    on_chunk: Callable[[np.ndarray, dict], None] | None = None,
    shards: int | None = None,
    gather: bool = True,
) -> Trace:
    """Simulate N actuators in closed loop for ``duration_s`` seconds.

    Args:
        controller: ``segment.mrac()``, ``segment.inverse_dynamics()`` or
            ``segment.inverse_dynamics_mrac()``.
        ctrl_params: :class:`segment.ControllerParams` with leading axis ``(N,)``.
        plant_params: :class:`sims.PlantParams` with leading axis ``(N,)``.
        reference: a reference from :mod:`sims` (``sine``, ``steps``, ``knob``,
            ``samples``), batched ``(N, ...)`` or unbatched (shared by all).
        duration_s: simulated time [s].
        seed: sensor-noise seed (same seed, same run).
        record_hz: recording rate [Hz]; ignored with ``full_rate=True`` (every tick).
        pwm: ``"averaged"`` or ``"switched"`` (60 Hz ripple).
        chunk_s: split the run into chunks of about this length (for ``progress``).
        progress: called as ``progress(simulated_s, duration_s)`` after each chunk.
        on_chunk: called after each chunk as ``on_chunk(t, fields)`` with that chunk's
            sample times ``(R_chunk,)`` and a dict of :data:`TRACE_FIELDS` arrays
            ``(N, R_chunk)``, so a caller can persist a long run as it goes.
        shards: split the batch over this many CPU devices, each running its own
            actuators on its own core (default: as many devices as keep at least
            ``sims._shards.MIN_ACTUATORS_PER_SHARD`` actuators each). See
            :func:`sims.configure_host_devices`. In a multi-process job (see
            :mod:`sims._distributed`) the batch is split over every device of every
            process, each process simulating its own shard.
        gather: in a multi-process job, bring every process's recorded samples to every
            process (``False``: each keeps its own rows, :func:`local_rows`; ``on_chunk``
            always gets this process's rows only). Metrics are always gathered.

    Returns:
        A :class:`Trace`.

    Example: three fabricated actuators follow a 20 deg step under inverse dynamics + MRAC.

    >>> import numpy as np, segment, sims
    >>> plants = sims.sample_population(3, seed=0)
    >>> ctrl = segment.controller_params(gamma_paper=0.02, bm=segment.BM_STEP_PAPER)
    >>> trace = sims.rollout(segment.inverse_dynamics_mrac(), ctrl, plants, sims.step(segment.deg_to_rad(20.0)), 4.0)
    >>> trace.x.shape, trace.n_ticks  # 4 s at 1 kHz, recorded at 40 Hz
    ((3, 160), 4000)
    >>> bool(np.all(np.abs(segment.rad_to_deg(trace.x[:, -1]) - 20.0) < 1.0))  # within 1 deg after 4 s
    True

    Raises:
        ValueError: NaN/inf anywhere, ``dt <= 0``, ``gamma < 0``, mismatched batch
            sizes, an unknown reference type or PWM mode.
    """
    dt = _check_inputs(controller, ctrl_params, plant_params, reference, duration_s, record_hz, pwm)
    # The loop runs in float32 whatever jax_enable_x64 says (one precision, one compiled program).
    ctrl_params, plant_params, reference = (_as_float32(tree) for tree in (ctrl_params, plant_params, reference))
    n = leading_size(plant_params)
    _check_shared_or_batched(ctrl_params, n)
    reference = batch_reference(reference, n)
    if tuple(reference.batch_shape) != (n,):
        raise ValueError(f"mismatched batch sizes: {n} actuators but the reference has batch "
                         f"{tuple(reference.batch_shape)}")

    n_ticks = tick_count(duration_s, dt)
    every = 1 if full_rate else max(1, int(round(1.0 / (record_hz * dt))))
    total_blocks = -(-n_ticks // every)
    mine = local_rows(n, shards)
    chunk_blocks = total_blocks
    if chunk_s is not None:
        chunk_blocks = max(1, min(chunk_blocks, int(round(check_positive("chunk_s", chunk_s) / (every * dt)))))
    plan = chunk_plan(n_ticks, every, chunk_blocks)
    capacity = plan_capacity(plan, n)  # one program for every chunk, the shorter last one included
    # a process of a multi-process job holds its own rows, and everyone's only when gathering
    check_trace_memory(n if gather else len(mine), max(total_blocks, capacity))

    n_shards = shard_count(n, shards)
    n_padded = padded_size(n, n_shards)
    ctrl_params, plant_params, reference = pad_batch((ctrl_params, plant_params, reference), n, n_padded)
    # (the noise seeds of the first n actuators do not depend on n_padded: partitionable Threefry)
    models, carry = prepare(controller, ctrl_params, plant_params, jnp.uint32(check_seed(seed)))
    fixed = (ctrl_params, models, reference, np.float32(dt))
    leaves, treedef = jax.tree.flatten((fixed, carry))
    ndims = tuple(jnp.ndim(leaf) for leaf in leaves)
    processes = jax.process_count()
    if processes > 1:  # every process holds the whole (small) inputs; each keeps its own slices
        fixed, carry = _distributed.to_global((fixed, carry), batch_mesh(n_shards), batch_specs(treedef, ndims))
    pieces = []
    done = 0
    run = _compiled_chunk(controller, pwm == "switched", every, capacity, n_shards, treedef, ndims, processes)
    for n_blocks, last_ticks in plan:
        counts = (np.int32(n_blocks), np.int32(last_ticks))
        if processes > 1:
            counts = _distributed.to_global(counts, batch_mesh(n_shards), (P(), P()))
        carry, records = run(fixed, carry, counts)
        pieces.append(records)
        if on_chunk is not None:
            chunk_t = (done + np.arange(n_blocks) * every) * dt
            on_chunk(chunk_t, {k: v[:n_blocks].T for k, v in zip(TRACE_FIELDS, _rows(records, mine))})
        done += every * (n_blocks - 1) + last_ticks
        if progress is not None:
            progress(done * dt, n_ticks * dt)
    fields = pieces[0] if len(pieces) == 1 else [jnp.concatenate(p, axis=0) for p in zip(*pieces)]
    duty_limits = (np.asarray(ctrl_params.duty_min), np.asarray(ctrl_params.duty_max))  # host: fine on any mesh
    metrics = _metrics(fields, *duty_limits, n, total_blocks)
    if processes == 1:
        fields, metrics, final_x = jax.device_get((fields, metrics, carry.plant.x))
        fields, rows = [f[:, :n] for f in fields], range(n)
    else:
        metrics, final_x = _distributed.gather((metrics, carry.plant.x))
        fields, rows = ([f[:, :n] for f in _distributed.gather(fields)], range(n)) if gather else (
            _rows(fields, mine), mine)
    # Records are time-major on device; the Trace shows them actuator-major as views (no copy).
    fields = [f[:total_blocks].T for f in fields]
    return Trace(
        np.arange(total_blocks) * every * dt,
        *fields,
        *metrics,
        final_x[..., :n],
        n_ticks=n_ticks,
        dt=dt,
        record_every=every,
        actuators=np.arange(rows.start, rows.stop),
    )


def _rows(records, rows: range) -> list:
    """This process's columns ``rows`` of time-major records (global arrays in a job of several
    processes), as NumPy ``(R, len(rows))``."""
    if jax.process_count() == 1:
        return [f[:, rows.start:rows.stop] for f in jax.device_get(records)]
    out = []
    for f in records:
        first, values = _distributed.local_columns(f)
        out.append(values[:, rows.start - first:rows.stop - first])
    return out
