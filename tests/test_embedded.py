"""The embedded 1 kHz loop: the same laws as the JAX controller, tick-boundary setpoints, watchdog, safe state."""

import time

import jax
import numpy as np
import pytest

import segment
import segment.embedded
import sims
from segment.embedded import RingStats, loop_state, loop_step


class RecordingHardware:
    """A hardware adapter that holds the angle it is told and records every duty written."""

    def __init__(self, n):
        self.n_segments = n
        self.angle = np.zeros(n, np.float32)
        self.duties = []
        self.safe_calls = 0

    def read_sensor(self, tick):
        return self.angle.copy()

    def write_duty(self, tick, duty):
        self.duties.append(np.array(duty))

    def safe_state(self):
        self.safe_calls += 1

    def close(self):
        self.safe_state()


def _params(n):
    return segment.controller_params(gamma_paper=np.linspace(0.0, 0.02, n), bm=100.0,
                                     theta_init=np.linspace(0.8, 1.2, n))


@pytest.mark.parametrize("mode", ["u_c", "x_d"])
def test_numpy_loop_step_equals_the_jax_controller(mode):
    """One source of the laws: the loop's NumPy step and segment's JAX step agree tick for tick,
    NaN readings included."""
    n, ticks = 5, 600
    params = _params(n)
    controller = segment.get_controller(segment.embedded.MODES[mode])
    k = controller.horizon_ticks
    rng = np.random.default_rng(0)
    reference = (rng.normal(0, 10, (ticks, n)) if mode == "u_c" else rng.normal(0, 0.3, (ticks, n))).astype(np.float32)
    measured = rng.normal(0, 0.2, (ticks, n)).astype(np.float32)
    measured[100:105, 2] = np.nan
    np_params = jax.tree.map(lambda a: np.array(np.broadcast_to(np.asarray(a, np.float32), (n,))), params)
    state = loop_state(np_params.theta_init, k)
    jax_state = controller.init(jax.tree.map(lambda a: np.broadcast_to(np.asarray(a, np.float32), (n,)), params))
    step = jax.jit(controller.step)
    safe = np.zeros(n, bool)
    for tick in range(ticks):
        sample, state = loop_step(np_params, state, tick, reference[tick], measured[tick], safe, k)
        out, jax_state = step(params, jax_state, segment.SegmentObs(reference[tick], measured[tick]))
        np.testing.assert_allclose(sample[0], out.x_m, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sample[2], out.theta, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sample[3], out.u_c, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(sample[4], out.duty, rtol=1e-5, atol=1e-4)
    assert np.all(np.isfinite(state.theta))


def test_the_loop_on_a_simulated_plant_equals_a_sims_rollout():
    """The node's loop (EmbeddedLoop + SimulatedHardware) reproduces sims.rollout on the same
    heterogeneous plants and setpoints, within float32 tolerance."""
    n, ticks = 8, 3000
    plants = sims.sample_population(n, seed=1)
    params = segment.controller_params(gamma_paper=0.005, bm=100.0)
    loop = segment.embedded.EmbeddedLoop(params, sims.SimulatedHardware(plants, 0.001, seed=3), mode="u_c")
    u_c = (10 * np.sin(np.arange(ticks) / 200.0)[:, None] * np.linspace(0.5, 1.5, n)).astype(np.float32)
    rows = []
    for tick in range(ticks):
        if tick % 10 == 0:
            for i in range(n):
                loop.offer_setpoint(i, u_c[tick, i], tick, time.monotonic_ns())
        sample, _ = loop.tick()
        rows.append(sample)
    rows = np.array(rows)
    held = np.repeat(u_c[::10], 10, axis=0)
    trace = sims.rollout(segment.mrac(), params, plants, sims.samples(held, 0.001), ticks * 0.001, seed=3,
                         full_rate=True)
    np.testing.assert_allclose(rows[:, 0, :].T, np.asarray(trace.x), atol=1e-4)
    np.testing.assert_allclose(rows[:, 5, :].T, np.asarray(trace.duty), atol=1e-3)
    np.testing.assert_allclose(rows[:, 3, :].T, np.asarray(trace.theta), atol=1e-4)
    assert np.abs(np.asarray(trace.x)).max() > 0.05  # the plants really moved


def test_setpoints_apply_at_the_next_tick_boundary_newest_wins():
    hw = RecordingHardware(2)
    loop = segment.embedded.EmbeddedLoop(_params(2), hw)
    loop.offer_setpoint(0, 5.0, 1, time.monotonic_ns())
    loop.offer_setpoint(0, 7.0, 2, time.monotonic_ns())  # arrives before the boundary: replaces 5
    sample, _ = loop.tick()
    assert sample[4, 0] == pytest.approx(7.0) and loop.last_seq[0] == 2 and loop.applied[0] == 1
    assert sample[5, 1] == 50.0 and loop.safe[1]  # segment 1 never got a setpoint: waiting, valves at 50 %
    assert loop.latency_ns.count == 1


def test_watchdog_trips_to_the_safe_state_and_resumes():
    hw = RecordingHardware(1)
    loop = segment.embedded.EmbeddedLoop(_params(1), hw, watchdog_s=0.02)
    hw.angle[:] = 0.05
    loop.offer_setpoint(0, 10.0, 1, 0)
    for _ in range(20):  # within the timeout: driven, adapting
        sample, trips = loop.tick()
        assert not trips[0]
    assert sample[5, 0] != 50.0
    theta_at_trip = None
    tripped_at = None
    for tick in range(20, 40):
        sample, trips = loop.tick()
        if trips[0]:
            tripped_at, theta_at_trip = tick, sample[3, 0]
        if tripped_at is not None:
            assert sample[5, 0] == 50.0 and sample[3, 0] == theta_at_trip  # valves at 50 %, theta frozen
    assert tripped_at == 21  # the 21st tick without a setpoint (20 ms at 1 kHz) is the first safe one
    assert loop.trips[0] == 1  # one trip, however long it lasts
    loop.offer_setpoint(0, -5.0, 2, 0)
    sample, _ = loop.tick()
    assert not loop.safe[0] and sample[5, 0] != 50.0 and sample[4, 0] == pytest.approx(-5.0)


def test_a_failed_sensor_read_keeps_theta_and_is_flagged():
    hw = RecordingHardware(1)
    loop = segment.embedded.EmbeddedLoop(_params(1), hw)
    loop.offer_setpoint(0, 10.0, 1, 0)
    for _ in range(5):
        hw.angle[:] = 0.01
        sample, _ = loop.tick()
    theta = sample[3, 0]
    hw.angle[:] = np.nan
    sample, _ = loop.tick()
    assert sample[3, 0] == pytest.approx(theta) and sample[0, 0] == pytest.approx(0.01)  # last good x reported
    assert loop.sensor_fault[0] and np.isfinite(sample).all()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="loop mode"):
        segment.embedded.EmbeddedLoop(_params(1), RecordingHardware(1), mode="torque")
    with pytest.raises(ValueError, match="watchdog"):
        segment.embedded.EmbeddedLoop(_params(1), RecordingHardware(1), watchdog_s=0.0)


def test_scheduler_counts_late_and_missed_ticks():
    sched = segment.embedded.Scheduler(0.001, spin_s=0.0002)
    for n in range(30):
        sched.wait()
        if n == 10:
            time.sleep(0.004)  # an overrun: the next ticks start late
    assert sched.missed >= 2
    late = sched.lateness_ns.window()
    assert late.size == 30 and late.max() > 1_000_000


def test_a_skipping_scheduler_runs_late_wakes_in_the_slot_wall_time_is_in():
    sched = segment.embedded.Scheduler(0.01, skip_missed=True)
    sched.wait()
    time.sleep(0.045)  # slots 1..3 pass: the next wake is in slot 4 or later, and those before it are skipped
    for waits in (2, 3):
        woke = sched.wait()
        assert sched.n - 1 == (woke - sched.start_ns) // sched.period_ns  # the slot wall time is in
        assert sched.lateness_ns.window()[-1] < sched.period_ns  # late within its own slot only
        assert sched.n - sched.missed == waits  # every slot either ran once or was skipped
    assert sched.missed >= 3


def test_ring_stats_windows():
    ring = RingStats(4)
    assert ring.percentile_us(50) == -1.0
    for v in range(1, 7):
        ring.add(v * 1000)
    assert sorted(ring.window().tolist()) == [3000, 4000, 5000, 6000]
    assert sorted(ring.recent(2).tolist()) == [5000, 6000] and ring.max_us() == 6.0


def test_ring_stats_summary_is_numpys_percentiles_from_one_sort():
    rng = np.random.default_rng(3)
    ring = RingStats(4096)
    assert ring.summary_us((50, 99)) == (-1.0, -1.0)
    for v in rng.integers(0, 3_000_000, 5000):
        ring.add(int(v))
    for last in (None, 1, 2, 999, 1000):
        w = ring.window() if last is None else ring.recent(last)
        expected = [np.percentile(w, q) / 1e3 for q in (0, 50, 99, 99.9)] + [w.max() / 1e3]
        np.testing.assert_allclose(ring.summary_us((0, 50, 99, 99.9, 100), last), expected, rtol=1e-12)


def test_the_wall_clock_watchdog_trips_on_time_when_the_ticks_fall_behind():
    """Ticks 5 ms apart (a starved loop: a fifth of the rate): a 20 ms watchdog counting ticks
    alone would wait 21 ticks (105 ms); on the wall clock it trips at the first tick past
    20 ms + two periods of wall time, and the delay and the ticks run are kept."""
    counted = segment.embedded.EmbeddedLoop(_params(1), RecordingHardware(1), watchdog_s=0.02)
    wall = segment.embedded.EmbeddedLoop(_params(1), RecordingHardware(1), watchdog_s=0.02, wall_clock=True)
    for loop in (counted, wall):
        loop.offer_setpoint(0, 10.0, 1, 0)
    t0 = time.monotonic_ns()  # just after the setpoints arrived
    trip_tick = {}
    for k in range(40):
        now = t0 + k * 5_000_000
        for name, loop in (("counted", counted), ("wall", wall)):
            _, trips = loop.tick(now)
            if trips[0]:
                trip_tick[name] = k
    assert trip_tick == {"counted": 21, "wall": 5}  # 25 ms: the first tick past 22 ms
    assert wall.safe[0] and wall.trips[0] == 1 and wall.trip_ticks.window().tolist() == [5]
    assert 25.0 <= wall.trip_delay_ns.window()[0] / 1e6 < 26.0
    assert counted.trip_delay_ns.count == 0  # kept only with the wall clock


def test_on_time_ticks_trip_the_wall_clock_watchdog_at_the_counted_tick():
    """Ticks that keep time: the count trips first, so the trip tick is the firmware's (the
    tick more than watchdog_ticks after the setpoint), with or without the wall clock."""
    ticks = {}
    for wall_clock in (False, True):
        loop = segment.embedded.EmbeddedLoop(_params(1), RecordingHardware(1), watchdog_s=0.02, wall_clock=wall_clock)
        loop.offer_setpoint(0, 10.0, 1, 0)
        t0 = time.monotonic_ns()
        for k in range(40):
            # each tick up to 0.9 of a period late, as a loaded VM's are
            _, trips = loop.tick(t0 + k * 1_000_000 + (900_000 if k % 2 else 0))
            if trips[0]:
                ticks[wall_clock] = k
    assert ticks == {False: 21, True: 21}


def _mit_loop_step(params, state, tick, reference, x, safe, k):
    """The node's tick before the law family (eq. 4-5 and 9-10 alone), from segment's MIT laws."""
    dt = params.dt_s
    reference = np.where(safe, np.float32(0.0), reference).astype(np.float32)
    if k > 0:
        state.xm_history[tick % (k + 1)] = state.x_m
        u_c = segment.inverse_dynamics_uc(params.model, reference, state.x_m, state.v_m,
                                          state.xm_history[(tick + 1) % (k + 1)], np.float32(k) * dt)
    else:
        u_c = segment.saturate_uc(reference, params.model.uc_limit)
    theta = np.where(safe, state.theta, segment.mit_rule_update(state.theta, x, state.x_m, params.gamma, dt,
                                                                params.theta_min, params.theta_max))
    duty = np.where(safe, params.duty_center, segment.mrac_duty(u_c, theta, params.duty_center, params.duty_min,
                                                                params.duty_max))
    model = segment.reference_model_step(params.model, segment.ReferenceModelState(state.x_m, state.v_m), u_c,
                                         np.float32(tick) * dt, dt)
    sample = np.stack([state.x_m, state.v_m, theta, u_c, duty]).astype(np.float32)
    return sample, state._replace(x_m=model.x_m.astype(np.float32), v_m=model.v_m.astype(np.float32),
                                  theta=theta.astype(np.float32))


@pytest.mark.parametrize("mode", ["u_c", "x_d"])
def test_zero_extra_gains_are_the_paper_mit_loop_bit_for_bit(mode):
    """The law family with every extra gain 0 (``law="mit"``) computes today's MIT-rule tick to the
    bit: theta, duty, u_c and the model, NaN readings and safe segments included."""
    n, ticks = 6, 2000
    params = _params(n)
    np_params = jax.tree.map(lambda a: np.array(np.broadcast_to(np.asarray(a, np.float32), (n,))), params)
    assert all(float(np.max(g)) == 0.0 for g in np_params.gains[:5])  # the default law is "mit"
    k = segment.HORIZON_TICKS_PAPER if mode == "x_d" else 0
    rng = np.random.default_rng(4)
    reference = (rng.normal(0, 15, (ticks, n)) if mode == "u_c" else rng.normal(0, 0.3, (ticks, n))).astype(np.float32)
    measured = rng.normal(0, 0.2, (ticks, n)).astype(np.float32)
    measured[300:304, 1], measured[900, 4] = np.nan, np.inf
    safe_ticks = rng.random((ticks, n)) < 0.05
    family, mit = loop_state(np_params.theta_init, k), loop_state(np_params.theta_init, k)
    for tick in range(ticks):
        a, family = loop_step(np_params, family, tick, reference[tick], measured[tick], safe_ticks[tick], k)
        b, mit = _mit_loop_step(np_params, mit, tick, reference[tick], measured[tick], safe_ticks[tick], k)
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), tick
    assert np.ptp(family.theta) > 0.0 and np.array_equal(family.adaptive.theta_neg, family.theta)


@pytest.mark.parametrize("law", segment.LAWS)
def test_the_loop_runs_each_law_as_the_jax_adaptive_controller(law):
    """One source of the law family: the loop's NumPy tick and ``segment.adaptive_mrac`` (JAX)
    agree tick for tick for every law, with the second channel u_ff and NaN readings."""
    n, ticks = 3, 600
    params = segment.controller_params(gamma_paper=0.02, bm=100.0, law=law, theta_init=np.array([0.8, 1.0, 1.2]))
    controller = segment.adaptive_mrac()
    rng = np.random.default_rng(5)
    reference = rng.normal(0, 10, (ticks, n)).astype(np.float32)
    feedforward = rng.normal(0, 2, (ticks, n)).astype(np.float32)
    measured = (0.2 * np.sin(np.arange(ticks) / 40.0)[:, None] + rng.normal(0, 0.005, (ticks, n))).astype(np.float32)
    measured[100:103, 2] = np.nan
    np_params = jax.tree.map(lambda a: np.array(np.broadcast_to(np.asarray(a, np.float32), (n,))), params)
    state = loop_state(np_params.theta_init, 0)
    jax_state = controller.init(np_params)
    step = jax.jit(controller.step)
    safe = np.zeros(n, bool)
    for tick in range(ticks):
        sample, state = loop_step(np_params, state, tick, reference[tick], measured[tick], safe, 0,
                                  feedforward=feedforward[tick])
        out, jax_state = step(np_params, jax_state, segment.SegmentObs(reference[tick], measured[tick], feedforward[tick]))
        np.testing.assert_allclose(sample[2], out.theta, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sample[4], out.duty, rtol=1e-5, atol=1e-4)
    for name in ("theta_neg", "theta_bias", "x_rate"):
        np.testing.assert_allclose(getattr(state.adaptive, name), getattr(jax_state.adaptive, name), rtol=1e-4,
                                   atol=1e-5, err_msg=name)


def test_the_second_channel_applies_with_its_setpoint_at_the_tick_boundary():
    hw = RecordingHardware(2)
    params = segment.controller_params(gamma_paper=0.0, bm=100.0)
    loop = segment.embedded.EmbeddedLoop(params, hw)
    loop.offer_setpoint(0, 5.0, 1, 0, feedforward=9.0)
    loop.offer_setpoint(0, 7.0, 2, 0, feedforward=-2.0)  # newest wins, value and u_ff together
    loop.offer_setpoint(1, 5.0, 1, 0)  # an existing caller: no u_ff
    sample, _ = loop.tick(0)
    assert sample[5].tolist() == [7.0 + 50.0 - 2.0, 55.0] and loop.feedforward.tolist() == [-2.0, 0.0]
    sample, _ = loop.tick(0)  # u_ff stays until the next setpoint
    assert sample[5, 0] == 55.0
