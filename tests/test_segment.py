"""The paper's laws for one segment: hand-computed values, errata conventions, guards."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
from segment import ReferenceModelState


def model(**kw):
    return segment.controller_params(**kw).model


# --- units and errata conventions -------------------------------------------------------

def test_the_laws_answer_in_the_library_of_their_inputs():
    """NumPy in, NumPy out (the embedded loop); a JAX array or a tracer among the inputs, JAX."""
    u_c, theta = np.array([0.5, np.nan], np.float32), np.float32(2.0)
    duty = segment.mrac_duty(u_c, theta)
    assert type(duty) is np.ndarray and duty.tolist() == [51.0, 50.0]  # NaN -> the valves' centre
    mixed = segment.mrac_duty(u_c, jnp.float32(2.0))
    assert isinstance(mixed, jax.Array) and np.asarray(mixed).tolist() == [51.0, 50.0]
    traced = jax.jit(lambda u: segment.saturate_uc(u, 1.0))(jnp.array([3.0, -0.5, jnp.inf]))
    assert np.asarray(traced).tolist() == [1.0, -0.5, 0.0]
    plain = segment.saturate_uc(3.0, 1.0)  # Python floats: NumPy
    assert not isinstance(plain, jax.Array) and float(plain) == 1.0


def test_gamma_conversion_is_degrees_squared():
    assert segment.gamma_from_paper(0.02) == pytest.approx(0.02 * (180 / math.pi) ** 2)
    assert segment.gamma_from_paper(0.02) == pytest.approx(65.6535, rel=1e-4)
    assert segment.gamma_to_paper(segment.gamma_from_paper(0.005)) == pytest.approx(0.005)
    params = segment.controller_params(gamma_paper=0.01)
    assert float(params.gamma) == pytest.approx(0.01 * segment.GAMMA_PAPER_TO_SI, rel=1e-6)


def test_a1_is_stiffness_identified_time_constants():
    # errata 1: s^2 + a2 s + a1 with the identified numbers gives tau1 = 0.1107 s, tau2 = 2.14 ms
    roots = np.roots([1.0, 476.4912, 4221.8])
    taus = sorted(-1.0 / roots)
    assert taus[1] == pytest.approx(0.1107, abs=5e-4)
    assert taus[0] == pytest.approx(0.002139, abs=2e-6)
    # eq. 3: a1 = 1/(tau1 tau2), b = C0 a1 / u with u = 30 -> C0 = 0.8366 rad
    assert 1.0 / (taus[0] * taus[1]) == pytest.approx(4221.8, rel=1e-6)
    assert 117.74 * 30 / 4221.8 == pytest.approx(0.8366, abs=1e-4)


def test_reference_model_dc_gain_uses_a1m_as_stiffness():
    p = model(bm=80.0, hold_s=0.0)
    state = ReferenceModelState(jnp.float32(0.0), jnp.float32(0.0))
    step = jax.jit(segment.reference_model_step)
    for n in range(3000):
        state = step(p, state, 20.0, n * 1e-3, 1e-3)
    assert float(state.x_m) == pytest.approx(80.0 * 20.0 / 4000.0, rel=1e-3)


def test_mit_rule_sign_lagging_plant_raises_theta():
    # errata 3: x < x_m while x_m > 0 must increase theta (more input)
    theta = segment.mit_rule_update(1.0, x_measured=0.1, x_m=0.2, gamma=10.0, dt=1e-3, theta_min=0.0, theta_max=10.0)
    assert float(theta) == pytest.approx(1.0 + 10.0 * (0.2 - 0.1) * 0.2 * 1e-3)
    leading = segment.mit_rule_update(1.0, 0.3, 0.2, 10.0, 1e-3, 0.0, 10.0)
    assert float(leading) < 1.0
    # negative half: x_m < 0 and x > x_m (lagging) also raises theta
    assert float(segment.mit_rule_update(1.0, -0.1, -0.2, 10.0, 1e-3, 0.0, 10.0)) > 1.0


# --- laws against hand-computed values ------------------------------------------------

def test_reference_model_step_hand_computed():
    p = model(a1m=4000.0, a2m=460.0, bm=80.0, hold_s=0.05)
    s = ReferenceModelState(jnp.float32(0.1), jnp.float32(2.0))
    dt = 1e-3
    accel = -4000 * 0.1 - 460 * 2.0 + 80 * 10.0  # eq. 6
    nxt = segment.reference_model_step(p, s, 10.0, 0.06, dt)
    assert float(nxt.x_m) == pytest.approx(0.1 + 2.0 * dt + 0.5 * accel * dt * dt, rel=1e-6)  # eq. 7
    assert float(nxt.v_m) == pytest.approx(2.0 + accel * dt, rel=1e-6)  # eq. 8
    held = segment.reference_model_step(p, s, 10.0, 0.049, dt)  # inside the 50 ms start hold
    assert float(held.x_m) == pytest.approx(0.1 + 2.0 * dt, rel=1e-6)
    assert float(held.v_m) == pytest.approx(2.0)
    saturated = segment.reference_model_step(p, ReferenceModelState(0.0, 0.0), 1000.0, 1.0, dt)
    assert float(saturated.v_m) == pytest.approx(80 * 30.0 * dt, rel=1e-6)  # u_c clipped to 30


def test_inverse_dynamics_hand_computed():
    p = model(a1m=4000.0, a2m=460.0, bm=100.0)
    x_d, x_m, v_m, x_past, h = 0.2, 0.1, 1.0, 0.09, 0.01
    accel = (x_d - 2 * x_m + x_past) / h**2  # eq. 9
    expected = (accel + 4000 * x_m + 460 * v_m) / 100.0  # eq. 10
    assert abs(expected) < 30
    assert float(segment.inverse_dynamics_uc(p, x_d, x_m, v_m, x_past, h)) == pytest.approx(expected, rel=1e-5)
    assert float(segment.inverse_dynamics_uc(p, 1.0, 0.0, 0.0, 0.0, h)) == 30.0
    assert float(segment.inverse_dynamics_uc(p, -1.0, 0.0, 0.0, 0.0, h)) == -30.0


def test_duty_law_eq4_and_output_limit():
    assert float(segment.mrac_duty(10.0, 1.5)) == pytest.approx(65.0)
    assert float(segment.mrac_duty(30.0, 5.0)) == 80.0
    assert float(segment.mrac_duty(-30.0, 5.0)) == 20.0
    assert float(segment.mrac_duty(jnp.nan, 1.0)) == 50.0


def test_theta_guard_nonfinite_measurement_and_bounds():
    assert float(segment.mit_rule_update(0.8, jnp.nan, 0.3, 65.0, 1e-3, 0.0, 10.0)) == pytest.approx(0.8)
    assert float(segment.mit_rule_update(0.8, -jnp.inf, 0.3, 65.0, 1e-3, 0.0, 10.0)) == pytest.approx(0.8)
    assert float(segment.mit_rule_update(9.99, -1e6, 1e3, 65.0, 1e-3, 0.0, 10.0)) == 10.0
    assert float(segment.mit_rule_update(0.01, 1e6, 1e3, 65.0, 1e-3, 0.0, 10.0)) == 0.0


def test_saturation_safe_output_and_the_end_of_the_start_hold():
    assert float(segment.saturate_uc(jnp.nan, 30.0)) == 0.0 and float(segment.saturate_uc(-jnp.inf, 30.0)) == 0.0
    assert float(segment.saturate_uc(45.0, 30.0)) == 30.0 and float(segment.saturate_uc(-45.0, 30.0)) == -30.0
    p = segment.ReferenceModelParams(*(jnp.float32(v) for v in (4000.0, 460.0, 80.0, 0.05, 30.0)))
    rest = ReferenceModelState(jnp.float32(0.0), jnp.float32(0.0))
    held = segment.reference_model_step(p, rest, 20.0, jnp.float32(0.049), 1e-3)
    moving = segment.reference_model_step(p, rest, 20.0, jnp.float32(0.05), 1e-3)  # t = hold_s: the hold is over
    assert float(held.v_m) == 0.0
    assert float(moving.v_m) == pytest.approx(80.0 * 20.0 * 1e-3, rel=1e-5)


def test_controller_step_order_and_open_loop():
    params = segment.controller_params(gamma_paper=0.02, bm=100.0, hold_s=0.0)
    for ctrl in (segment.inverse_dynamics(), segment.inverse_dynamics_mrac()):
        state = ctrl.init(params)
        out, state = ctrl.step(params, state, segment.SegmentObs(jnp.float32(0.1), jnp.float32(0.0)))
        # tick 0: x_m = 0 so theta is unchanged, u_c from eq. 9-10 with x_m(n-k) = 0
        assert float(out.theta) == 1.0
        assert float(out.u_c) == pytest.approx(min(30.0, 0.1 / 0.01**2 / 100.0))
        assert float(out.duty) == pytest.approx(50.0 + float(out.u_c))
        assert int(state.tick) == 1


def test_reference_model_matches_scipy_exact_discretization():
    import scipy.signal  # half a second to import: only where it is used
    """The constant-acceleration model (eq. 6-8) against SciPy's exact ZOH discretization
    of b_m / (s^2 + a2m s + a1m) at 1 kHz. Tolerance: 1 % of the step's DC value and 1 %
    of the sine's peak (the explicit scheme's error is about 0.4 % and 0.6 %)."""
    dt, n = 1e-3, 1000
    p = model(bm=80.0, hold_s=0.0)
    a = np.array([[0.0, 1.0], [-4000.0, -460.0]])
    ad, bd, *_ = scipy.signal.cont2discrete((a, np.array([[0.0], [80.0]]), np.eye(1, 2), np.zeros((1, 1))), dt)

    def simulate(u):
        def body(s, un):
            k, uu = un
            return segment.reference_model_step(p, s, uu, k * dt, dt), s.x_m
        _, xs = jax.lax.scan(body, ReferenceModelState(jnp.float32(0), jnp.float32(0)),
                             (jnp.arange(n, dtype=jnp.float32), jnp.asarray(u, jnp.float32)))
        x, exact = np.zeros(2), []
        for uu in u:
            exact.append(x[0])
            x = ad @ x + bd[:, 0] * uu
        return np.asarray(xs), np.asarray(exact)

    ours, exact = simulate(np.full(n, 20.0))
    assert np.max(np.abs(ours - exact)) < 0.01 * (80 * 20 / 4000)
    t = np.arange(n) * dt
    ours, exact = simulate(20 * np.sin(2 * np.pi * 2.0 * t))
    assert np.max(np.abs(ours - exact)) < 0.01 * np.max(np.abs(exact))


# --- bad input at the API boundary -----------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    (dict(dt=0.0), "dt must be > 0"),
    (dict(dt=-1e-3), "dt must be > 0"),
    (dict(gamma_paper=-0.01), "gamma_paper must be >= 0"),
    (dict(gamma_si=-1.0), "gamma must be >= 0"),
    (dict(gamma_paper=float("nan")), "must be finite"),
    (dict(bm=0.0), "bm must be > 0"),
    (dict(theta_init=20.0), "theta_min <= theta_init <= theta_max"),
    (dict(duty_min=60.0), "duty_min < duty_center < duty_max"),
    (dict(gamma_paper=0.1, gamma_si=1.0), "not both"),
])
def test_controller_params_rejects_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        segment.controller_params(**kwargs)


def test_controller_constructors_reject_bad_horizon_and_name():
    with pytest.raises(ValueError, match="positive integer"):
        segment.inverse_dynamics_mrac(0)
    with pytest.raises(ValueError, match="positive integer"):
        segment.inverse_dynamics(2.5)
    with pytest.raises(ValueError, match="unknown controller"):
        segment.get_controller("pid")
    assert segment.inverse_dynamics_mrac(10) is segment.inverse_dynamics_mrac()


@functools.cache
def _zoh_jacobian(zoh):
    """d(Phi, Gamma)/d(a1, a2, b) of a discretization, compiled once for every case (dt traced)."""
    return jax.jit(jax.jacfwd(lambda p, dt: jnp.concatenate(zoh(p[0], p[1], p[2], dt))))


@pytest.mark.parametrize("a1, a2, dt", [
    (4221.8, 476.4912, 1e-3),  # the identified plant at 1 kHz: real poles, the closed form's cosh/sinh
    (4221.8, 476.4912, 0.025),  # the same at 40 Hz
    (100.0, 20.0, 1e-3),  # a repeated pole (d = 0): the series
    (100.0, 20.0 + 1e-6, 1e-3),  # next to it, on either side of the series' edge
    (100.0, 20.2, 1e-3),
    (4000.0, 10.0, 1e-3),  # complex poles: cos and sin
    (4000.0, 10.0, 0.03),
    (1e4, 1e5, 1e-3),  # a very fast pole beside a slow one
])
def test_closed_form_zoh_equals_the_matrix_exponential_and_scipy(a1, a2, dt):
    import scipy.signal

    from segment import zoh_matrices_closed_form

    b = 117.74
    with jax.enable_x64(True):
        args = (jnp.float64(a1), jnp.float64(a2), jnp.float64(b), jnp.float64(dt))
        closed, expm = jax.jit(zoh_matrices_closed_form)(*args), jax.jit(segment.zoh_matrices)(*args)
        for ours, theirs in zip(closed, expm, strict=True):
            np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-9, atol=1e-15)
        ad, bd, *_ = scipy.signal.cont2discrete((np.array([[0.0, 1.0], [-a1, -a2]]), np.array([[0.0], [b]]),
                                                 np.eye(1, 2), np.zeros((1, 1))), dt)
        np.testing.assert_allclose(np.asarray(closed[0]), ad.ravel(), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(np.asarray(closed[1]), bd.ravel(), rtol=1e-9)
        # the output-error fit differentiates through it (forward mode): same derivatives, all finite
        params = jnp.array([a1, a2, b])
        d_closed = _zoh_jacobian(zoh_matrices_closed_form)(params, jnp.float64(dt))
        d_expm = _zoh_jacobian(segment.zoh_matrices)(params, jnp.float64(dt))
        assert np.all(np.isfinite(np.asarray(d_closed)))
        np.testing.assert_allclose(np.asarray(d_closed), np.asarray(d_expm), rtol=1e-7,
                                   atol=1e-9 * float(jnp.max(jnp.abs(d_expm))))


def test_fit_programs_compile_with_the_older_fusion_emitters_on_cpu(monkeypatch):
    """`segment._xla.fit_jit` passes its options to XLA on the CPU (an option XLA does not
    know is refused, which shows they arrive), and none where this jaxlib is not known to
    take them; calls and `lower` are the jitted function's."""
    from segment import _xla

    def make():
        @_xla.fit_jit(static_argnames=("k",))
        def scaled(x, k):
            return x * k

        return scaled

    assert _xla.OLDER_FUSION_EMITTERS == {"xla_cpu_use_fusion_emitters": False}
    if _xla.older_fusion_emitters_known():  # this jaxlib takes the option: the fit runs with it
        assert float(make()(jnp.float32(2.0), 3)) == 6.0
    monkeypatch.setattr(_xla, "OLDER_FUSION_EMITTERS", {"xla_cpu_no_such_option": False})
    monkeypatch.setattr(_xla, "older_fusion_emitters_known", lambda: True)
    with pytest.raises(Exception, match="No such compile option: 'xla_cpu_no_such_option'"):
        make().lower(jnp.float32(2.0), 3).compile()
    monkeypatch.setattr(_xla, "older_fusion_emitters_known", lambda: False)
    scaled = make()
    assert float(scaled(jnp.float32(2.0), 3)) == 6.0 and scaled.__name__ == "scaled"
    assert float(scaled.lower(jnp.float32(2.0), 4).compile()(jnp.float32(2.0))) == 8.0
