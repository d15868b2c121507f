"""The closed loop in plain NumPy: the benchmark's baseline, and a parity check.

Same equations as :mod:`segment` and :mod:`sims._plant` (inverse dynamics + MRAC,
averaged PWM, dead time, asymmetry, bias, moment limit, drift, sensor noise),
vectorized over actuators with NumPy and stepped tick by tick in Python, as one
would write it without JAX. ``tests/test_rollout.py`` checks it against
:func:`sims.rollout` tick for tick.
"""

from __future__ import annotations

import numpy as np

from segment import DUTY_CENTER, DUTY_MAX, DUTY_MIN, zoh_matrices_closed_form

from ._plant import DELAY_LINE_LEN, MOMENT_KNEE

_NOISE_SCALE = np.float32(1.0 / np.sqrt(6.0 + 1.0 / 12.0))


def _hash32(x):
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ (x >> np.uint32(16))


def _popcount24(word):
    w = (word >> np.uint32(8)).astype(np.uint32)
    return np.bitwise_count(w).astype(np.float32)


def sensor_noise(seed, tick):
    """NumPy twin of :func:`sims.sensor_noise` (bit-identical words)."""
    with np.errstate(over="ignore"):
        word = _hash32(seed + np.uint32(tick) * np.uint32(0x9E3779B9))
    dither = ((word & np.uint32(0xFF)).astype(np.float32) + np.float32(0.5)) / np.float32(256.0) - np.float32(0.5)
    return (_popcount24(word) - np.float32(12.0) + dither) * _NOISE_SCALE


def knob_value(knots, knot_dt, limit, t):
    """NumPy twin of :meth:`sims.Knob.value` for a shared scalar time (``knots`` padded)."""
    count = knots.shape[0] - 3
    pos = t / knot_dt
    i = int(np.floor(pos))
    s = 1.0 if i >= count - 1 else pos - i
    i = min(max(i, 0), count - 2)
    p0, p1, p2, p3 = knots[i], knots[i + 1], knots[i + 2], knots[i + 3]
    y = 0.5 * (2 * p1 + (p2 - p0) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2 + (3 * p1 - p0 - 3 * p2 + p3) * s**3)
    return np.clip(y, -limit, limit)


def discretize(a1, a2, b, dt):
    """Per-actuator ZOH matrices with SciPy: ``phi (4, N)``, ``gam (2, N)``."""
    import scipy.linalg  # here, not at the top: its import would lengthen every command that never steps this twin

    phi = np.empty((4, a1.size))
    gam = np.empty((2, a1.size))
    for i in range(a1.size):
        m = scipy.linalg.expm(np.array([[0.0, 1.0, 0.0], [-a1[i], -a2[i], b[i]], [0.0, 0.0, 0.0]]) * dt)
        phi[:, i] = m[0, 0], m[0, 1], m[1, 0], m[1, 1]
        gam[:, i] = m[0, 2], m[1, 2]
    return phi, gam


class NumpyPlant:
    """NumPy twin of :func:`sims.plant_step` and :func:`sims.measure` for ``N`` actuators
    (averaged PWM): valve clamp, dead time, asymmetry and bias, moment limit, drift, the ZOH
    core and sensor noise. :func:`simulate` steps it, and :class:`sims.SimulatedHardware`
    runs it behind the segment node (one JAX dispatch per 1 kHz tick would cost more than
    the whole tick in NumPy)."""

    def __init__(self, plant, dt: float, noise_seeds, dtype=np.float64):
        p = {k: np.atleast_1d(np.asarray(v, dtype)) for k, v in plant._asdict().items()}
        self.p, self.dtype, self.dt = p, dtype, float(dt)
        self.seeds = np.asarray(noise_seeds, np.uint32)
        n = self.seeds.size
        # the closed-form ZOH, in float64 (as sims.discretize_on_host): no SciPy to import at
        # every segment node's start; it agrees with SciPy's expm to float64 rounding
        f64 = np.float64
        phi, gam = zoh_matrices_closed_form(p["a1"].astype(f64), p["a2"].astype(f64), p["b"].astype(f64),
                                            f64(self.dt), xp=np)
        self.phi, self.gam = np.asarray(phi, dtype), np.asarray(gam, dtype)
        self.delay = np.clip(np.round(p["delay_s"] / self.dt), 0, DELAY_LINE_LEN - 1).astype(np.int64)
        self.drift_alpha = -np.expm1(-self.dt / p["drift_tau_s"])
        self.knee = MOMENT_KNEE * p["moment_limit"]
        self.span = p["moment_limit"] - self.knee
        self.cols = np.arange(n)
        self.x = np.zeros(n, dtype)
        self.v = np.zeros(n, dtype)
        self.drift = np.ones(n, dtype)
        self.line = np.full((DELAY_LINE_LEN, n), DUTY_CENTER, dtype)

    def measure(self, tick: int, noise=None):
        """y(n) = x(n) + noise_std * noise(seed, n) [rad]; ``noise``: those words ``(N,)``
        when the caller already drew them (:func:`sensor_noise` over a block of ticks)."""
        return self.x + self.p["noise_std_rad"] * (sensor_noise(self.seeds, tick) if noise is None else noise)

    def step(self, duty, tick: int) -> None:
        """Advance one tick under ``duty`` [%] issued at ``tick``."""
        p = self.p
        self.line[tick % DELAY_LINE_LEN] = np.clip(duty, DUTY_MIN, DUTY_MAX)
        u = self.line[(tick - self.delay) % DELAY_LINE_LEN, self.cols] - DUTY_CENTER
        u = np.where(u >= 0.0, p["gain_pos"], p["gain_neg"]) * u + p["bias_duty"]
        mag = np.abs(u)
        z = np.maximum(mag - self.knee, 0.0) / self.span
        moment = np.sign(u) * np.minimum(mag, self.knee + self.span * z / (1.0 + z))
        self.drift = self.drift + (p["drift_gain"] - self.drift) * self.drift_alpha
        force = self.drift * moment
        phi, gam, x, v = self.phi, self.gam, self.x, self.v
        self.x, self.v = phi[0] * x + phi[1] * v + gam[0] * force, phi[2] * x + phi[3] * v + gam[1] * force


def simulate(ctrl, plant, knob, n_ticks: int, noise_seeds, horizon_ticks: int = 10, record_every: int = 25,
             dtype=np.float64):
    """Inverse dynamics + MRAC over ``n_ticks`` for all actuators at once.

    Args:
        ctrl, plant: :class:`segment.ControllerParams` / :class:`sims.PlantParams`
            (any array type; converted to NumPy), batch ``(N,)``.
        knob: a batched :class:`sims.Knob` (the reference x_d [rad]).
        noise_seeds: uint32 ``(N,)`` sensor-noise seeds.
        dtype: the float type of the state and parameters (NumPy's default float64,
            or float32 as JAX uses).
    Returns:
        dict of recorded ``x`` (measured), ``x_m``, ``theta``, ``duty``: ``(N, R)``.
    """
    c = {k: np.asarray(v, dtype) for k, v in ctrl._asdict().items() if k not in ("model", "gains")}
    m = {k: np.asarray(v, dtype) for k, v in ctrl.model._asdict().items()}
    knots, knot_dt, limit = np.asarray(knob.knots, dtype), float(knob.knot_dt_s), np.asarray(knob.limit, dtype)
    seeds = np.asarray(noise_seeds, np.uint32)
    n = seeds.size
    dt = float(c["dt_s"].reshape(-1)[0])
    plant_twin = NumpyPlant(plant, dt, seeds, dtype)

    x_m = np.zeros(n, dtype)
    v_m = np.zeros(n, dtype)
    theta = np.broadcast_to(c["theta_init"], (n,)).astype(dtype)
    history = np.zeros((horizon_ticks + 1, n), dtype)
    records = {k: [] for k in ("x", "x_m", "theta", "duty")}
    horizon_s = horizon_ticks * dt
    for tick in range(n_ticks):
        t = tick * dt
        x_d = knob_value(knots, knot_dt, limit, t)
        y = plant_twin.measure(tick)
        # eq. (9)-(10): inverse dynamics from x_m(n), v_m(n), x_m(n-k)
        history[tick % (horizon_ticks + 1)] = x_m
        x_past = history[(tick + 1) % (horizon_ticks + 1)]
        accel_req = (x_d - 2.0 * x_m + x_past) / horizon_s**2
        u_c = np.clip((accel_req + m["a1m"] * x_m + m["a2m"] * v_m) / m["bm"],
                      -m["uc_limit"], m["uc_limit"])
        # eq. (5), errata sign, and eq. (4)
        theta = np.clip(theta + c["gamma"] * (x_m - y) * x_m * dt, c["theta_min"], c["theta_max"])
        duty = np.clip(u_c * theta + c["duty_center"], c["duty_min"], c["duty_max"])
        if tick % record_every == 0:
            for key, val in (("x", y), ("x_m", x_m), ("theta", theta), ("duty", duty)):
                records[key].append(val.copy())
        # eq. (6)-(8): reference model, held for hold_s
        accel = np.where(t < m["hold_s"], 0.0, -m["a1m"] * x_m - m["a2m"] * v_m + m["bm"] * u_c)
        x_m, v_m = x_m + v_m * dt + 0.5 * accel * dt * dt, v_m + accel * dt
        plant_twin.step(duty, tick)
    return {k: np.stack(val, axis=1) for k, val in records.items()}
