"""The adaptive law family deployed: the firmware's C core and the Python node's loop run every law alike.

For each law of :data:`segment.LAWS` (its :func:`segment.law_gains` defaults), with and without the
coordinator's second channel u_ff, 30 s of a simulated plant's readings (failed reads and a setpoint
gap included) go through :class:`segment.embedded.EmbeddedLoop` and the C core (host build): duty,
theta, theta_neg and theta0 agree bit for bit at every tick. Then the gain rules (each error names
its gain), NaN readings and the rate filter's constant. Zero extra gains giving the paper's MIT loop
bit for bit: tests/test_embedded.py; the ARM build of one law: tests/test_firmware_arm.py.
"""

import ctypes
import re

import jax
import numpy as np
import pytest

import segment
import segment.embedded
import sims
from segment.firmware import ERRORS, FirmwareController, ctrl_library, error_text, seg_params
from tests.test_firmware_ctrl import (
    DECOY_EVERY,
    DURATION_S,
    GAP,
    INF_TICKS,
    NAN_TICKS,
    SETPOINT_EVERY,
    STEP_LEVELS_DEG,
    ReplayHardware,
    row,
    with_faults,
)

FEEDFORWARD_DUTY = 4.0  # amplitude of the u_ff channel [duty units], a 0.7 Hz sine
#: (law, u_ff on): every law alone, then every law with the second channel.
LAW_CASES = [(law, ff) for ff in (False, True) for law in segment.LAWS]


def law_params(laws, overrides=None, **common):
    """Batched ControllerParams, one segment per law with that law's default gains (the
    ``lyapunov`` law's own gamma, the paper's 0.02 for the others), ``overrides[law]`` replacing some."""
    rows = []
    for law in laws:
        gamma = {} if "gamma" in segment.law_gains(law) else {"gamma_paper": 0.02}
        gains = (overrides or {}).get(law, {})
        rows.append(segment.controller_params(law=law, hold_s=0.05, **gamma, **gains, **common))
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(a) for a in leaves]), *rows)


def offers_at(ticks):
    return [k for k in range(0, ticks, SETPOINT_EVERY) if not GAP[0] <= k < GAP[1]]


def replay_laws(params, x, reference, feedforward, mode):
    """EmbeddedLoop and one FirmwareController per segment on the same readings, setpoints and u_ff
    (a decoy first every DECOY_EVERY ticks, newest wins). Returns ``(python, firmware)`` dicts:
    ``rows`` (T, 6, n) of SAMPLE_FIELDS, ``theta_neg``, ``theta_bias`` and ``safe`` (T, n)."""
    n, ticks = x.shape
    offer_at = offers_at(ticks)
    loop = segment.embedded.EmbeddedLoop(params, ReplayHardware(x), mode=mode)
    py = dict(rows=np.zeros((ticks, 6, n), np.float32), theta_neg=np.zeros((ticks, n), np.float32),
              theta_bias=np.zeros((ticks, n), np.float32), safe=np.zeros((ticks, n), bool))
    offer_set = set(offer_at)
    for k in range(ticks):
        if k in offer_set:
            for i in range(n):
                if k % DECOY_EVERY == 0:
                    loop.offer_setpoint(i, reference[i, k] + 5.0, 2 * k, 0, feedforward=feedforward[i, k] + 1.0)
                loop.offer_setpoint(i, reference[i, k], 2 * k + 1, 0, feedforward=feedforward[i, k])
        py["rows"][k], _ = loop.tick(0)
        py["theta_neg"][k], py["theta_bias"][k] = loop.state.adaptive.theta_neg, loop.state.adaptive.theta_bias
        py["safe"][k] = loop.safe
    fw = {key: np.zeros_like(value) for key, value in py.items()}
    for i in range(n):
        ctrl = FirmwareController(row(params, i), mode=mode)
        state = ctrl.state
        xi, ri, fi = x[i].tolist(), reference[i].tolist(), feedforward[i].tolist()
        out, neg, bias = [], [], []
        for k in range(ticks):
            if k in offer_set:
                if k % DECOY_EVERY == 0:
                    ctrl.offer_setpoint(ri[k] + 5.0, 2 * k, feedforward=fi[k] + 1.0)
                ctrl.offer_setpoint(ri[k], 2 * k + 1, feedforward=fi[k])
            out.append(ctrl.update(xi[k]))
            neg.append(state.theta_neg)
            bias.append(state.theta_bias)
        fw["rows"][:, :, i] = np.array([s[:6] for s in out], np.float32)
        fw["theta_neg"][:, i], fw["theta_bias"][:, i] = neg, bias
        fw["safe"][:, i] = [s.safe for s in out]
    return py, fw


def assert_bit_identical(py, fw):
    for key in ("rows", "theta_neg", "theta_bias"):
        same = py[key].view(np.uint32) == fw[key].view(np.uint32)
        assert same.all(), (key, np.argwhere(~same)[:5].tolist())
    np.testing.assert_array_equal(py["safe"], fw["safe"])


@pytest.fixture(scope="module")
def sine_laws():
    laws = [law for law, _ in LAW_CASES]
    n = len(LAW_CASES)
    params = law_params(laws, bm=80.0)
    names = [("1", "2", "3")[i % 3] for i in range(n)]
    freqs = np.array([(0.5, 2.0)[i % 2] for i in range(n)])
    trace = sims.rollout(segment.adaptive_mrac(), params, sims.named_actuators(names), sims.sine(np.full(n, 20.0), freqs),
                         DURATION_S, full_rate=True)
    x, reference = with_faults(trace.x), np.asarray(trace.reference, np.float32)
    t = np.arange(x.shape[1]) * 0.001
    on = np.array([ff for _, ff in LAW_CASES], np.float32)[:, None]
    feedforward = (on * FEEDFORWARD_DUTY * np.sin(2 * np.pi * 0.7 * t)[None]).astype(np.float32)
    py, fw = replay_laws(params, x, reference, feedforward, "u_c")
    return dict(params=params, x=x, py=py, fw=fw)


@pytest.mark.slow
def test_every_law_with_and_without_u_ff_runs_bit_for_bit_alike_in_the_firmware_and_the_node(sine_laws):
    py, fw = sine_laws["py"], sine_laws["fw"]
    assert_bit_identical(py, fw)
    gains = sine_laws["params"].gains
    theta, duty = fw["rows"][:, 3], fw["rows"][:, 5]
    biased = gains.gamma_bias > 0
    assert np.all(np.abs(fw["theta_bias"][:, biased]).max(axis=0) > 0.05)  # the bias adapts where it is on
    assert np.all(fw["theta_bias"][:, ~biased] == 0.0)
    assert np.all(np.abs(fw["theta_bias"]) <= gains.bias_limit)
    split = gains.split == 1.0
    assert np.all(np.abs(fw["theta_neg"] - theta)[:, split].max(axis=0) > 1e-3)  # two gains where split
    assert np.all(fw["theta_neg"][:, ~split] == theta[:, ~split])  # one gain elsewhere
    assert np.all(np.ptp(theta, axis=0) > 0.01)  # every law adapts (the Lyapunov law with gamma = 0)
    half = len(segment.LAWS)
    assert np.all(np.abs(duty[:, half:] - duty[:, :half]).max(axis=0) > 1.0)  # u_ff moves the duty
    assert np.all((duty >= 20.0) & (duty <= 80.0))
    # the gap: every gain frozen while safe, the valves at 50 %
    safe = fw["safe"][:, 0]
    trip = int(np.argmax(safe[GAP[0] - SETPOINT_EVERY:])) + GAP[0] - SETPOINT_EVERY
    assert np.all(fw["safe"][trip:GAP[1]]) and np.all(duty[trip:GAP[1]] == 50.0)
    for key in ("theta_neg", "theta_bias"):
        assert np.all(fw[key][trip:GAP[1]] == fw[key][trip - 1])
    assert np.all(theta[trip:GAP[1]] == theta[trip - 1])


@pytest.mark.slow
def test_nan_readings_leave_the_gains_unchanged_but_for_the_leakage(sine_laws):
    fw, params = sine_laws["fw"], sine_laws["params"]
    theta = fw["rows"][:, 3]
    sigma, dt, theta_init = params.gains.sigma, params.dt_s, params.theta_init
    for k in (*NAN_TICKS, *INF_TICKS):
        for key, before, after in (("theta", theta[k - 1], theta[k]), ("theta_neg", fw["theta_neg"][k - 1],
                                                                         fw["theta_neg"][k])):
            # no increment: theta(n) = clip(theta(n-1) - sigma (theta(n-1) - theta_init) dt), in float32
            expected = np.clip(before - sigma * (before - theta_init) * dt, params.theta_min, params.theta_max)
            np.testing.assert_array_equal(after, expected.astype(np.float32), err_msg=f"{key} at tick {k}")
            np.testing.assert_array_equal(after[sigma == 0.0], before[sigma == 0.0])
        bias, limit = fw["theta_bias"][k - 1], params.gains.bias_limit
        np.testing.assert_array_equal(fw["theta_bias"][k], np.clip(bias - sigma * bias * dt, -limit, limit))
        assert np.all(np.isfinite(fw["rows"][k]))


@pytest.mark.slow
def test_x_d_mode_runs_the_law_family_bit_for_bit_alike():
    """Inverse dynamics + the law family on the segment (the node's x_d mode), the step experiment;
    gains off the defaults, none a power of two (where a product's association would not show)."""
    laws = ("combined", "lyapunov", "mit-bias")
    overrides = {"combined": dict(normalization=3.0, sigma=0.3, gamma_bias=70.0), "lyapunov": dict(gamma_lyapunov=0.3)}
    params = law_params(laws, overrides, bm=segment.BM_STEP_PAPER, theta_min=0.5, theta_max=2.0)
    n = len(laws)
    levels = segment.deg_to_rad(np.repeat(np.array(STEP_LEVELS_DEG)[:, None], n, axis=1))
    trace = sims.rollout(segment.inverse_dynamics_mrac(segment.HORIZON_TICKS_PAPER), params,
                         sims.named_actuators(["1", "2", "3"]), sims.steps(np.arange(len(STEP_LEVELS_DEG)) * 3.0, levels),
                         DURATION_S, full_rate=True)
    x, reference = with_faults(trace.x), np.asarray(trace.reference, np.float32)
    feedforward = np.full_like(x, 2.0)
    py, fw = replay_laws(params, x, reference, feedforward, "x_d")
    assert_bit_identical(py, fw)
    assert np.abs(fw["theta_bias"][:, [0, 2]]).max() > 0.05 and np.ptp(fw["rows"][:, 3], axis=0).min() > 0.01


GAINS_BAD = [(name, value) for name in segment.AdaptiveGains._fields for value in (-1.0, float("nan"), float("inf"))]
GAINS_BAD += [("split", 0.5), ("split", 2.0)]


@pytest.mark.parametrize("name,value", GAINS_BAD, ids=[f"{n}={v}" for n, v in GAINS_BAD])
def test_a_bad_gain_is_refused_by_name_in_the_firmware_and_in_python(name, value):
    lib = ctrl_library()
    bad = seg_params(segment.controller_params(gamma_paper=0.02), 0, 100)
    setattr(bad, name, value)
    code = lib.seg_params_check(ctypes.byref(bad))
    assert code == ERRORS[name.upper()], (name, value, code)
    assert name in error_text(code)
    ctrl = FirmwareController(segment.controller_params(gamma_paper=0.02))
    before = bytes(ctrl.state)
    assert lib.seg_set_params(ctypes.byref(ctrl.state), ctypes.byref(bad)) == code and bytes(ctrl.state) == before
    with pytest.raises(segment.ParameterError, match=name):
        segment.controller_params(**{name: value})


def test_every_law_default_passes_the_firmware_check_and_round_trips_the_binding():
    lib = ctrl_library()
    for law in segment.LAWS:
        params = segment.controller_params(law=law)
        p = seg_params(params, 0, 100)
        assert lib.seg_params_check(ctypes.byref(p)) == 0, law
        wanted = {g: float(v) for g, v in params.gains._asdict().items()}
        assert {g: getattr(p, g) for g in segment.AdaptiveGains._fields} == wanted


def test_the_rate_filter_constant_is_the_python_one():
    text = (segment.firmware.FIRMWARE_DIR / "seg_ctrl.h").read_text()
    (value,) = re.findall(r"#define SEG_ERROR_RATE_FILTER_S ([0-9.eE+-]+)f\b", text)
    assert np.float32(value) == np.float32(segment.ERROR_RATE_FILTER_S)
    # and the firmware filters with it: one tick of a ramp from rest, x_rate = c_f (x / dt), c_f = dt / (tau + dt)
    ctrl = FirmwareController(segment.controller_params(gamma_paper=0.02))
    ctrl.offer_setpoint(0.0, 1)
    ctrl.update(0.01)
    dt = np.float32(0.001)
    c_f = dt / (np.float32(segment.ERROR_RATE_FILTER_S) + dt)
    assert ctrl.adaptive.x_rate == np.float32(c_f * ((np.float32(0.01) - np.float32(0.0)) / dt))
    assert ctrl.adaptive.x_prev == np.float32(0.01)


def test_a_non_finite_u_ff_is_ignored_and_u_ff_acts_only_while_driven():
    ctrl = FirmwareController(segment.controller_params(gamma_paper=0.0, law="mit-bias", gamma_bias=0.0))
    ctrl.offer_setpoint(10.0, 1, feedforward=3.0)
    assert ctrl.update(0.0).duty == 63.0
    for bad in (float("nan"), float("inf")):
        ctrl.offer_setpoint(5.0, 2, feedforward=bad)  # refused whole: the value does not apply either
    s = ctrl.update(0.0)
    assert not s.applied and s.duty == 63.0
    for _ in range(101):
        s = ctrl.update(0.0)
    assert s.safe and s.duty == 50.0  # safe: duty_center, u_ff does not act
    ctrl.offer_setpoint(-10.0, 3, feedforward=-3.0)
    assert ctrl.update(0.0).duty == 37.0
