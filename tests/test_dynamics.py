"""The coupled tentacle model (tentacle._dynamics, tentacle._arc_terms) and its rollout (tentacle._rollout)."""

import numpy as np
import pytest
import scipy.linalg

import segment
import sims
import tentacle
from tentacle import _arc_terms as arc  # the series and argument reduction below the public dynamics

S = 4  # a base, two interior segments and a tip: every kind of coupling term (a fifth adds compile time, no case)
RNG = np.random.default_rng(0)
LENGTHS = RNG.uniform(0.05, 0.12, S)
TWISTS = RNG.uniform(-2.0, 2.0, S)
MASSES = RNG.uniform(0.01, 0.05, S)
PAYLOAD = 0.02
STIFF = RNG.uniform(0.5, 2.0, S)
A1 = RNG.uniform(3000.0, 5000.0, S)
A2 = RNG.uniform(300.0, 500.0, S)
B = RNG.uniform(80.0, 140.0, S)
GRAVITY = np.array([1.0, -3.0, 9.0])


def geometry64(lengths=LENGTHS, twists=TWISTS, masses=MASSES, payload=PAYLOAD, stiffness=STIFF, a1=A1,
               gravity=GRAVITY):
    """The Geometry in float64 NumPy (``xp=numpy``), for reference computations."""
    return tentacle.Geometry(np.asarray(lengths, float), np.cos(twists), np.sin(twists),
                        np.concatenate([masses[1:], [payload]]), np.asarray(stiffness) / np.asarray(a1),
                        np.asarray(gravity, float))


def test_geometry_puts_each_mass_at_the_previous_tip():
    g = tentacle.geometry(LENGTHS, TWISTS, MASSES, PAYLOAD, STIFF, A1, GRAVITY)
    np.testing.assert_allclose(np.asarray(g.tip_mass_kg), np.r_[MASSES[1:], PAYLOAD], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.inertia), STIFF / A1, rtol=1e-6)


def test_analytic_model_equals_the_autodiff_lagrangian():
    """M, C, G from the analytic columns and Newton-Euler equal Lagrange's equations on the
    kinetic and potential energy built from the kinematics module by autodiff (float64)."""
    import jax
    import jax.numpy as jnp

    from tentacle import segment_frames

    mu = np.r_[MASSES[1:], PAYLOAD]
    inertia = STIFF / A1
    with jax.enable_x64(True):
        def tips(q):
            return segment_frames(q, jnp.asarray(LENGTHS), jnp.asarray(TWISTS))[1:, :3, 3]

        def kinetic(q, qd):
            v = jnp.einsum("tcs,s->tc", jax.jacfwd(tips)(q), qd)
            return 0.5 * jnp.sum(inertia * qd**2) + 0.5 * jnp.sum(mu[:, None] * v**2)

        def potential(q):
            return 0.5 * jnp.sum(A1 * inertia * q**2) - jnp.sum(mu * (tips(q) @ GRAVITY))

        @jax.jit
        def reference(q, qd, u):
            mass = jax.hessian(kinetic, argnums=1)(q, qd)
            rhs = (inertia * B * u - A2 * inertia * qd - jax.jacfwd(jax.grad(kinetic, 1), 0)(q, qd) @ qd
                   + jax.grad(kinetic, 0)(q, qd) - jax.grad(potential)(q))
            gravity_moment = jax.grad(lambda q: -jnp.sum(mu * (tips(q) @ GRAVITY)))(q)
            return jnp.linalg.solve(mass, rhs), gravity_moment, kinetic(q, qd) + potential(q)

        g = geometry64()
        for trial in range(3):
            q = RNG.uniform(-1.0, 1.0, S)
            if trial == 2:
                q[1], q[3] = 1e-9, 0.3  # straight, and inside the series branch
            qd = RNG.uniform(-3.0, 3.0, S)
            u = RNG.uniform(-20.0, 20.0, S)
            expected, gravity_moment, total = (np.asarray(a) for a in reference(q, qd, u))
            core = B * u - A1 * q - A2 * qd
            ours = core + np.stack(tentacle.coupling_terms(g, list(q), list(qd), list(core), "full", xp=np))
            np.testing.assert_allclose(ours, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
            ours = np.stack(tentacle.coupling_terms(g, list(q), list(qd), list(core), "gravity", xp=np))
            np.testing.assert_allclose(ours, -gravity_moment / inertia, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(float(tentacle.energy(g, q, qd, A1)), total, rtol=1e-12)


def test_arc_terms_are_smooth_derivatives_through_zero():
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        q = jnp.linspace(-1.2, 1.2, 2001)
        terms = arc.arc_terms(q)
        for value, derivative in ((0, 2), (1, 3), (2, 4), (3, 5)):
            grad = jax.vmap(jax.grad(lambda x, k=value: arc.arc_terms(x)[k]))(q)
            np.testing.assert_allclose(grad, terms[derivative], atol=1e-12)
        below, above = (arc.arc_terms(jnp.asarray(arc.SERIES_BELOW_RAD + d)) for d in (-1e-9, 1e-9))
        np.testing.assert_allclose(below, above, atol=1e-8)  # the two branches meet
    np.testing.assert_allclose([float(t) for t in arc.arc_terms(jnp.float32(0.0))],
                               [0.0, 1.0, 0.5, 0.0, 0.0, -1.0 / 3.0], atol=1e-7)


def test_sin_cos_of_the_loop_are_within_a_micro_of_the_exact_ones_with_their_derivatives():
    import jax
    import jax.numpy as jnp

    q = np.linspace(-20.0, 20.0, 200_001).astype(np.float32)
    sin, cos = jax.jit(arc.sin_cos)(jnp.asarray(q))
    assert np.asarray(sin).dtype == np.float32
    exact = q.astype(np.float64)  # the float32 angles themselves, in float64
    np.testing.assert_allclose(np.asarray(sin, np.float64), np.sin(exact), rtol=0, atol=3e-7)
    np.testing.assert_allclose(np.asarray(cos, np.float64), np.cos(exact), rtol=0, atol=3e-7)
    small = np.array([0.0, 1e-30, 1e-8, -3e-5], np.float32)  # exact where the angle is tiny
    np.testing.assert_array_equal(np.asarray(arc.sin_cos(jnp.asarray(small))[0]), small)
    rates = jax.vmap(jax.grad(lambda x: arc.sin_cos(x)[0]))(jnp.asarray(q[::100]))
    np.testing.assert_allclose(np.asarray(rates, np.float64), np.cos(exact[::100]), rtol=0, atol=1e-6)
    with jax.enable_x64(True):  # float64 keeps XLA's own
        np.testing.assert_array_equal(np.asarray(arc.sin_cos(jnp.asarray(exact))[0]),
                                      np.asarray(jnp.sin(jnp.asarray(exact))))


def _rk4_step(accel, q, v, h):
    """One classical RK4 step of ``q'' = accel(q, v)``; the four stages run as a 4-step scan
    so the (large) model is traced once."""
    import jax
    import jax.numpy as jnp

    weights = jnp.array([1.0, 2.0, 2.0, 1.0]) / 6.0
    offsets = jnp.array([0.5, 0.5, 1.0, 0.0])

    def stage(carry, coefficients):
        kq, kv, sum_q, sum_v = carry
        weight, offset = coefficients
        sum_q, sum_v = sum_q + weight * kq, sum_v + weight * kv
        nq, nv = v + offset * h * kv, accel(q + offset * h * kq, v + offset * h * kv)
        return (nq, nv, sum_q, sum_v), None

    k1 = (v, accel(q, v))
    (_, _, sum_q, sum_v), _ = jax.lax.scan(stage, (*k1, jnp.zeros_like(q), jnp.zeros_like(v)), (weights, offsets))
    return q + h * sum_q, v + h * sum_v


def _model_accel(g, a1, a2, b, moment):
    import jax.numpy as jnp

    def accel(q, v):
        core = b * moment - a1 * q - a2 * v
        return core + jnp.stack(tentacle.coupling_terms(g, list(q), list(v), list(core), "full"))

    return accel


def test_one_kilohertz_tick_matches_rk4_at_20_khz_within_half_a_millimetre():
    """The rollout's integrator (exact ZOH cores, the coupling an implicit input correction) against RK4 at
    20 kHz on the same held inputs: tip within 0.5 mm over 5 s (float64)."""
    import jax
    import jax.numpy as jnp

    dt, sub, ticks = 1e-3, 20, 5000
    phi = np.empty((S, 2, 2))
    gam = np.empty((S, 2))
    for i in range(S):
        m = scipy.linalg.expm(np.array([[0.0, 1.0, 0.0], [-A1[i], -A2[i], B[i]], [0.0, 0.0, 0.0]]) * dt)
        phi[i], gam[i] = m[:2, :2], m[:2, 2]
    knots = RNG.uniform(-25.0, 25.0, (ticks // 500 + 2, S))
    moments = np.stack([np.interp(np.arange(ticks), np.arange(len(knots)) * 500, knots[:, i]) for i in range(S)], 1)
    with jax.enable_x64(True):
        g = jax.tree.map(jnp.asarray, geometry64(gravity=[0.0, 0.0, 9.81]))

        # The loop's tick and the reference are two programs: one program holding both took
        # half again as long to compile as the two apart.
        @jax.jit
        def tips_1khz(moments):
            def tick(carry, m):
                q, v = carry
                free = phi[:, 1, 0] * q + phi[:, 1, 1] * v + gam[:, 1] * m
                drive = m + jnp.stack(tentacle.tick_coupling(g, list(q), list(v), list(free), list(gam[:, 1]), list(B), dt,
                                                        "full"))
                q, v = (phi[:, 0, 0] * q + phi[:, 0, 1] * v + gam[:, 0] * drive,
                        phi[:, 1, 0] * q + phi[:, 1, 1] * v + gam[:, 1] * drive)
                return (q, v), q

            return jax.lax.scan(tick, (jnp.zeros(S), jnp.zeros(S)), moments)[1]

        @jax.jit
        def angles_rk4(moments):
            def tick(carry, m):
                carry = jax.lax.fori_loop(0, sub, lambda _, c: _rk4_step(_model_accel(g, A1, A2, B, m), *c, dt / sub),
                                          carry)
                return carry, carry[0]

            return jax.lax.scan(tick, (jnp.zeros(S), jnp.zeros(S)), moments)[1]

        tips = jax.jit(jax.vmap(lambda q: tentacle.tip_positions(g, list(q))[-1]))
        angles = angles_rk4(jnp.asarray(moments))
        gaps = np.linalg.norm(np.asarray(tips(tips_1khz(jnp.asarray(moments)))) - np.asarray(tips(angles)), axis=1)
        bends = np.abs(np.asarray(angles))
    assert float(bends.max()) > 0.3  # it bent
    assert float(gaps.max()) < 0.5e-3, f"tip error {float(gaps.max()) * 1e3:.3f} mm"
    print(f"1 kHz against RK4 at 20 kHz: largest tip gap {float(gaps.max()) * 1e3:.4f} mm over 5 s")


def test_energy_is_conserved_without_damping_or_input():
    """With D = 0 and no input, the full model (RK4 at 0.1 ms, float64) keeps its energy over
    2 s to 1e-6 of its scale."""
    import jax
    import jax.numpy as jnp

    q0, v0 = RNG.uniform(-0.6, 0.6, S), RNG.uniform(-2.0, 2.0, S)
    with jax.enable_x64(True):
        g = jax.tree.map(jnp.asarray, geometry64(gravity=[0.0, 2.0, 9.81]))
        accel = _model_accel(g, A1, np.zeros(S), B, np.zeros(S))

        @jax.jit
        def run(q, v):
            def step(carry, _):
                q, v = _rk4_step(accel, *carry, 1e-4)
                return (q, v), tentacle.energy(g, list(q), list(v), A1)

            return jax.lax.scan(step, (q, v), None, length=20000)[1]

        energies = np.asarray(run(jnp.asarray(q0), jnp.asarray(v0)))
        start = float(tentacle.energy(g, list(q0), list(v0), A1))
    scale = max(abs(start), float(np.ptp(energies)) * 0 + 0.5 * np.sum(STIFF / A1 * v0**2))
    assert np.abs(energies - start).max() < 1e-6 * scale, (np.abs(energies - start).max(), scale)


def test_one_segment_alone_is_its_identified_model():
    """S = 1, no payload: the coupled rollout equals sims.rollout of MRAC on the same u_c and
    plant (float32), whatever gravity is: nothing beyond the segment loads it."""
    from tentacle import tentacle_rollout

    plants = sims.named_actuators(["2"])
    ctrl = segment.controller_params(gamma_paper=0.01)
    rng = np.random.default_rng(3)
    setpoints = rng.uniform(-20.0, 20.0, (300, 1))
    g = tentacle.geometry([0.1], [0.0], [0.03], 0.0, [1.0], np.asarray(plants.a1), [0.0, 5.0, 9.81])
    trace = tentacle_rollout(jax_tree_add_axis(ctrl), jax_tree_add_axis(plants), g, setpoints, 10, 3.0,
                             coupling="full", seed=4, record_hz=1000.0)
    reference = sims.samples(np.repeat(setpoints[:, 0], 10), 1e-3)
    expected = sims.rollout(segment.mrac(), ctrl, plants, reference, 3.0, seed=4, full_rate=True)
    np.testing.assert_allclose(trace.x_m[:, 0, 0], expected.x_m[0], atol=1e-6)
    np.testing.assert_allclose(trace.duty[:, 0, 0], expected.duty[0], atol=1e-4)
    np.testing.assert_allclose(trace.x[:, 0, 0], expected.x[0], atol=2e-6)


def jax_tree_add_axis(tree):
    """Per-segment leaves ``(S,)`` as ``(S, 1)``: one column, broadcast over the batch."""
    from tentacle import segment_columns

    return segment_columns(tree)


def test_default_stiffness_holds_the_carried_weight_three_times():
    k = tentacle.default_stiffness([0.1, 0.1], [0.05, 0.02], 0.01, [4000.0, 4000.0], [0, 0, 9.81])
    carried0 = 9.81 * (0.02 * 0.1 + 0.01 * 0.2)  # at the first tip, and the payload at the second
    assert k[0] == pytest.approx(3.0 * carried0)
    assert k[1] == pytest.approx(max(3.0 * 9.81 * 0.01 * 0.1, 4000.0 * 0.02 * 0.01 / 20.0))


@pytest.mark.parametrize("coupling", ["full", "gravity"])
def test_no_recompilation_when_masses_lengths_gains_goals_or_durations_change(coupling):
    from tentacle import tentacle_rollout
    from tentacle.internal import CompileCounter

    s, b = 3, 2
    plants = jax_tree_add_axis(sims.sample_population(s, seed=1))
    ctrl = segment.controller_params(gamma_paper=np.full(s, 0.005))

    def run(masses, lengths, gamma, setpoints, duration_s=0.1):
        c = jax_tree_add_axis(ctrl._replace(gamma=ctrl.gamma * gamma))
        g = tentacle.geometry(np.tile(lengths[:, None], (1, b)), np.zeros((s, b)), np.tile(masses[:, None], (1, b)),
                         0.01, np.ones((s, b)), np.tile(np.asarray(plants.a1), (1, b)), [0, 0, 9.81])
        return tentacle_rollout(c, plants, g, setpoints, 10, duration_s, coupling=coupling)

    first = run(np.full(s, 0.03), np.full(s, 0.1), 1.0, np.zeros((10, s)))
    with CompileCounter() as counter:
        second = run(np.full(s, 0.05), np.full(s, 0.08), 2.0, np.full((10, s), 5.0))
        # 87 ticks: three blocks of 25 and one of 12, in the same program as four whole blocks
        shorter = run(np.full(s, 0.03), np.full(s, 0.1), 1.0, np.zeros((10, s)), duration_s=0.087)
    assert counter.count == 0
    assert not np.allclose(first.q, second.q)
    assert shorter.n_ticks == 87 and shorter.q.shape == (4, s, b)
    np.testing.assert_array_equal(shorter.q[:3], first.q[:3])  # the same run, cut short
