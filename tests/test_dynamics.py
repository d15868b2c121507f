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
                        _tip_masses(np.asarray(masses, float), payload), np.asarray(stiffness) / np.asarray(a1),
                        np.asarray(gravity, float), np.asarray(masses, float))


def _tip_masses(masses, payload):
    """Each segment's mass split between its two ends, the payload at the last tip."""
    return np.r_[0.5 * (masses[:-1] + masses[1:]), 0.5 * masses[-1] + payload]


def test_geometry_splits_each_mass_between_its_ends():
    g = tentacle.geometry(LENGTHS, TWISTS, MASSES, PAYLOAD, STIFF, A1, GRAVITY)
    np.testing.assert_allclose(np.asarray(g.tip_mass_kg), _tip_masses(np.asarray(MASSES, float), PAYLOAD), rtol=1e-6)
    # one straight segment: the half-mass at its tip bends it with m L / 4 (per unit of gravity in
    # its bending plane), the same mass along its arc with m L / 6 (its nodes move sigma^2 L / 2 per rad)
    one = [np.asarray(a, float)[:1] for a in (LENGTHS, TWISTS, MASSES, STIFF, A1)]
    g1 = geometry64(one[0], one[1], one[2], 0.0, one[3], one[4], np.array([9.81, 0.0, 0.0]))
    lumped, spread = (abs(float(tentacle.gravity_moments(g1, [0.0], c, xp=np)[0])) for c in ("full", "distributed"))
    assert spread > 1e-4 and lumped / spread == pytest.approx(1.5, rel=1e-6)
    np.testing.assert_allclose(np.asarray(g.inertia), STIFF / A1, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.arc_mass_kg), MASSES, rtol=1e-6)  # the distributed model's


def test_analytic_model_equals_the_autodiff_lagrangian():
    """M, C, G from the analytic columns and Newton-Euler equal Lagrange's equations on the
    kinetic and potential energy built from the kinematics module by autodiff (float64)."""
    import jax
    import jax.numpy as jnp

    from tentacle import segment_frames

    mu = _tip_masses(np.asarray(MASSES, float), PAYLOAD)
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


def _distributed_points(q, lengths=LENGTHS, twists=TWISTS, masses=MASSES, payload=PAYLOAD,
                        fractions=tentacle.ARC_FRACTIONS, weights=tentacle.ARC_WEIGHTS):
    """Every mass point of the distributed model from the kinematics module (a node at arc fraction
    sigma of segment i is the tip of the chain cut there: segment i shortened to sigma L, bent by
    sigma q), and their masses; JAX, for autodiff. ``fractions, weights``: the quadrature."""
    import jax.numpy as jnp

    from tentacle import segment_frames

    points, point_masses = [], []
    for i in range(len(lengths)):
        for fraction, weight in zip(fractions, weights):
            angles = jnp.concatenate([q[:i], fraction * q[i:i + 1]])
            cut = jnp.concatenate([jnp.asarray(lengths[:i]), jnp.asarray([fraction * lengths[i]])])
            points.append(segment_frames(angles, cut, jnp.asarray(twists[:i + 1]))[-1, :3, 3])
            point_masses.append(masses[i] * weight)
    points.append(segment_frames(q, jnp.asarray(lengths), jnp.asarray(twists))[-1, :3, 3])
    point_masses.append(payload)
    return jnp.stack(points), jnp.asarray(point_masses)


def test_distributed_model_equals_the_autodiff_lagrangian_of_its_mass_points():
    """The distributed model (each segment's mass at Gauss nodes along its arc, the payload at the
    tip, no inertia of its own beyond them; K, D, B = a1 J, a2 J, b J) equals Lagrange's equations
    built by autodiff on those points from the kinematics module: M, G, the accelerations, the
    energy and the coupling force of the inverse dynamics (float64)."""
    import jax
    import jax.numpy as jnp

    inertia = STIFF / A1
    with jax.enable_x64(True):
        def kinetic(q, qd):
            points, weights = _distributed_points(q)
            v = jnp.einsum("pcs,s->pc", jax.jacfwd(lambda q: _distributed_points(q)[0])(q), qd)
            return 0.5 * jnp.sum(weights[:, None] * v**2)

        def gravity_potential(q):
            points, weights = _distributed_points(q)
            return -jnp.sum(weights * (points @ GRAVITY))

        @jax.jit
        def reference(q, qd, u):
            mass = jax.hessian(kinetic, argnums=1)(q, qd)
            rhs = (inertia * B * u - A2 * inertia * qd - A1 * inertia * q
                   - jax.jacfwd(jax.grad(kinetic, 1), 0)(q, qd) @ qd + jax.grad(kinetic, 0)(q, qd)
                   - jax.grad(gravity_potential)(q))
            total = kinetic(q, qd) + 0.5 * jnp.sum(A1 * inertia * q**2) + gravity_potential(q)
            return jnp.linalg.solve(mass, rhs), mass, jax.grad(gravity_potential)(q), total

        g = geometry64()
        rng = np.random.default_rng(11)  # its own draws: the module's generator feeds the tests below, in order
        for trial in range(3):
            q = rng.uniform(-1.0, 1.0, S)
            if trial == 2:
                q[1], q[3] = 1e-9, 0.3  # straight, and inside the series branch
            qd = rng.uniform(-3.0, 3.0, S)
            u = rng.uniform(-20.0, 20.0, S)
            expected, mass, gravity_moment, total = (np.asarray(a) for a in reference(q, qd, u))
            core = B * u - A1 * q - A2 * qd
            ours = core + np.stack(tentacle.coupling_terms(g, list(q), list(qd), list(core), "distributed", xp=np))
            np.testing.assert_allclose(ours, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
            np.testing.assert_allclose(tentacle.mass_matrix(g, list(q), "distributed", xp=np), mass, rtol=1e-9,
                                       atol=1e-12 * np.abs(mass).max())
            np.testing.assert_allclose(tentacle.gravity_moments(g, list(q), "distributed", xp=np), gravity_moment,
                                       rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(float(tentacle.energy(g, q, qd, A1, "distributed")), total, rtol=1e-12)
            # the inverse dynamics: J q'' + D q' + K q + F_c = B u at the model's own q''
            force = np.stack(tentacle.coupling_force(g, list(q), list(qd), list(expected), "distributed", xp=np))
            np.testing.assert_allclose(inertia * (expected + A2 * qd + A1 * q) + force, inertia * B * u,
                                       atol=1e-9 * np.abs(inertia * B * u).max())


def test_lumped_coupling_force_is_the_full_models_inverse_dynamics():
    """``coupling_force`` (one Newton-Euler pass) of the lumped model: at the accelerations the full
    model gives, ``J q'' + D q' + K q + F_c = B u``; ``gravity``: G alone; ``none``: 0."""
    g = geometry64()
    rng = np.random.default_rng(12)
    q, qd, u = rng.uniform(-1.0, 1.0, S), rng.uniform(-3.0, 3.0, S), rng.uniform(-20.0, 20.0, S)
    core = B * u - A1 * q - A2 * qd
    accel = core + np.stack(tentacle.coupling_terms(g, list(q), list(qd), list(core), "full", xp=np))
    inertia = STIFF / A1
    force = np.stack(tentacle.coupling_force(g, list(q), list(qd), list(accel), "full", xp=np))
    np.testing.assert_allclose(inertia * (accel + A2 * qd + A1 * q) + force, inertia * B * u, rtol=1e-10)
    np.testing.assert_allclose(tentacle.coupling_force(g, list(q), list(qd), list(accel), "gravity", xp=np),
                               tentacle.gravity_moments(g, list(q), xp=np), rtol=1e-12)
    assert not np.any(tentacle.coupling_force(g, list(q), list(qd), list(accel), "none", xp=np))
    m = tentacle.mass_matrix(g, list(q), xp=np)  # full: diag(J) + what each carries, symmetric positive definite
    np.testing.assert_array_equal(m, m.T)
    assert np.all(np.linalg.eigvalsh(m) > 0)


def test_distributed_quadrature_is_exact_for_a_straight_arc_and_converged_when_bent():
    """Three Gauss nodes give a straight segment's own inertia about its bend, m L^2 / 20, exactly;
    bent by up to 1 rad, M and G are within 1e-4 of those of 16 nodes along each arc (built from
    the kinematics module by autodiff, float64)."""
    import jax
    import jax.numpy as jnp

    # tip_mass_kg: the segment's half at its tip, which the distributed model spreads along its arc
    one = tentacle.Geometry(np.array([0.1]), np.ones(1), np.zeros(1), np.array([0.02]), np.array([1e-4]),
                            np.zeros(3), np.array([0.04]))
    assert float(tentacle.mass_matrix(one, [0.0], "distributed", xp=np)[0, 0]) == pytest.approx(0.04 * 0.01 / 20,
                                                                                               rel=1e-12)
    x, w = np.polynomial.legendre.leggauss(16)
    fine = dict(fractions=tuple(0.5 * (x + 1.0)), weights=tuple(0.5 * w))
    q = np.random.default_rng(13).uniform(-1.0, 1.0, S)
    with jax.enable_x64(True):
        jac = np.asarray(jax.jacfwd(lambda q: _distributed_points(q, **fine)[0])(jnp.asarray(q)))  # (P, 3, S)
        point_masses = np.asarray(_distributed_points(jnp.asarray(q), **fine)[1])
    m16 = np.einsum("p,pcs,pct->st", point_masses, jac, jac)
    g16 = -np.einsum("p,pcs,c->s", point_masses, jac, GRAVITY)
    g = geometry64()
    m3, g3 = tentacle.mass_matrix(g, list(q), "distributed", xp=np), tentacle.gravity_moments(g, list(q), "distributed",
                                                                                             xp=np)
    assert np.abs(m3 - m16).max() < 1e-4 * np.abs(m16).max()
    assert np.abs(g3 - g16).max() < 1e-4 * np.abs(g16).max()
    assert np.abs(m3 - m16).max() > 0  # (a different quadrature: the check can fail)


def test_distributed_masses_against_the_lumped_chain_on_the_shipped_tentacle():
    """The shipped tentacle, its mass along each arc against split between each arc's ends: M differs
    by 2-3 % (its diagonal 2-16 % smaller above the tip segment, 40 % at the tip segment, whose own
    inertia J = k / a1 the lumped model keeps and the distributed one replaces by its mass points),
    and the gravity moments by at most 15 % (an arc's mass lies inside its chord's midpoint)."""
    t = tentacle.read_tentacle()
    a1 = np.asarray(t.plants.a1, float)
    g = tentacle.geometry(t.lengths_m, t.twists_rad, t.masses_kg, t.tip_payload_kg, t.stiffness_nm_per_rad, a1,
                          t.gravity_m_s2)
    g = tentacle.Geometry(*(np.asarray(a, float) for a in g))
    np.testing.assert_array_equal(g.arc_mass_kg, np.asarray(t.masses_kg, np.float32))
    for q in (np.zeros(8), np.radians(np.full(8, 10.0)), np.random.default_rng(0).uniform(-0.5, 0.5, 8)):
        lumped, spread = (tentacle.mass_matrix(g, list(q), c, xp=np) for c in ("full", "distributed"))
        assert 0.015 < np.linalg.norm(spread - lumped) / np.linalg.norm(lumped) < 0.04
        ratio = np.diag(spread) / np.diag(lumped)
        assert np.all((ratio[:-1] > 0.8) & (ratio[:-1] < 0.99)) and ratio[-1] == pytest.approx(0.6, abs=0.02)
        if np.any(q):
            lumped, spread = (tentacle.gravity_moments(g, list(q), c, xp=np) for c in ("full", "distributed"))
            assert np.all((spread / lumped > 0.85) & (spread / lumped < 1.03)), spread / lumped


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


def _model_accel(g, a1, a2, b, moment, coupling="full"):
    import jax.numpy as jnp

    def accel(q, v):
        core = b * moment - a1 * q - a2 * v
        return core + jnp.stack(tentacle.coupling_terms(g, list(q), list(v), list(core), coupling))

    return accel


def test_one_kilohertz_tick_matches_rk4_at_20_khz_within_half_a_millimetre():
    """The rollout's integrator (exact ZOH cores, the coupling an implicit input correction) against RK4 at
    20 kHz on the same held inputs: tip within 0.5 mm over 5 s (float64)."""
    _tick_against_rk4("full", RNG)


def test_distributed_one_kilohertz_tick_matches_rk4_at_20_khz_within_half_a_millimetre():
    """The same for the distributed model, whose segments' own inertia (m L^2 / 20 and less) is far
    below J = k / a1, so its fast poles lie well beyond 1 kHz (the implicit tick keeps them stable)."""
    _tick_against_rk4("distributed", np.random.default_rng(14))


def _tick_against_rk4(coupling, rng):
    import jax
    import jax.numpy as jnp

    dt, sub, ticks = 1e-3, 20, 5000
    phi = np.empty((S, 2, 2))
    gam = np.empty((S, 2))
    for i in range(S):
        m = scipy.linalg.expm(np.array([[0.0, 1.0, 0.0], [-A1[i], -A2[i], B[i]], [0.0, 0.0, 0.0]]) * dt)
        phi[i], gam[i] = m[:2, :2], m[:2, 2]
    knots = rng.uniform(-25.0, 25.0, (ticks // 500 + 2, S))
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
                                                        coupling))
                q, v = (phi[:, 0, 0] * q + phi[:, 0, 1] * v + gam[:, 0] * drive,
                        phi[:, 1, 0] * q + phi[:, 1, 1] * v + gam[:, 1] * drive)
                return (q, v), q

            return jax.lax.scan(tick, (jnp.zeros(S), jnp.zeros(S)), moments)[1]

        @jax.jit
        def angles_rk4(moments):
            def tick(carry, m):
                carry = jax.lax.fori_loop(0, sub, lambda _, c: _rk4_step(_model_accel(g, A1, A2, B, m, coupling), *c,
                                                                         dt / sub), carry)
                return carry, carry[0]

            return jax.lax.scan(tick, (jnp.zeros(S), jnp.zeros(S)), moments)[1]

        tips = jax.jit(jax.vmap(lambda q: tentacle.tip_positions(g, list(q))[-1]))
        angles = angles_rk4(jnp.asarray(moments))
        gaps = np.linalg.norm(np.asarray(tips(tips_1khz(jnp.asarray(moments)))) - np.asarray(tips(angles)), axis=1)
        bends = np.abs(np.asarray(angles))
    assert float(bends.max()) > 0.3  # it bent
    assert float(gaps.max()) < 0.5e-3, f"tip error {float(gaps.max()) * 1e3:.3f} mm"
    print(f"{coupling}: 1 kHz against RK4 at 20 kHz: largest tip gap {float(gaps.max()) * 1e3:.4f} mm over 5 s")


def test_energy_is_conserved_without_damping_or_input():
    """With D = 0 and no input, the full model (RK4 at 0.1 ms, float64) keeps its energy over
    2 s to 1e-6 of its scale."""
    _energy_drift("full", RNG.uniform(-0.6, 0.6, S), RNG.uniform(-2.0, 2.0, S))


def test_distributed_energy_is_conserved_without_damping_or_input():
    """The distributed model too: D = 0, no input, RK4 in float64 over 1 s; its energy (its own M,
    the potential of every node) stays within 1e-6 of its scale. A test of M, C and G together: a C
    inconsistent with M, or a G not the gradient of that potential, drifts. Its segments' own
    inertia is small, so its fastest mode is near 500 rad/s (the lumped model's 60): a step of
    25 us keeps RK4's own dissipation of it below the bound (at 0.1 ms it alone drifts 5e-5)."""
    rng = np.random.default_rng(15)
    _energy_drift("distributed", rng.uniform(-0.6, 0.6, S), rng.uniform(-2.0, 2.0, S), h=2.5e-5, n_steps=40000)


def _energy_drift(coupling, q0, v0, h=1e-4, n_steps=20000):
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        g = jax.tree.map(jnp.asarray, geometry64(gravity=[0.0, 2.0, 9.81]))
        accel = _model_accel(g, A1, np.zeros(S), B, np.zeros(S), coupling)

        @jax.jit
        def run(q, v):
            def step(carry, _):
                q, v = _rk4_step(accel, *carry, h)
                return (q, v), tentacle.energy(g, list(q), list(v), A1, coupling)

            return jax.lax.scan(step, (q, v), None, length=n_steps)[1]

        energies = np.asarray(run(jnp.asarray(q0), jnp.asarray(v0)))
        start = float(tentacle.energy(g, list(q0), list(v0), A1, coupling))
    scale = max(abs(start), float(np.ptp(energies)) * 0 + 0.5 * np.sum(STIFF / A1 * v0**2))
    assert np.abs(energies - start).max() < 1e-6 * scale, (np.abs(energies - start).max(), scale)


def test_one_segment_alone_is_its_identified_model():
    """S = 1, no payload, its mass in its identified model (0 in the chain's, where half of it would
    sit at its tip): the coupled rollout equals sims.rollout of MRAC on the same u_c and plant
    (float32), whatever gravity is: nothing beyond the segment loads it."""
    from tentacle import tentacle_rollout

    plants = sims.named_actuators(["2"])
    ctrl = segment.controller_params(gamma_paper=0.01)
    rng = np.random.default_rng(3)
    setpoints = rng.uniform(-20.0, 20.0, (300, 1))
    g = tentacle.geometry([0.1], [0.0], [0.0], 0.0, [1.0], np.asarray(plants.a1), [0.0, 5.0, 9.81])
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


def test_the_distributed_plant_runs_in_the_differentiable_closed_loop():
    """coupling="distributed" in tentacle.tentacle_closed_loop (the rollout's own tick): the shipped
    tentacle's first segment under MRAC for 0.3 s stays finite, moves otherwise than on the lumped
    plant (lumped half-masses at its two ends), and the tip's mean height has a
    finite, nonzero derivative in the payload. One segment: the gradient's compile grows fast with
    the segments (two took 2.5 min of the suite); one runs the arc nodes and the payload through the
    gradient, and the terms between segments have their own tests (the autodiff Lagrangian, RK4)."""
    import jax
    import jax.numpy as jnp

    from tentacle import tentacle_closed_loop

    d = tentacle.resize(tentacle.read_tentacle(), 1)
    setpoints = np.full((40, 1), 12.0, np.float32)
    plants = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), d.plants)

    def height(payload, coupling):
        g = tentacle.geometry(jnp.asarray(d.lengths_m), jnp.asarray(d.twists_rad), jnp.asarray(d.masses_kg), payload,
                              jnp.asarray(d.stiffness_nm_per_rad), plants.a1, jnp.asarray(d.gravity_m_s2))
        out = tentacle_closed_loop(d.controllers, plants, g, setpoints, 10, 300, coupling=coupling, record_every=10)
        return jnp.mean(out.tip[:, 2]), out.q

    payload = jnp.float32(d.tip_payload_kg + 0.02)
    (_, q), slope = jax.value_and_grad(lambda m: height(m, "distributed"), has_aux=True)(payload)
    _, q_lumped = height(payload, "full")
    assert np.all(np.isfinite(q)) and np.isfinite(float(slope)) and float(slope) != 0.0
    assert np.abs(np.asarray(q) - np.asarray(q_lumped)).max() > 1e-3
