"""The coordinator's tip-payload estimate (tentacle._payload): its plan sensitivity, the simulated
loop and the deployed coordinator's observer, and the description's gain."""

import numpy as np
import pytest

import segment
import tentacle

H = 0.01  # the coordinator's period [s]
DT = 1e-3


def _plan(segments=3, duration_s=8.0, trajectory="knob"):
    t = tentacle.resize(tentacle.read_tentacle(), segments, 0)._replace(feedforward="two-channel")
    plan, _, _ = tentacle.plan_path(t, trajectory, duration_s, 0)
    return t, plan


def test_the_sensitivity_is_the_plans_change_per_kilogram_and_the_weights_its_normalized_regressor():
    """``s`` is the two-channel u_ff planned for a heavier tip less the one planned for the
    described tip, per kg (the plan is linear in the payload up to the valves' inverse, so half
    the step gives half the change); the weights are ``phi / (alpha + sum phi^2)`` with ``phi =
    (b / a1) s``; the bounds keep the total payload within the description's."""
    t, plan = _plan()
    adaptation = tentacle.payload_adaptation(t, plan.x_d, 10, DT, gain=2.0)
    step = max(t.tip_payload_kg, 0.005)
    u_ff = {m: tentacle.two_channel_setpoints(t.controllers.model, tentacle.model_geometry(t._replace(tip_payload_kg=m)),
                                              t.plants, plan.x_d, 10, DT)[1].astype(float)
            for m in (t.tip_payload_kg, t.tip_payload_kg + step, t.tip_payload_kg + 0.5 * step)}
    s = np.asarray(adaptation.sensitivity, float)
    np.testing.assert_allclose(s, (u_ff[t.tip_payload_kg + step] - u_ff[t.tip_payload_kg]) / step, rtol=1e-5, atol=1e-3)
    half = (u_ff[t.tip_payload_kg + 0.5 * step] - u_ff[t.tip_payload_kg]) / (0.5 * step)
    assert np.median(np.abs(half - s)) < 0.02 * np.median(np.abs(s))
    assert np.all(np.abs(s).max(axis=0) > 1.0)  # every segment carries part of the tip's weight
    phi = (np.asarray(t.plants.b, float) / np.asarray(t.plants.a1, float)) * s
    power = np.sum(phi**2, axis=1, keepdims=True)
    alpha = 0.1 * np.mean(power)
    np.testing.assert_allclose(adaptation.weights, phi / (alpha + power), rtol=1e-4, atol=1e-9)
    assert float(adaptation.gain) == 2.0 and float(adaptation.low) == pytest.approx(-t.tip_payload_kg)
    assert float(adaptation.high) == pytest.approx(100.0 - t.tip_payload_kg)


def test_in_the_simulated_loop_the_estimate_finds_a_doubled_payload_and_the_tip_follows_better():
    """The shipped tentacle on its own lumped model along its figure-eight, the tip payload twice
    the described one from the start, two tentacles side by side: without the estimate (gain 0)
    it stays 0 and the tip sags off its path; with gamma_p = 2 1/s it reaches the extra payload
    within 25 % in 8 s, and the tip's RMS over the last 4 s falls by more than a third (measured:
    9.8 g of 10, 5.9 -> 3.2 mm)."""
    t, plan = _plan(segments=8, trajectory="figure-eight")
    u_c, u_ff = tentacle.plan_channels(t.controllers.model, tentacle.model_geometry(t), t.plants, plan.x_d, 10, DT,
                                       feedforward="two-channel")
    adaptation = tentacle.payload_adaptation(t, plan.x_d, 10, DT)._replace(gain=np.array([0.0, 2.0], np.float32))
    s = len(t.lengths_m)
    a1 = np.broadcast_to(np.asarray(t.plants.a1)[:, None], (s, 2))
    heavy = tentacle.geometry(t.lengths_m[:, None], t.twists_rad[:, None], np.broadcast_to(t.masses_kg[:, None], (s, 2)),
                              2.0 * t.tip_payload_kg, t.stiffness_nm_per_rad[:, None], a1, t.gravity_m_s2)
    plants = tentacle.segment_columns(t.plants)
    trace = tentacle.tentacle_rollout(tentacle.segment_columns(t.controllers), plants, heavy, u_c, 10, 8.0,
                                      coupling="full", feedforward=u_ff, controller=segment.adaptive_mrac(),
                                      payload=adaptation)
    assert trace.payload_kg.shape == (2,)
    assert trace.payload_kg[0] == 0.0
    assert trace.payload_kg[1] == pytest.approx(t.tip_payload_kg, rel=0.25)
    r, _, nb = trace.q.shape
    tips = tentacle.tip_path(t.lengths_m, t.twists_rad, np.moveaxis(trace.q, 2, 1).reshape(r * nb, s))
    goal = tentacle.tip_path(t.lengths_m, t.twists_rad, tentacle.resample(plan.t, plan.x_d, trace.t))
    late = trace.t >= 4.0
    err = np.linalg.norm(tips.reshape(r, nb, 3) - goal[:, None, :], axis=2)[late]
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert rms[1] < 0.67 * rms[0], rms


def test_the_deployed_observer_adds_up_what_the_simulated_loop_adds_tick_by_tick():
    """:class:`tentacle.PayloadObserver` fed each segment's telemetry batches (10 samples, any
    order of segments) ends where the rollout's per-tick sum of :func:`tentacle.payload_increment`
    over all segments ends (float64 against float32 rounding); a NaN sample adds nothing; the
    estimate stops at its bounds."""
    t, plan = _plan(duration_s=4.0)
    adaptation = tentacle.payload_adaptation(t, plan.x_d, 10, DT, gain=3.0)
    rng = np.random.default_rng(0)
    n_ticks, s = 2000, len(t.lengths_m)
    error = 0.02 * rng.standard_normal((n_ticks, s)) + 0.01
    rows = np.arange(n_ticks) // 10
    per_tick = 0.0
    for k in range(n_ticks):
        per_tick += float(tentacle.payload_increment(np.asarray(adaptation.weights[rows[k]], float), error[k], 3.0, DT))
    observer = tentacle.PayloadObserver(adaptation, DT)
    for start in range(0, n_ticks, 10):
        for i in rng.permutation(s):
            observer.add(int(i), rows[start:start + 10], error[start:start + 10, i])
    assert observer.samples == n_ticks * s
    assert per_tick != 0.0
    assert observer.estimate_kg == pytest.approx(per_tick, rel=1e-5)
    before = observer.estimate_kg
    observer.add(0, [5], [np.nan])
    assert observer.estimate_kg == before and observer.samples == n_ticks * s
    observer.add(0, np.zeros(10, int), np.full(10, -1e6))  # far past the bound
    assert observer.estimate_kg in (pytest.approx(float(adaptation.low)), pytest.approx(float(adaptation.high)))
    np.testing.assert_allclose(observer.correction(7), observer.estimate_kg * np.asarray(adaptation.sensitivity[7]),
                               rtol=1e-6)


def test_the_description_carries_the_gain_and_refuses_it_out_of_range_or_without_two_channels(tmp_path):
    t = tentacle.read_tentacle()._replace(feedforward="two-channel", payload_gain_per_s=2.5)
    path = tentacle.write_tentacle(t, tmp_path / "t.toml")
    assert "payload_gain_per_s = 2.5" in path.read_text()
    assert tentacle.read_tentacle(path).payload_gain_per_s == 2.5
    assert tentacle.read_tentacle().payload_gain_per_s == 0.0  # off unless a description says so
    text = path.read_text()
    for bad, why in (("-1.0", "payload_gain_per_s"), ("1000.0", "payload_gain_per_s"), ("nan", "payload_gain_per_s")):
        path.write_text(text.replace("payload_gain_per_s = 2.5", f"payload_gain_per_s = {bad}"))
        with pytest.raises(tentacle.DescriptionError, match=why):
            tentacle.read_tentacle(path)
    path.write_text(text.replace('feedforward = "two-channel"', 'feedforward = "eq9-10"'))
    with pytest.raises(tentacle.DescriptionError, match="payload_gain_per_s.*two-channel"):
        tentacle.read_tentacle(path)


def test_the_sim_runs_the_estimate_on_its_mrac_half_only_and_refuses_it_without_two_channels():
    args = dict(segments=2, trajectory="knob", duration_s=2.5, coupling="none", batch=2)
    sim = tentacle.plan_tentacle_sim(**args, feedforward="two-channel", payload_gain=2.0)
    np.testing.assert_array_equal(sim.payload.gain, [2.0, 2.0, 0.0, 0.0])
    assert sim.parameters["payload_gain_per_s"] == 2.0
    assert tentacle.plan_tentacle_sim(**args, feedforward="two-channel").payload is None
    result = tentacle.run_tentacle_sim(sim)
    assert np.all(result.trace.payload_kg[2:] == 0.0) and np.all(np.isfinite(result.trace.payload_kg))
    assert result.summary["payload_estimate_kg"] == float(np.median(result.trace.payload_kg[:2]))
    for feedforward, gain, why in (("eq9-10", 2.0, "two-channel"), ("two-channel", -1.0, r"\[0, 100\]")):
        with pytest.raises(segment.ParameterError, match=why) as info:
            tentacle.plan_tentacle_sim(**args, feedforward=feedforward, payload_gain=gain)
        assert info.value.parameter == "payload_gain"


def test_a_batch_in_parts_runs_as_one_program_does():
    """``shards=2``: the tentacles in two parts, one thread each on one single-device program,
    each part's carry (the payload estimate with it) kept across the chunks; the records and the
    estimate are the one-part run's (float32 rounding aside), tentacle for tentacle."""
    t, plan = _plan(segments=2, duration_s=2.0)
    u_c, u_ff = tentacle.plan_channels(t.controllers.model, tentacle.model_geometry(t), t.plants, plan.x_d, 10, DT,
                                       feedforward="two-channel")
    b, s = 4, len(t.lengths_m)
    adaptation = tentacle.payload_adaptation(t, plan.x_d, 10, DT)._replace(
        gain=np.array([0.0, 2.0, 4.0, 8.0], np.float32))
    a1 = np.broadcast_to(np.asarray(t.plants.a1)[:, None], (s, b))
    heavy = tentacle.geometry(t.lengths_m[:, None], t.twists_rad[:, None], np.broadcast_to(t.masses_kg[:, None], (s, b)),
                              np.array([1.0, 2.0, 3.0, 2.0]) * t.tip_payload_kg, t.stiffness_nm_per_rad[:, None], a1,
                              t.gravity_m_s2)
    runs = [tentacle.tentacle_rollout(tentacle.segment_columns(t.controllers), tentacle.segment_columns(t.plants), heavy,
                                      u_c, 10, 2.0, coupling="full", feedforward=u_ff, controller=segment.adaptive_mrac(),
                                      payload=adaptation, chunk_s=0.5, shards=shards, seed=3)
            for shards in (1, 2)]
    one, two = runs
    assert one.q.shape == two.q.shape == (one.t.size, s, b) and one.payload_kg.shape == two.payload_kg.shape == (b,)
    assert np.ptp(one.payload_kg) > 0.0  # the tentacles differ, so a part put in another's place would show
    for field in ("q", "x_m", "u_c", "duty", "theta"):
        np.testing.assert_allclose(getattr(two, field), getattr(one, field), rtol=1e-4, atol=1e-5, err_msg=field)
    np.testing.assert_allclose(two.payload_kg, one.payload_kg, rtol=1e-4, atol=1e-7)
