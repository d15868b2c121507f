"""The firmware's C99 loop core (segment/firmware/seg_ctrl.c) is the Python node's loop.

Simulated experiments (the paper's sine and step settings) give full-rate measured angles; those
are replayed through :class:`segment.embedded.EmbeddedLoop` and the C core alike, tick by tick, with faults
and a setpoint gap injected; then NaN readings, the watchdog, config writes, parameter checks and the
tick counter's wrap. Its build rules and a sanitized run: tests/test_firmware_build.py.
"""

import ctypes
import doctest

import jax
import numpy as np
import pytest

import segment
import segment.embedded
import sims
from segment.firmware import _ctrl as fc  # its C structures and error table, beyond the face

DURATION_S = 30.0
SETPOINT_EVERY = 10  # ticks: the coordinator's 100 Hz
HOLD_TICKS = 50  # hold_s = 0.05 s at 1 kHz
NAN_TICKS = (5000, 5001, 5002)
INF_TICKS = (7000, 7001)  # +inf, -inf
GAP = (15000, 15300)  # no setpoints: the watchdog trips and the loop resumes
DECOY_EVERY = 1000  # ticks where a second setpoint arrives before the boundary (newest wins)
# Tolerance of float32 arithmetic; the host build in fact agrees bit for bit.
RTOL, ATOL = 1e-5, 1e-6

# u_c mode: the paper's sine experiment grid (b_m = 80, 20 duty-unit sine), then three cases
# that make the guards act: u_c and duty saturation with theta_max = 1.2, duty saturation, and
# theta driven down onto theta_min = 0.9 (a model slower than the plant).
#: (actuator, freq_hz, gamma_paper, amplitude, bm, theta_min, theta_max)
SINE_CASES = [(a, f, g, 20.0, 80.0, 0.0, 10.0) for a in ("1", "2", "3") for f in (0.5, 2.0) for g in (0.02, 0.005)]
SINE_CASES += [("1", 0.5, 0.02, 40.0, 80.0, 0.0, 1.2), ("3", 2.0, 0.02, 40.0, 80.0, 0.0, 10.0),
               ("2", 0.5, 0.02, 20.0, 40.0, 0.9, 10.0)]
THETA_MAX_CASE, THETA_MIN_CASE = len(SINE_CASES) - 3, len(SINE_CASES) - 1
# x_d mode: the step experiment (b_m = 100, gamma_paper 0.02, inverse dynamics + MRAC, k = 10),
# steps of +/-10..30 deg every 3 s; the last case with theta bounds 0.5..1.2 that it reaches.
STEP_LEVELS_DEG = (10.0, -20.0, 30.0, -10.0, 20.0, -30.0, 15.0, -25.0, 25.0, -15.0)
#: (actuator, theta_min, theta_max)
STEP_CASES = [("1", 0.0, 10.0), ("2", 0.0, 10.0), ("3", 0.0, 10.0), ("3", 0.5, 1.2)]


class ReplayHardware:
    """An adapter whose sensor returns recorded angles ``(n, T)``, tick by tick."""

    def __init__(self, x):
        self.x = x
        self.n_segments = x.shape[0]

    def read_sensor(self, tick):
        return self.x[:, tick]

    def write_duty(self, tick, duty):
        pass

    def safe_state(self):
        pass

    def close(self):
        pass


def row(params, i):
    """Segment ``i``'s scalar settings from batched ControllerParams."""
    return jax.tree.map(lambda a: np.asarray(a)[i] if np.ndim(a) else np.asarray(a), params)


def replay(params, x, reference, mode):
    """Feed the same angles and setpoints to EmbeddedLoop and to one FirmwareController per segment.

    Returns ``(python, firmware)``, each a dict: ``rows`` (T, 6, n) of SAMPLE_FIELDS, ``tripped``
    and ``safe`` (T, n), ``trips`` (n,).
    """
    n, ticks = x.shape
    offers = [k for k in range(0, ticks, SETPOINT_EVERY) if not GAP[0] <= k < GAP[1]]
    loop = segment.embedded.EmbeddedLoop(params, ReplayHardware(x), mode=mode)
    py = dict(rows=np.zeros((ticks, 6, n), np.float32), tripped=np.zeros((ticks, n), bool),
              safe=np.zeros((ticks, n), bool))
    offer_at = set(offers)
    for k in range(ticks):
        if k in offer_at:
            for i in range(n):
                if k % DECOY_EVERY == 0:
                    loop.offer_setpoint(i, reference[i, k] + 5.0, 2 * k, 0)
                loop.offer_setpoint(i, reference[i, k], 2 * k + 1, 0)
        py["rows"][k], py["tripped"][k] = loop.tick(0)
        py["safe"][k] = loop.safe
    py["trips"] = loop.trips.copy()
    fw = dict(rows=np.zeros_like(py["rows"]), tripped=np.zeros_like(py["tripped"]), safe=np.zeros_like(py["safe"]),
              trips=np.zeros(n, np.int64))
    for i in range(n):
        ctrl = fc.FirmwareController(row(params, i), mode=mode)
        xi, ri = x[i].tolist(), reference[i].tolist()
        out = []
        for k in range(ticks):
            if k in offer_at:
                if k % DECOY_EVERY == 0:
                    ctrl.offer_setpoint(ri[k] + 5.0, 2 * k)
                ctrl.offer_setpoint(ri[k], 2 * k + 1)
            out.append(ctrl.update(xi[k]))
        fw["rows"][:, :, i] = np.array([s[:6] for s in out], np.float32)
        fw["tripped"][:, i] = [s.tripped for s in out]
        fw["safe"][:, i] = [s.safe for s in out]
        fw["trips"][i] = ctrl.trips
    return py, fw


def with_faults(x):
    """The recorded angles (float32) with failed reads: NaN, +inf, -inf."""
    x = np.array(x, np.float32)
    x[:, list(NAN_TICKS)] = np.nan
    x[:, INF_TICKS[0]] = np.inf
    x[:, INF_TICKS[1]] = -np.inf
    return x


@pytest.fixture(scope="module")
def sine_run():
    names, freqs, gammas, amps, bms, tmins, tmaxs = map(list, zip(*SINE_CASES))
    params = segment.controller_params(gamma_paper=np.array(gammas), bm=np.array(bms), theta_min=np.array(tmins),
                                       theta_max=np.array(tmaxs), hold_s=0.05)
    trace = sims.rollout(segment.mrac(), params, sims.named_actuators(names), sims.sine(np.array(amps), np.array(freqs)),
                         DURATION_S, full_rate=True)
    x, reference = with_faults(trace.x), np.asarray(trace.reference, np.float32)
    py, fw = replay(params, x, reference, "u_c")
    return dict(params=params, x=x, py=py, fw=fw)


@pytest.fixture(scope="module")
def step_run():
    names, tmins, tmaxs = map(list, zip(*STEP_CASES))
    n = len(names)
    params = segment.controller_params(gamma_paper=0.02, bm=segment.BM_STEP_PAPER, theta_min=np.array(tmins),
                                       theta_max=np.array(tmaxs), hold_s=0.05)
    times = np.arange(len(STEP_LEVELS_DEG)) * 3.0
    levels = segment.deg_to_rad(np.repeat(np.array(STEP_LEVELS_DEG)[:, None], n, axis=1))
    trace = sims.rollout(segment.inverse_dynamics_mrac(segment.HORIZON_TICKS_PAPER), params, sims.named_actuators(names),
                         sims.steps(times, levels), DURATION_S, full_rate=True)
    x, reference = with_faults(trace.x), np.asarray(trace.reference, np.float32)
    py, fw = replay(params, x, reference, "x_d")
    return dict(params=params, x=x, py=py, fw=fw)


def max_abs_differences(run):
    """Per SAMPLE_FIELDS column, the largest |firmware - python| over all ticks and segments."""
    return dict(zip(segment.embedded.SAMPLE_FIELDS, np.abs(run["fw"]["rows"] - run["py"]["rows"]).max(axis=(0, 2)).tolist()))


def assert_parity(run):
    py, fw = run["py"], run["fw"]
    assert np.all(np.isfinite(fw["rows"]))
    for j, field in enumerate(segment.embedded.SAMPLE_FIELDS):
        np.testing.assert_allclose(fw["rows"][:, j], py["rows"][:, j], rtol=RTOL, atol=ATOL, err_msg=field)
    np.testing.assert_array_equal(fw["tripped"], py["tripped"])
    np.testing.assert_array_equal(fw["safe"], py["safe"])
    np.testing.assert_array_equal(fw["trips"], py["trips"])


def assert_common_events(run):
    """What both experiments must exercise: the start hold, the setpoint gap, the failed reads."""
    rows = run["fw"]["rows"]
    x_m, theta, u_c, duty = rows[:, 1], rows[:, 3], rows[:, 4], rows[:, 5]
    # start hold: x_m(n) = 0 for n <= 50 although u_c drives the model, then it moves
    assert np.all(x_m[: HOLD_TICKS + 1] == 0.0) and np.all(np.any(u_c[:HOLD_TICKS] != 0.0, axis=0))
    assert np.all(x_m[HOLD_TICKS + 1] != 0.0)
    # the gap: one trip per segment, the first tick more than 100 ticks after the last applied setpoint
    last = GAP[0] - SETPOINT_EVERY
    trip_tick = last + 101
    assert np.all(run["fw"]["trips"] == 1)
    assert np.all(run["fw"]["tripped"][trip_tick]) and run["fw"]["tripped"].sum() == rows.shape[2]
    assert np.all(run["fw"]["safe"][trip_tick:GAP[1]]) and not np.any(run["fw"]["safe"][GAP[1]:])
    assert np.all(duty[trip_tick:GAP[1]] == 50.0) and np.all(theta[trip_tick:GAP[1]] == theta[trip_tick - 1])
    # failed reads: theta kept, the last good reading reported
    for k in (*NAN_TICKS, *INF_TICKS):
        np.testing.assert_array_equal(theta[k], theta[k - 1])
        np.testing.assert_array_equal(rows[k, 0], run["x"][:, NAN_TICKS[0] - 1 if k in NAN_TICKS else INF_TICKS[0] - 1])
    # saturations
    assert np.any(np.abs(u_c) == 30.0) and np.all(np.abs(u_c) <= 30.0)
    assert np.any(duty == 80.0) and np.any(duty == 20.0) and np.all((duty >= 20.0) & (duty <= 80.0))


@pytest.mark.slow
def test_sine_experiment_replay_matches_the_python_loop_tick_by_tick(sine_run):
    assert_parity(sine_run)
    assert_common_events(sine_run)
    theta = sine_run["fw"]["rows"][:, 3]
    assert theta[:, THETA_MAX_CASE].max() == np.float32(1.2)  # the upper guard holds theta
    assert theta[:, THETA_MIN_CASE].min() == np.float32(0.9)  # theta driven down onto theta_min > 0
    assert np.ptp(theta[:, :12], axis=0).min() > 0.01  # the paper's grid really adapts


@pytest.mark.slow
def test_step_experiment_replay_matches_the_python_loop_tick_by_tick(step_run):
    assert_parity(step_run)
    assert_common_events(step_run)
    theta = step_run["fw"]["rows"][:, 3, -1]
    assert theta.max() == np.float32(1.2) and theta.min() == np.float32(0.5)  # both guards act in x_d mode


def _drive(mode, x, offers, config=None):
    """EmbeddedLoop (1 segment) and FirmwareController side by side; ``offers`` {tick: value},
    ``config`` {tick: (params, watchdog_s)} written before that tick. Returns rows and flags."""
    params = segment.controller_params(gamma_paper=0.02, bm=100.0, theta_min=0.5, theta_max=2.0)
    loop = segment.embedded.EmbeddedLoop(params, ReplayHardware(np.asarray(x, np.float32)[None]), mode=mode, watchdog_s=0.05)
    ctrl = fc.FirmwareController(params, mode=mode, watchdog_s=0.05)
    py, fw, py_flags, fw_flags = [], [], [], []
    for k in range(len(x)):
        if config and k in config:
            new, watchdog_s = config[k]
            loop.set_params(new)
            loop.set_watchdog(watchdog_s)
            ctrl.set_params(new, watchdog_s)
        if k in offers:
            loop.offer_setpoint(0, offers[k], k, 0)
            ctrl.offer_setpoint(offers[k], k)
        sample, trips = loop.tick(0)
        py.append(sample[:, 0])
        py_flags.append((bool(loop.safe[0]), bool(trips[0])))
        s = ctrl.update(float(x[k]))
        fw.append(s[:6])
        fw_flags.append((s.safe, s.tripped))
    return np.array(py), np.array(fw, np.float32), py_flags, fw_flags, loop, ctrl


@pytest.mark.parametrize("mode", ["u_c", "x_d"])
def test_watchdog_trip_resume_and_config_writes_equal_the_python_loop(mode):
    rng = np.random.default_rng(1)
    ticks = 1100
    x = rng.normal(0.0, 0.2, ticks)
    scale = 20.0 if mode == "u_c" else 0.4
    # waiting for 40 ticks, driven, a 200-tick gap, driven, a config write (watchdog 20 ms), a 100-tick gap
    sent = [k for k in range(40, ticks, 10) if not (300 <= k < 500 or 800 <= k < 900)]
    offers = {k: float(np.float32(scale * np.sin(k / 50.0))) for k in sent}
    new = segment.controller_params(gamma_paper=0.005, bm=80.0, theta_min=0.5, theta_max=2.0, duty_min=25.0)
    py, fw, py_flags, fw_flags, loop, ctrl = _drive(mode, x, offers, config={600: (new, 0.02)})
    np.testing.assert_allclose(fw, py, rtol=RTOL, atol=ATOL)
    assert fw_flags == py_flags
    assert ctrl.trips == loop.trips[0] == 2
    tripped = [k for k, (_, t) in enumerate(fw_flags) if t]
    assert tripped == [290 + 51, 790 + 21]  # W = 50 ticks, then 20 after the config write
    assert all(fw_flags[k][0] for k in range(40))  # waiting: safe, duty 50 %
    assert np.all(fw[:40, 5] == 50.0) and not fw_flags[40][0]
    assert np.all(fw[341:500, 3] == fw[340, 3])  # theta frozen while safe, and the write kept it:
    assert fw[600, 3] != new.theta_init and np.all(fw[600:, 5] >= 25.0)


def test_failed_reads_keep_theta_report_the_last_good_angle_and_match_the_python_loop():
    rng = np.random.default_rng(2)
    x = rng.normal(0.0, 0.3, 300)
    bad = {100: np.nan, 101: np.inf, 102: -np.inf, 103: np.nan, 200: np.nan}
    for k, v in bad.items():
        x[k] = v
    offers = {k: 15.0 for k in range(0, 300, 10)}
    py, fw, py_flags, fw_flags, _, ctrl = _drive("u_c", x, offers)
    np.testing.assert_allclose(fw, py, rtol=RTOL, atol=ATOL)
    assert np.all(np.isfinite(fw))
    for k in bad:
        assert fw[k, 3] == fw[k - 1, 3]  # theta unchanged
        assert fw[k, 0] == np.float32(x[99 if k < 200 else 199])  # the last good reading
        assert fw[k, 5] == np.clip(15.0 * fw[k, 3] + 50.0, 20.0, 80.0)  # duty from u_c theta, eq. (4)
    # a non-finite setpoint is ignored; the pending one stays
    lib, ref = fc.library(), ctypes.byref(ctrl.state)
    assert lib.seg_offer_setpoint(ref, 3.0, 1.5, 7) == 0
    assert lib.seg_offer_setpoint(ref, float("nan"), 0.0, 8) == fc.ERRORS["NOT_FINITE"]
    assert lib.seg_offer_setpoint(ref, float("inf"), 0.0, 9) == fc.ERRORS["NOT_FINITE"]
    for feedforward in (float("nan"), float("inf"), float("-inf")):  # the second channel likewise
        assert lib.seg_offer_setpoint(ref, 4.0, feedforward, 10) == fc.ERRORS["NOT_FINITE"]
    s = ctrl.update(0.0)
    assert s.applied and s.u_c == 3.0 and ctrl.state.last_seq == 7 and ctrl.state.feedforward == 1.5


def test_setpoints_apply_at_the_next_tick_boundary_newest_wins():
    ctrl = fc.FirmwareController(segment.controller_params(gamma_paper=0.02), mode="u_c")
    s = ctrl.update(0.0)
    assert s.safe and s.waiting and s.duty == 50.0 and s.tick == 0
    ctrl.offer_setpoint(5.0, 1)
    ctrl.offer_setpoint(7.0, 2)
    s = ctrl.update(0.0)
    assert s.applied and not s.safe and s.u_c == 7.0 and ctrl.state.last_seq == 2 and ctrl.state.applied == 1
    assert ctrl.state.applied_tick == 1 and not ctrl.update(0.0).applied
    ctrl.reset()
    assert ctrl.tick == 0 and ctrl.update(0.0).waiting and ctrl.theta == 1.0


@pytest.mark.parametrize("mode", ["u_c", "x_d"])
def test_the_tick_counter_wraps_without_a_glitch(mode):
    """2^32 ticks (49.7 days) later the loop runs on as before: hold, history and watchdog do not wrap."""
    params = segment.controller_params(gamma_paper=0.02, bm=100.0)
    a, b = fc.FirmwareController(params, mode=mode), fc.FirmwareController(params, mode=mode)
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.2, 600).tolist()
    value = 10.0 if mode == "u_c" else 0.3
    for k in range(200):
        if k % 10 == 0:
            a.offer_setpoint(value, k)
        a.update(x[k])
    ctypes.memmove(ctypes.addressof(b.state), ctypes.addressof(a.state), ctypes.sizeof(fc.SegCtrl))
    b.state.tick = 2**32 - 150
    for k in range(200, 600):
        if k % 10 == 0 and not 300 <= k < 450:  # a trip across the wrap
            a.offer_setpoint(-value, k)
            b.offer_setpoint(-value, k)
        sa, sb = a.update(x[k]), b.update(x[k])
        assert sa._replace(tick=0) == sb._replace(tick=0)
    assert a.trips == b.trips == 1 and b.tick == 250


def _valid():
    return fc.seg_params(segment.controller_params(gamma_paper=0.02), 10, 100)


BAD_RULES = [  # (field, value, code, the same rule in segment.controller_params, or None)
    ("a1m", float("nan"), "NOT_FINITE", dict(a1m=float("nan"))),
    ("gamma", float("inf"), "NOT_FINITE", dict(gamma_si=float("inf"))),
    ("dt_s", float("-inf"), "NOT_FINITE", dict(dt=float("-inf"))),
    ("duty_center", float("nan"), "NOT_FINITE", dict(duty_center=float("nan"))),
    ("a1m", 0.0, "A1M", dict(a1m=0.0)),
    ("a2m", -1.0, "A2M", dict(a2m=-1.0)),
    ("bm", 0.0, "BM", dict(bm=0.0)),
    ("hold_s", -0.01, "HOLD", dict(hold_s=-0.01)),
    ("uc_limit", 0.0, "UC_LIMIT", dict(uc_limit=0.0)),
    ("gamma", -1.0, "GAMMA", dict(gamma_si=-1.0)),
    ("theta_init", 11.0, "THETA_BOUNDS", dict(theta_init=11.0)),
    ("theta_min", 1.5, "THETA_BOUNDS", dict(theta_min=1.5)),
    ("theta_max", 0.5, "THETA_BOUNDS", dict(theta_max=0.5)),
    ("duty_min", -1.0, "DUTY_RANGE", dict(duty_min=-1.0)),
    ("duty_max", 101.0, "DUTY_RANGE", dict(duty_max=101.0)),
    ("duty_min", 50.0, "DUTY_ORDER", dict(duty_min=50.0)),
    ("duty_center", 80.0, "DUTY_ORDER", dict(duty_center=80.0)),
    ("dt_s", 0.0, "DT", dict(dt=0.0)),
    ("horizon_ticks", fc.MAX_HORIZON + 1, "HORIZON", None),
    ("watchdog_ticks", 0, "WATCHDOG", None),
]


@pytest.mark.parametrize("field,value,code,python", BAD_RULES, ids=[f"{r[0]}={r[1]}" for r in BAD_RULES])
def test_params_check_rejects_each_rule(field, value, code, python):
    lib = fc.library()
    good = _valid()
    assert lib.seg_params_check(ctypes.byref(good)) == 0
    bad = _valid()
    setattr(bad, field, value)
    assert lib.seg_params_check(ctypes.byref(bad)) == fc.ERRORS[code]
    assert fc.error_text(fc.ERRORS[code]) != "unknown error"
    # init and set_params refuse it and leave the controller as it was
    ctrl = fc.SegCtrl()
    assert lib.seg_init(ctypes.byref(ctrl), ctypes.byref(good)) == 0
    ctrl.theta = 1.25
    before = bytes(ctrl)
    assert lib.seg_set_params(ctypes.byref(ctrl), ctypes.byref(bad)) == fc.ERRORS[code]
    assert lib.seg_init(ctypes.byref(ctrl), ctypes.byref(bad)) == fc.ERRORS[code]
    assert bytes(ctrl) == before
    if python is not None:  # the same rule as the Python settings
        with pytest.raises(ValueError):
            segment.controller_params(**python)


def test_the_binding_refuses_bad_settings_and_a_horizon_change():
    lib = fc.library()
    assert lib.seg_params_check(None) == lib.seg_init(None, None) == fc.ERRORS["NULL"]
    params = segment.controller_params(gamma_paper=0.02)
    with pytest.raises(ValueError, match="theta bounds"):
        fc.FirmwareController(params._replace(theta_init=np.float32(20.0)))
    with pytest.raises(ValueError, match="loop mode"):
        fc.FirmwareController(params, mode="torque")
    with pytest.raises(ValueError, match="watchdog"):
        fc.FirmwareController(params, watchdog_s=0.0)
    with pytest.raises(ValueError, match="horizon"):
        fc.FirmwareController(params, mode="x_d", horizon_ticks=fc.MAX_HORIZON + 1)
    with pytest.raises(ValueError, match="scalar"):
        fc.FirmwareController(segment.controller_params(gamma_paper=[0.0, 0.02]))
    ctrl = fc.FirmwareController(params, mode="x_d")
    other = fc.seg_params(params, 5, 100)
    assert lib.seg_set_params(ctypes.byref(ctrl.state), ctypes.byref(other)) == fc.ERRORS["HORIZON_CHANGED"]
    assert ctrl.state.params.horizon_ticks == 10 and ctrl.state.params.watchdog_ticks == 100


def test_the_module_example_runs():
    result = doctest.testmod(fc, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
