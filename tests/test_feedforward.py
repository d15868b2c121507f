"""The coordinator's coupled feedforward (tentacle._feedforward): the whole tentacle's inverse dynamics."""

import numpy as np
import pytest

import tentacle

H = 0.01  # the coordinator's period [s]


def _small_tentacle(segments=3):
    """The shipped tentacle cut to ``segments`` segments (its description's own plants)."""
    return tentacle.resize(tentacle.read_tentacle(), segments, 0)


def _smooth_path(n_seg, t):
    """Angles, rates and accelerations of a smooth path, ``(T, S)`` each (sines per segment)."""
    w = 2.0 * np.pi * np.linspace(0.3, 0.7, n_seg)
    amp = np.linspace(0.4, 0.2, n_seg)
    x = amp * np.sin(w * t[:, None])
    return x, amp * w * np.cos(w * t[:, None]), -amp * w**2 * np.sin(w * t[:, None])


def test_the_inverse_dynamics_drives_the_continuous_model_along_the_path():
    """(1) on exact derivatives: the input m* put into the coupled model (lumped and distributed)
    gives back the path's own accelerations, every segment, to rounding (float64)."""
    t = _small_tentacle(4)
    a1, a2, b = (np.asarray(getattr(t.plants, k), float) for k in ("a1", "a2", "b"))
    g = tentacle.model_geometry(t)
    x, v, a = _smooth_path(4, np.arange(300) * H)
    for coupling in ("full", "distributed"):
        m = (a + a2 * v + a1 * x) / b + tentacle.coupling_duty(g, b, x, v, a, coupling=coupling)
        core = b * m - a1 * x - a2 * v
        cols = lambda y: [y[:, i] for i in range(4)]  # noqa: E731
        accel = core + np.stack(tentacle.coupling_terms(g, cols(x), cols(v), cols(core), coupling, xp=np), axis=1)
        np.testing.assert_allclose(accel, a, atol=1e-9 * np.abs(a).max() + 1e-9)
        assert np.abs(m - (a + a2 * v + a1 * x) / b).max() > 0.5  # the coupling is a real part of it


def test_desired_motion_differences_and_lead():
    """Central differences at 100 Hz within 0.2 % of the exact rates and accelerations of a smooth
    path (O(h^2)), and each segment's column read its own lead ahead."""
    times = np.arange(500) * H
    x, v, a = _smooth_path(3, times)
    xs, vs, as_ = tentacle.desired_motion(x, H)
    inner = slice(2, -2)
    np.testing.assert_allclose(vs[inner], v[inner], atol=2e-3 * np.abs(v).max())
    np.testing.assert_allclose(as_[inner], a[inner], atol=2e-3 * np.abs(a).max())
    lead = np.array([0.0, 0.03, 0.055])
    ahead = tentacle.desired_motion(x, H, lead)[0]
    exact = _smooth_path(3, times + 0.055)[0][:, 2]
    np.testing.assert_allclose(ahead[:-10, 0], x[:-10, 0])
    np.testing.assert_allclose(ahead[:-10, 1], x[3:-7, 1])
    np.testing.assert_allclose(ahead[:-10, 2], exact[:-10], atol=2e-3 * np.abs(x).max())  # interpolated


def test_a_segment_alone_gets_its_own_inverse_and_eq_9_10_stays_the_papers():
    """One segment carrying nothing (massless, no payload: a segment's own half-mass sits at its tip):
    no coupling, m* = (x'' + a2 x' + a1 x) / b at the lead (half a
    period plus its dead time). And ``feedforward="eq9-10"`` is tentacle.plan_setpoints itself."""
    t = _small_tentacle(1)
    t = t._replace(tip_payload_kg=0.0, masses_kg=np.zeros(1))
    g = tentacle.model_geometry(t)
    times = np.arange(400) * H
    x_d = _smooth_path(1, times)[0]
    m = tentacle.inverse_dynamics_duty(g, t.plants, x_d, H)
    lead = 0.5 * H + float(t.plants.delay_s[0])
    xs, vs, as_ = tentacle.desired_motion(x_d, H, lead)
    p = t.plants
    np.testing.assert_allclose(m, (as_ + float(p.a2[0]) * vs + float(p.a1[0]) * xs) / float(p.b[0]), rtol=1e-12)
    reference = t.controllers.model
    ours = tentacle.plan_feedforward(reference, g, t.plants, x_d, 10, 1e-3, feedforward="eq9-10")
    np.testing.assert_array_equal(ours, tentacle.plan_setpoints(reference, x_d, 10, 1e-3)[0])
    with pytest.raises(ValueError, match="unknown feedforward"):
        tentacle.plan_feedforward(reference, g, t.plants, x_d, 10, 1e-3, feedforward="coupled")


def test_inverse_and_two_channel_setpoints_are_bounded_and_add_up():
    t = _small_tentacle(3)
    g = tentacle.model_geometry(t)
    x_d = 3.0 * _smooth_path(3, np.arange(400) * H)[0]  # large enough to saturate somewhere
    reference = t.controllers.model
    u = tentacle.plan_feedforward(reference, g, t.plants, x_d, 10, 1e-3)
    assert u.dtype == np.float32 and u.shape == x_d.shape and np.abs(u).max() == pytest.approx(30.0)
    u_c, u_ff = tentacle.two_channel_setpoints(reference, g, t.plants, x_d, 10, 1e-3)
    np.testing.assert_allclose(u_c + u_ff, u, atol=1e-5)
    assert np.abs(u_c).max() <= 30.0
    # u_c aims x_m at x_d itself, eq. 9-10 to the bit (the MIT rule compares x_m with the angle now)
    np.testing.assert_array_equal(u_c, tentacle.plan_setpoints(reference, x_d, 10, 1e-3)[0])


def test_gravity_correction_is_zero_on_plan_and_the_gravity_moment_difference_off_it():
    t = _small_tentacle(3)
    g = tentacle.model_geometry(t)
    q = np.array([0.2, -0.1, 0.3])
    np.testing.assert_array_equal(tentacle.gravity_correction(g, t.plants.b, q, np.zeros(3)), np.zeros(3))
    dev = np.array([0.01, 0.0, -0.02])
    expected = (tentacle.gravity_moments(g, list(q + dev), xp=np) - tentacle.gravity_moments(g, list(q), xp=np))
    np.testing.assert_allclose(tentacle.gravity_correction(g, t.plants.b, q, dev),
                               expected / (np.asarray(t.plants.b, float) * g.inertia), rtol=1e-12)


def test_on_the_coupled_plant_the_inverse_is_exact_open_loop_and_the_emulation_is_the_rollout():
    """Three segments of the shipped tentacle on the knob path (4 s), on the full coupled plant with
    the described valves (asymmetric chambers, a bias, the moment limit) and no drift (what the
    model leaves out): open loop, the whole tentacle's inverse dynamics through the inverted valves
    (tentacle.valve_duty) puts the tip within 0.1 mm of its path, where eq. 9-10 miss by
    millimetres. The two-channel emulation with u_ff = 0 scores what tentacle.run_tentacle_sim
    scores (the same tick, the same noise), and with the planned u_ff what the deployed law
    (segment.adaptive_mrac on the rollout's second channel) scores."""
    sim = tentacle.plan_tentacle_sim(segments=3, trajectory="knob", duration_s=4.0, seed=1)
    p = sim.plants
    np.testing.assert_array_equal(np.asarray(p.gain_pos)[:, 0], np.asarray(sim.tentacle.plants.gain_pos))
    assert np.abs(np.asarray(p.gain_pos) - 1.0).max() > 0.01 and np.abs(np.asarray(p.bias_duty)).max() > 0.1
    ideal = sim._replace(plants=p._replace(drift_gain=np.ones_like(p.drift_gain)))
    t = sim.tentacle
    g = tentacle.model_geometry(t)
    scores = {}
    for name in ("eq9-10", "inverse"):
        u_c = tentacle.plan_feedforward(t.controllers.model, g, t.plants, sim.plan.x_d, sim.setpoint_every, 1e-3,
                                        feedforward=name)
        scores[name] = tentacle.run_tentacle_sim(ideal._replace(setpoints=u_c)).summary["tip_rms_mm"]
    assert scores["inverse"]["open_loop"] < 0.1 < 3.0 < scores["eq9-10"]["open_loop"], scores
    emulated = tentacle.two_channel_tip_rms(ideal, ideal.setpoints, np.zeros_like(ideal.setpoints), g)
    for key in ("mrac", "open_loop"):
        assert emulated[key] == pytest.approx(scores["eq9-10"][key], rel=1e-3, abs=1e-3)
    u_c, u_ff = tentacle.plan_channels(t.controllers.model, g, t.plants, sim.plan.x_d, sim.setpoint_every, 1e-3,
                                       feedforward="two-channel")
    assert np.abs(u_ff).max() > 1.0  # the second channel carries something
    native = tentacle.run_tentacle_sim(ideal._replace(setpoints=u_c, u_ff=u_ff,
                                                      tentacle=t._replace(feedforward="two-channel")))
    emulated = tentacle.two_channel_tip_rms(ideal, u_c, u_ff, g)
    for key in ("mrac", "open_loop"):
        assert native.summary["tip_rms_mm"][key] == pytest.approx(emulated[key], rel=2e-3, abs=2e-3)


def test_sim_and_the_description_choose_the_feedforward_and_the_sim_sends_its_table():
    """``feedforward`` in the description (written and read back) or the argument: the sim's
    setpoints are then exactly :func:`tentacle.plan_feedforward`'s table; the default stays the
    paper's eq. 9-10 (:func:`tentacle.plan_setpoints`, bit for bit); a bad name is refused by name."""
    args = dict(segments=2, trajectory="knob", duration_s=2.5, coupling="none")
    default = tentacle.plan_tentacle_sim(**args)
    t = default.tentacle
    dt = float(np.asarray(t.controllers.dt_s).reshape(-1)[0])  # float32's 1 ms, as the sim plans with it
    assert t.feedforward == "eq9-10" and default.parameters["feedforward"] == "eq9-10"
    paper = tentacle.plan_setpoints(t.controllers.model, default.plan.x_d, default.setpoint_every, dt)[0]
    np.testing.assert_array_equal(default.setpoints, paper)
    inverse = tentacle.plan_tentacle_sim(**args, feedforward="inverse")
    table = tentacle.plan_feedforward(t.controllers.model, tentacle.model_geometry(t), t.plants, inverse.plan.x_d,
                                      inverse.setpoint_every, dt, feedforward="inverse")
    np.testing.assert_array_equal(inverse.setpoints, table)
    assert inverse.parameters["feedforward"] == "inverse" and not np.allclose(table, paper)
    with pytest.raises(ValueError, match="feedforward must be one of eq9-10, inverse"):
        tentacle.plan_tentacle_sim(**args, feedforward="coupled")


def test_a_description_carries_its_feedforward_and_refuses_an_unknown_one(tmp_path):
    path = tentacle.write_tentacle(tentacle.read_tentacle()._replace(feedforward="inverse"), tmp_path / "t.toml")
    assert 'feedforward = "inverse"' in path.read_text()
    again = tentacle.read_tentacle(path)
    assert again.feedforward == "inverse"
    sim = tentacle.plan_tentacle_sim(path, segments=2, trajectory="knob", duration_s=2.5, coupling="none")
    assert sim.parameters["feedforward"] == "inverse"
    path.write_text(path.read_text().replace('feedforward = "inverse"', 'feedforward = "coupled"'))
    with pytest.raises(tentacle.DescriptionError, match=r"feedforward.*must be one of 'eq9-10', 'inverse'"):
        tentacle.read_tentacle(path)
