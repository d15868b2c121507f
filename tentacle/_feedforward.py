"""The coordinator's coupled feedforward: each segment's input from the whole tentacle's inverse dynamics.

The plant (:mod:`tentacle._dynamics`), per segment ``i`` with ``J_i = k_i / a1_i``::

    J q'' + D q' + K q + F_c(q, q', q'') = B m,     F_c = (M(q) - J) q'' + C(q, q') q' + G(q)
    <=>  q_i'' + a2_i q_i' + a1_i q_i = b_i (m_i - F_c,i / (b_i J_i))

with ``m_i`` the segment's effective input [duty units]: ``theta_i u_c,i`` through its valves
(chamber asymmetry, a bias, drift), ``d_i`` later (its dead time). The segment runs MRAC on the
coordinator's u_c: ``duty = theta u_c + 50``, its reference model ``x_m = R u_c`` (``x_m'' = -a1m
x_m - a2m x_m' + b_m u_c``) and the MIT rule ``theta' = gamma (x_m - x) x_m``.

**Inverse dynamics.** The input that makes the *plant* follow ``x_d`` (:func:`inverse_dynamics_duty`)::

    m*_i = (x_d'' + a2 x_d' + a1 x_d)_i / b_i  +  F_c,i(x_d, x_d', x_d'') / (b_i J_i)        (1)
           \\---- the segment's own inverse ----/    \\---- the coupling in duty units: du ----/

with the description's ``a1, a2, b`` (the plants as the coordinator knows them), ``F_c`` by one
Newton-Euler pass of the coupled model (:func:`tentacle._dynamics.coupling_force`, linear in S,
no mass matrix), ``x_d'`` and ``x_d''`` by central differences at the coordinator's 100 Hz.
Row ``c`` is held over ``[t_c, t_c + h)`` and felt ``d_i`` later, so (1) is evaluated at ``t_c + h/2
+ d_i`` (``lead_s``, per segment; the description's dead times).

**How it meets MRAC.** The reference model sees exactly what is sent: ``x_m = R u_c``. Eq. 9-10
choose ``u_c = R^-1 x_d`` so that ``x_m = x_d``; the MIT rule then pulls the plant toward ``x_d``,
but with one gain: the plant needs ``m*``, and no scalar ``theta`` makes ``theta R^-1 x_d = m*``,
since ``du`` is additive (mostly gravity, an offset set by the whole pose). With one u_c per
segment on the wire, ``x_m = x_d`` and a coupling feedforward exclude each other:

* ``u_c = R^-1 x_d + du`` (eq. 9-10 plus the coupling torque through ``b``): ``x_m = x_d + R du``.
  Linearized with theta matched (``theta P0 = R``, ``P0`` the segment's own model), the plant is
  at ``x_d`` and the MIT rule's error is ``e = R du``: what it sees today (the sag the coupling
  causes), but it now pulls the plant *away* from ``x_d``, toward ``x_d + R du``. Open loop it
  exposes the gain error of ``R^-1`` (``b_m / a1m`` against ``b / a1``: up to 30 %). Worse than eq.
  9-10 both ways (the shipped figure-eight: 42 mm with MRAC, 53 open loop, against 25 and 48);
  not offered.
* ``u_c = m*`` (``"inverse"``, :func:`plan_feedforward`): the plant follows ``x_d`` up to what the
  model leaves out (within 0.1 mm at the tip with the described chambers, their valves inverted
  by :func:`valve_duty`, and no drift; the shipped drift leaves 3.5 mm, ``tentacle sim
  --feedforward inverse``); ``x_m = R m*`` is not ``x_d``, and with ``gamma > 0`` the
  MIT rule adapts theta against that wrong target (about 40 mm). On today's wire the inverse is
  an open-loop law: run it with ``gamma = 0``.
* Two channels keep both (:func:`two_channel_setpoints`): ``duty = theta u_c + u_ff + 50``, the
  reference model on ``u_c`` alone, ``u_c = R^-1 x_d`` (eq. 9-10: ``x_m = x_d``) and ``u_ff = m* -
  u_c``, with ``m*`` turned into the duty that delivers it (:func:`valve_duty`: the described
  chamber gains, bias and moment limit inverted). At ``theta = 1`` the plant gets ``m*``; the MIT
  error ``x_d - q`` is what the feedforward misses, so MRAC corrects the model's errors instead
  of fighting the coupling. The setpoint carries ``u_ff`` as its second field (the wire, the
  segment law :func:`segment.adaptive_mrac` and the firmware).

**Corrected by telemetry** (:func:`gravity_correction`): ``G`` at the measured angles, the
motion terms at ``x_d``. Only gravity: ``K q`` at measured angles would cancel the segment's own spring (a
marginally stable loop through the dead time); the gravity gradient is a third of ``K`` by
construction (:data:`tentacle.STIFFNESS_MARGIN`). Measured: worse, the sensor noise
(4-7 mrad) goes straight into the input.

Everything here is NumPy on the host (float64): the shipped tentacle's 20 s table (2000 rows) in
about 10 ms, and :func:`gravity_correction` is one Newton-Euler pass (about 1 ms) per update.
"""

from __future__ import annotations

import functools

import numpy as np

import sims

from ._chain import Geometry, model_geometry
from ._description_checks import FEEDFORWARDS
from ._dynamics import coupling_force, gravity_moments
from ._plan import TRAJECTORIES, plan_setpoints


def _lead(plants, dt_s: float, n_seg: int, lead_s) -> np.ndarray:
    """The feedforward's lead [s] per segment: half a coordinator period (the row is held
    over it) plus the dead time (``lead_s``, default the plants' ``delay_s`` where they have one)."""
    if lead_s is None:
        lead_s = getattr(plants, "delay_s", 0.0)
    return 0.5 * float(dt_s) + np.broadcast_to(np.asarray(lead_s, float), (n_seg,))


def desired_motion(x_d, dt_s: float, lead_s=0.0):
    """``(x, x', x'')`` [rad, rad/s, rad/s^2], each ``(T, S)``: the desired angles ``x_d`` ``(T, S)``
    at the coordinator's rate and their central differences (second order, one-sided at the
    ends), each segment's column read ``lead_s`` [s] (``(S,)`` or scalar) ahead, held at the end."""
    x = np.asarray(x_d, float)
    v = np.gradient(x, dt_s, axis=0)
    a = np.gradient(v, dt_s, axis=0)
    lead = np.broadcast_to(np.asarray(lead_s, float), (x.shape[1],))
    t = np.arange(x.shape[0]) * float(dt_s)

    def ahead(y):
        return np.stack([np.interp(t + lead[i], t, y[:, i]) for i in range(y.shape[1])], axis=1)

    return ahead(x), ahead(v), ahead(a)


def coupling_duty(model: Geometry, b, x, v, a, *, coupling: str = "full") -> np.ndarray:
    """``du = F_c(x, x', x'') / (b J)`` [duty units], ``(T, S)``: the coupling force of the motion
    ``(x, v, a)`` (each ``(T, S)``) in each segment's input units. ``coupling``: the coordinator's
    model (``full``: lumped masses; ``distributed``; ``gravity``: ``G`` only; ``none``: 0)."""
    x, v, a = (np.asarray(y, float) for y in (x, v, a))
    cols = lambda y: [y[:, i] for i in range(y.shape[1])]  # noqa: E731
    force = np.stack(coupling_force(model, cols(x), cols(v), cols(a), coupling, xp=np), axis=1)
    return force / (np.asarray(b, float) * np.asarray(model.inertia, float))


def inverse_dynamics_duty(model: Geometry, plants, x_d, dt_s: float, *, coupling: str = "full",
                          lead_s=None) -> np.ndarray:
    """``m*`` of (1) [duty units], ``(T, S)``: the input each segment needs for the plant to follow
    ``x_d`` ``(T, S)`` [rad] (rows at ``dt_s``), row ``c`` for ``[t_c, t_c + dt_s)`` felt after the
    lead (see :func:`_lead`). ``plants``: ``a1, a2, b`` ``(S,)`` (and ``delay_s``), as the coordinator
    knows them (a :class:`sims.PlantParams`); ``model``: :func:`model_geometry`. Not saturated."""
    a1, a2, b = (np.asarray(getattr(plants, k), float) for k in ("a1", "a2", "b"))
    x, v, a = desired_motion(x_d, dt_s, _lead(plants, dt_s, np.shape(x_d)[1], lead_s))
    return (a + a2 * v + a1 * x) / b + coupling_duty(model, b, x, v, a, coupling=coupling)


def plan_feedforward(reference, model: Geometry, plants, x_d, every: int, dt: float, *,
                     feedforward: str = "inverse", coupling: str = "full", lead_s=None) -> np.ndarray:
    """The coordinator's u_c per update [duty units], ``(T_c, S)``, from desired angles ``x_d``
    ``(T_c, S)`` at ``every`` ticks of ``dt`` [s] per row.

    ``feedforward``: ``"eq9-10"`` (:func:`tentacle.plan_setpoints` on ``reference``, the
    segments' :class:`segment.ReferenceModelParams`: the paper's, bit for bit) or ``"inverse"``
    (:func:`inverse_dynamics_duty`, saturated to ``reference.uc_limit``: an open-loop law on
    today's wire, see the module docstring). ``coupling``, ``lead_s``: of the inverse.
    """
    if feedforward == "eq9-10":
        return plan_setpoints(reference, x_d, every, dt)[0]
    if feedforward != "inverse":
        if feedforward == "two-channel":
            raise ValueError("plan_feedforward plans one channel (eq9-10 or inverse); two-channel: tentacle.plan_channels")
        raise ValueError(f"unknown feedforward {feedforward!r}; choose one of {', '.join(FEEDFORWARDS)}")
    m = inverse_dynamics_duty(model, plants, x_d, every * dt, coupling=coupling, lead_s=lead_s)
    return valve_duty(plants, m, reference.uc_limit).astype(np.float32)


def plan_channels(reference, model: Geometry, plants, x_d, every: int, dt: float, *, feedforward: str,
                  coupling: str = "full", lead_s=None):
    """``(u_c, u_ff)`` [duty units], each float32 ``(T_c, S)``: what the coordinator sends per update
    for ``feedforward`` (:data:`tentacle.FEEDFORWARDS`). ``"two-channel"``:
    :func:`two_channel_setpoints` (the segments then run :func:`segment.adaptive_mrac`, which adds
    u_ff past the reference model); otherwise :func:`plan_feedforward`'s u_c and u_ff = 0."""
    if feedforward == "two-channel":
        u_c, u_ff = two_channel_setpoints(reference, model, plants, x_d, every, dt, coupling=coupling, lead_s=lead_s)
        return np.asarray(u_c, np.float32), np.asarray(u_ff, np.float32)
    u_c = plan_feedforward(reference, model, plants, x_d, every, dt, feedforward=feedforward, coupling=coupling,
                           lead_s=lead_s)
    return u_c, np.zeros_like(u_c)


def two_channel_setpoints(reference, model: Geometry, plants, x_d, every: int, dt: float, *,
                          coupling: str = "full", lead_s=None):
    """``(u_c, u_ff)`` [duty units], each ``(T_c, S)``, for a segment that runs ``duty = theta u_c +
    u_ff + 50`` with its reference model on ``u_c`` alone (:func:`segment.adaptive_mrac`).
    ``u_c``: eq. 9-10 toward ``x_d`` itself (:func:`tentacle.plan_setpoints`), so that ``x_m`` is
    where the plant should be at the time the MIT rule compares it with the measured angle;
    ``u_ff = valve_duty(m*) - u_c``, ``m*`` read ``lead_s`` ahead (the input is felt after the dead
    time). (Aiming ``x_m`` a dead time ahead as well, where the input it sends is felt, had the
    MIT rule see ``x_d' d`` as an error and push the plant ahead of the path: the shipped
    figure-eight on known plants with the coordinator on the plant's own model went from 5.9 to
    1.3 mm at the tip without that lead; docs/benchmarks.md, 2026-12-24 sixth session.)"""
    x_d = np.asarray(x_d, float)
    h = every * dt
    u_c = plan_setpoints(reference, x_d, every, dt)[0]
    m = valve_duty(plants, inverse_dynamics_duty(model, plants, x_d, h, coupling=coupling, lead_s=lead_s),
                   reference.uc_limit)
    return u_c, (m - u_c).astype(np.float32)


def valve_duty(plants, moment, limit) -> np.ndarray:
    """``clip(sims.valve_inverse(plants, moment), -limit, limit)`` [duty units], ``(T, S)``: the
    shifted duty (``duty - 50``) whose valves deliver the effective input ``moment`` ``(T, S)``
    (:func:`inverse_dynamics_duty`'s ``m*``) through the chamber gains, the bias and the moment
    limit ``plants`` (:class:`sims.PlantParams`, leaves ``(S,)``) describe, within the duty room
    ``limit`` (the reference model's ``uc_limit``: 30, the 20-80 % clamp). Measured (shipped
    figure-eight, 8 held-out tentacles planned on their own plants, docs/benchmarks.md
    2026-12-24 sixth session): the tip's RMS falls from 4.54 to 4.28 mm; the drift (a slow gain,
    1 at the start) is left to the segment's theta."""
    return np.clip(sims.valve_inverse(plants, np.asarray(moment, float)), -np.asarray(limit, float),
                   np.asarray(limit, float))


def gravity_correction(model: Geometry, b, q_planned, deviation, coupling: str = "full") -> np.ndarray:
    """``(G(q_planned + deviation) - G(q_planned)) / (b J)`` [duty units], ``(S,)``: one update's
    correction of the feedforward by telemetry. ``q_planned`` ``(S,)`` [rad]: the angles the
    update's row was planned at (``x_d`` read ``lead`` ahead); ``deviation``: the measured angles
    less ``x_d`` at the time they were measured. One Newton-Euler pass (gravity only)."""
    g_model = "distributed" if coupling == "distributed" else "full"
    q_planned = np.asarray(q_planned, float)
    diff = (gravity_moments(model, list(q_planned + np.asarray(deviation, float)), g_model, xp=np)
            - gravity_moments(model, list(q_planned), g_model, xp=np))
    return diff / (np.asarray(b, float) * np.asarray(model.inertia, float))


# ---- Evaluation on the simulated plant (the rollout of ``tentacle sim``).


def evaluate_feedforward(config=None, *, trajectories=TRAJECTORIES, feedforwards=FEEDFORWARDS, plant: str = "full",
                         model: str = "full", duration_s: float = 20.0, seed: int = 0,
                         two_channel: bool = False, measured: bool = False) -> list:
    """Tip RMS [mm] of the description's tentacle (the shipped one by default) per path and
    feedforward, with MRAC (the description's gamma) and without it, on the coupled plant
    ``plant`` (a :data:`tentacle.COUPLINGS` name), as ``tentacle sim`` runs and scores it
    (:func:`tentacle.run_tentacle_sim` with the setpoints replaced). ``model``: the coupled
    model the feedforward inverts (``"two-channel"`` runs the deployed law,
    :func:`segment.adaptive_mrac`). ``two_channel``: also the two-channel law, emulated (rows
    ``"two-channel (emulated)"``); ``measured``: also the inverse and the two-channel law with the
    gravity term at the measured angles, per update (``"... + measured G"``).

    Returns:
        A list of dicts: ``trajectory``, ``feedforward``, ``plant``, ``mrac``, ``open_loop``.
    """
    from ._tentacle_sim import plan_tentacle_sim, run_tentacle_sim

    rows = []
    for trajectory in trajectories:
        sim = plan_tentacle_sim(config, trajectory=trajectory, coupling=plant, duration_s=duration_s, seed=seed)
        tentacle = sim.tentacle
        reference = tentacle.controllers.model
        geo = model_geometry(tentacle)
        dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
        x_d = sim.plan.x_d

        def row(name, scores, trajectory=trajectory):
            rows.append(dict(trajectory=trajectory, feedforward=name, plant=plant, **scores))

        for name in feedforwards:
            u_c, u_ff = plan_channels(reference, geo, tentacle.plants, x_d, sim.setpoint_every, dt, feedforward=name,
                                      coupling=model)
            run = sim._replace(setpoints=u_c, u_ff=u_ff if name == "two-channel" else None,
                               tentacle=tentacle._replace(feedforward=name))
            tip = run_tentacle_sim(run).summary["tip_rms_mm"]
            row(name, dict(mrac=tip["mrac"], open_loop=tip["open_loop"]))
        h = sim.setpoint_every * dt
        against = (desired_motion(x_d, h, _lead(tentacle.plants, h, x_d.shape[1], None))[0], x_d)
        if measured and "inverse" in feedforwards:
            u_c = plan_feedforward(reference, geo, tentacle.plants, x_d, sim.setpoint_every, dt, coupling=model)
            row("inverse + measured G", two_channel_tip_rms(sim, u_c, np.zeros_like(u_c), geo, against))
        if two_channel:
            u_c, u_ff = two_channel_setpoints(reference, geo, tentacle.plants, x_d, sim.setpoint_every, dt,
                                              coupling=model)
            row("two-channel (emulated)", two_channel_tip_rms(sim, u_c, u_ff, geo))
            if measured:
                row("two-channel + measured G", two_channel_tip_rms(sim, u_c, u_ff, geo, against))
    return rows


def two_channel_tip_rms(sim, u_c, u_ff, model: Geometry, measured_against=None) -> dict:
    """Tip RMS [mm] ``{"mrac", "open_loop"}`` (medians over the batch) of ``sim`` (a
    :class:`tentacle.TentacleSimPlan`) under the two-channel law ``duty = theta u_c + u_ff + 50``
    with the reference model on ``u_c`` alone, emulated on the rollout's own tick and plants
    (``u_c``, ``u_ff``: ``(T_c, S)`` [duty units], e.g. :func:`two_channel_setpoints`), scored as
    :func:`tentacle.run_tentacle_sim` scores (a test checks the two agree for ``u_ff = 0``).
    ``measured_against``: ``(planned, desired)``, each ``(T_c, S)``: each update adds
    :func:`gravity_correction` at ``planned[row]`` of the measured angles less ``desired[row]``
    (the lumped model's gravity, from ``model``: :func:`model_geometry`)."""
    from . import _plan

    p = sim.parameters
    dt = float(np.asarray(sim.ctrl.dt_s).reshape(-1)[0])
    n_ticks = int(round(p["duration_s"] / dt))
    record_every = int(round(1.0 / (40.0 * dt)))
    q = _emulate(sim, u_c, u_ff, model, measured_against, n_ticks, record_every)
    t = np.arange(q.shape[0]) * record_every * dt
    tentacle = sim.tentacle
    r, s, nb = q.shape
    tips = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, np.moveaxis(q, 2, 1).reshape(r * nb, s))
    tips = tips.reshape(r, nb, 3).transpose(0, 2, 1)
    if np.all(np.isfinite(sim.plan.tip_goal)):
        goal = _plan.resample(sim.plan.t, sim.plan.tip_goal, t)
    else:
        goal = _plan.tip_path(tentacle.lengths_m, tentacle.twists_rad, _plan.resample(sim.plan.t, sim.plan.x_d, t))
    after = t >= _plan.RAMP_S
    rms = 1e3 * np.sqrt(np.mean(np.linalg.norm(tips[after] - goal[after][:, :, None], axis=1) ** 2, axis=0))
    batch = nb // 2
    return dict(mrac=float(np.median(rms[:batch])), open_loop=float(np.median(rms[batch:])))


def _emulate(sim, u_c, u_ff, model: Geometry, measured_against, n_ticks: int, record_every: int) -> np.ndarray:
    """The true angles ``(R, S, 2B)`` of ``sim``'s batch (with and without MRAC) under the
    two-channel law: the rollout's own plants, initial state and tick
    (:func:`tentacle._rollout._tick`), each segment's ``duty_center`` set to ``50 + u_ff[row]``
    per update (``duty = theta u_c + duty_center``) and, with ``measured_against``, u_c corrected
    per update by the gravity of the deviation the sensors read at that tick
    (:func:`gravity_correction`)."""
    import jax
    import jax.numpy as jnp

    import segment
    import sims.internal

    shape = np.shape(sim.plants.a1)
    n_seg, n_batch = shape
    full = lambda tree: jax.tree.map(lambda a: np.broadcast_to(np.asarray(a, np.float32), shape), tree)  # noqa: E731
    ctrl, plants = full(sim.ctrl), full(sim.plants)
    models, (ctrl_state, plant_state) = jax.tree.map(
        np.asarray, sims.internal.prepare(segment.mrac(), ctrl, plants, np.uint32(sim.parameters["seed"])))

    def split(tree, i):  # as tentacle_rollout splits them: (S, B) leaves, or (k, S, B), or shared scalars
        return jax.tree.map(lambda a: {2: lambda: a[i], 3: lambda: a[:, i]}.get(np.ndim(a), lambda: np.array(a))(),
                            tree)

    carry = tuple((split(ctrl_state, i), split(plant_state, i)) for i in range(n_seg))
    geo = sim.geometry
    geo = geo._replace(**{f: np.broadcast_to(np.asarray(getattr(geo, f), np.float32), shape)
                          for f in Geometry._fields if f != "gravity"},
                       gravity=np.broadcast_to(np.asarray(geo.gravity, np.float32).reshape(3, -1), (3, n_batch)))
    rows = lambda a: np.repeat(np.asarray(a, np.float32)[:, :, None], n_batch, axis=2)  # noqa: E731
    scale = (1.0 / (np.asarray(sim.tentacle.plants.b, float) * model.inertia)).astype(np.float32)[:, None]
    planned, desired = (rows(a) for a in (measured_against or (np.zeros_like(u_c),) * 2))
    q = _emulated_loop(tuple(split(ctrl, i) for i in range(n_seg)), tuple(split(models, i) for i in range(n_seg)),
                       carry, geo, jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), model), rows(u_c), rows(u_ff),
                       planned, desired, scale, every=sim.setpoint_every, n_ticks=n_ticks,
                       coupling=sim.parameters["coupling"], record_every=record_every,
                       measured=measured_against is not None)
    return np.asarray(q)


@functools.cache
def _emulated_loop_fn():
    import jax
    import jax.numpy as jnp

    import segment
    import sims
    from sims.internal import scan_ticks

    from ._dynamics import _generalized_forces, _outward
    from ._rollout import _Fixed, _tick

    @functools.partial(jax.jit, static_argnames=("every", "n_ticks", "coupling", "record_every", "measured"))
    def loop(ctrls, models, carry, geo, model, u_c, u_ff, planned, desired, scale, *, every, n_ticks, coupling,
             record_every, measured):
        n_seg = len(ctrls)
        controller = segment.mrac()
        seeds = jnp.stack([c[1].noise_seed for c in carry])
        last = u_c.shape[0] - 1

        def gravity(q):
            forces = _generalized_forces(model, _outward(model, q), with_inertia=False)
            return jnp.stack([forces[i] * scale[i] for i in range(n_seg)])

        def tick(state):
            c, held = state
            n = c[0][0].tick
            row = jnp.minimum(n // every, last)
            noise = sims.sensor_noise(seeds, n)
            new = u_c[row]
            if measured:
                ahead = [planned[row, i] for i in range(n_seg)]
                read = [ahead[i] + c[i][1].x + models[i].params.noise_std_rad * noise[i] - desired[row, i]
                        for i in range(n_seg)]
                new = new + gravity(read) - gravity(ahead)
            held = jnp.where(n % every == 0, new, held)
            fixed = _Fixed(tuple(ctrls[i]._replace(duty_center=ctrls[i].duty_center + u_ff[row, i])
                                 for i in range(n_seg)), models, geo, held[None])
            c, signals = _tick(controller, coupling, False, every, fixed, c, noise)
            return (c, held), signals[1]

        return scan_ticks(tick, (carry, jnp.zeros(u_c.shape[1:], u_c.dtype)), n_ticks, record_every, None)[1]

    return loop


def _emulated_loop(*args, **kwargs):
    return _emulated_loop_fn()(*args, **kwargs)


def feedforward_table(rows: list) -> str:
    """:func:`evaluate_feedforward`'s rows as a Markdown table (tip RMS [mm])."""
    out = ["| plant | path | feedforward | MRAC | open loop |", "|---|---|---|---|---|"]
    out += [f"| {r['plant']} | {r['trajectory']} | {r['feedforward']} | {r['mrac']:.1f} | {r['open_loop']:.1f} |"
            for r in rows]
    return "\n".join(out)

