"""Plant model of one soft pneumatic bending actuator, one tick at a time.

Signal path per tick n (all per actuator)::

    duty(n) --clamp 20..80--> dead time --> valves (60 Hz PWM, averaged or switched)
      --> chamber asymmetry + bias --> bending-moment limit --> slow gain drift
      --> x'' + a2 x' + a1 x = b m   (exact zero-order-hold discretization)
      --> sensor: y = x + noise

* Core: ``x'' + a2 x' + a1 x = b m`` with a1 stiffness [1/s^2], a2 damping [1/s],
  b [rad/(s^2 duty unit)] (errata section 1). It is discretized exactly for a
  zero-order-hold input, so the plant is the "truth" the constant-acceleration
  reference model approximates.
* Valves: duty in % becomes the shifted input ``u = duty - 50``. ``averaged`` PWM
  passes the mean; ``switched`` PWM gives the exact mean of the 60 Hz square wave
  (``+50`` while inflating, ``-50`` while deflating) over each tick, so the plant
  sees the ripple.
* Chamber asymmetry: ``u`` is scaled by ``gain_pos`` when ``u >= 0`` and by
  ``gain_neg`` otherwise; ``bias_duty`` is added (the actuator is not at rest at
  50 % duty).
* Moment limit: a soft knee, linear up to ``0.8 * moment_limit`` and saturating
  smoothly at ``moment_limit`` [duty units]. An actuator whose limit is below what a
  reference model demands cannot follow it, and theta then runs to its bound.
* Drift: the input gain relaxes from 1 toward ``drift_gain`` with time constant
  ``drift_tau_s`` (the slow creep the paper sees at constant input).
* Sensor: additive noise of standard deviation ``noise_std_rad``; see :func:`sensor_noise`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from segment import DUTY_CENTER, DUTY_MAX, DUTY_MIN, zoh_matrices, zoh_matrices_closed_form
from segment.internal import array_namespace

#: Longest dead time [ticks] (127 ms at 1 kHz); the ring holds one row more (a power of two).
MAX_DELAY_TICKS = 127
DELAY_LINE_LEN = MAX_DELAY_TICKS + 1
#: Fraction of ``moment_limit`` up to which the moment limit is exactly linear.
MOMENT_KNEE = 0.8
#: How far from the knee toward the moment limit :func:`soft_limit_inverse` goes at most (the
#: input there is 0.8 + 0.2 * 99 = 20.6 times the limit: beyond any duty's reach).
INVERSE_REACH = 0.99
#: Valve PWM modes: ``averaged`` (mean input) or ``switched`` (60 Hz ripple).
PWM_MODES = ("averaged", "switched")


class PlantParams(NamedTuple):
    """Physical parameters of one actuator (scalars; ``(N,)`` when batched).

    Attributes:
        a1: stiffness a1 [1/s^2] (:data:`segment.A1_IDENTIFIED` for the identified actuator).
        a2: damping a2 [1/s] (:data:`segment.A2_IDENTIFIED`).
        b: input gain b [rad/(s^2 duty unit)] (:data:`segment.B_IDENTIFIED`).
        delay_s: pneumatic dead time [s], rounded to whole ticks, 0 .. 127 ticks.
        gain_pos: input gain while bending positive (u >= 0) [-].
        gain_neg: input gain while bending negative [-].
        bias_duty: input offset at 50 % duty [duty units].
        moment_limit: largest effective input the chambers can produce [duty units].
        drift_gain: gain the actuator creeps toward [-] (1 = no drift).
        drift_tau_s: time constant of that creep [s].
        noise_std_rad: sensor noise standard deviation [rad].
        pwm_hz: valve PWM frequency [Hz] (60).
    """

    a1: jnp.ndarray
    a2: jnp.ndarray
    b: jnp.ndarray
    delay_s: jnp.ndarray
    gain_pos: jnp.ndarray
    gain_neg: jnp.ndarray
    bias_duty: jnp.ndarray
    moment_limit: jnp.ndarray
    drift_gain: jnp.ndarray
    drift_tau_s: jnp.ndarray
    noise_std_rad: jnp.ndarray
    pwm_hz: jnp.ndarray


class PlantModel(NamedTuple):
    """A plant discretized at tick ``dt`` (built once by :func:`discretize`).

    ``phi`` is the 2x2 state transition flattened as (xx, xv, vx, vv) and ``gam`` the
    input column (x, v) of ``[x, v](n+1) = Phi [x, v](n) + Gamma m(n)``.
    """

    params: PlantParams
    phi: jnp.ndarray  # (4,)
    gam: jnp.ndarray  # (2,)
    delay_ticks: jnp.ndarray  # int32
    drift_alpha: jnp.ndarray  # 1 - exp(-dt / drift_tau_s)
    dt_s: jnp.ndarray


class PlantState(NamedTuple):
    """Plant state: angle x [rad], rate v [rad/s], drift gain [-], the dead-time line
    and the sensor-noise seed (uint32).

    ``delay_line`` is the ring of past duty commands [%], ``(DELAY_LINE_LEN,) + batch``
    (time first). See :func:`delay`.
    """

    x: jnp.ndarray
    v: jnp.ndarray
    drift: jnp.ndarray
    delay_line: jnp.ndarray
    noise_seed: jnp.ndarray


def discretize(params: PlantParams, dt) -> PlantModel:
    """Exact ZOH discretization of the core at tick ``dt`` [s]; any batch shape.

    Phi and Gamma come from :func:`segment.zoh_matrices` (one matrix exponential,
    differentiable in a1, a2, b), component axis first: ``(4,) + batch``.
    """
    # the parameters' precision (float32 from sims.plant_params; float64 to differentiate in float64)
    dt = jnp.asarray(dt, jnp.result_type(jnp.float32, params.a1, params.a2, params.b))
    phi, gam = zoh_matrices(params.a1, params.a2, params.b, dt)
    delay_ticks = jnp.clip(jnp.round(params.delay_s / dt), 0, MAX_DELAY_TICKS).astype(jnp.int32)
    drift_alpha = -jnp.expm1(-dt / params.drift_tau_s)
    return PlantModel(params, phi, gam, delay_ticks, drift_alpha, dt)


def discretize_on_host(params: PlantParams, dt) -> PlantModel:
    """:func:`discretize` of concrete parameters, computed with NumPy: nothing to compile.

    The rollouts discretize their plants once per run. Under JAX the matrix exponential
    compiled in about 0.6 s for every population size and controller (52 compiles, 42 s of
    CPU in the test suite). Here Phi and Gamma come from the closed form
    (:func:`segment.zoh_matrices_closed_form`) in float64, rounded once to float32: within
    float32's half unit of SciPy's float64 ``expm``, where the float32 exponential of
    :func:`discretize` is off by up to 2.4e-4 relative in Gamma_x (about ``b dt^2 / 2``)
    and 7.7e-5 in Phi_xv (``tests/test_sims.py``). The dead time and drift as in
    :func:`discretize`. Not differentiable: differentiate through :func:`discretize`.
    """
    f32 = np.float32
    a1, a2, b, delay_s, drift_tau_s = (np.asarray(v, np.float64) for v in
                                       (params.a1, params.a2, params.b, params.delay_s, params.drift_tau_s))
    dt_f32 = np.asarray(dt, f32)
    phi, gam = zoh_matrices_closed_form(a1, a2, b, dt_f32.astype(np.float64), xp=np)
    # float32 division and rounding, as the traced discretize does: the same dead time tick for tick
    delay_ticks = np.clip(np.round(delay_s.astype(f32) / dt_f32), 0, MAX_DELAY_TICKS).astype(np.int32)
    drift_alpha = -np.expm1(-dt_f32.astype(np.float64) / drift_tau_s)
    shape = np.shape(phi)[1:]
    # cast on the host and device_put: jnp.asarray(x, float32) compiles a conversion per shape
    put = lambda a, dtype: jax.device_put(np.ascontiguousarray(a, dtype))
    return PlantModel(params, put(phi, f32), put(gam, f32), put(np.broadcast_to(delay_ticks, shape), np.int32),
                      put(drift_alpha, f32), put(dt_f32, f32))


def init(model: PlantModel, noise_seed) -> PlantState:
    """At rest: x = v = 0, drift gain 1, the dead-time buffer full of 50 % duty (in the
    precision of ``a1``, at least float32)."""
    zero = jnp.zeros_like(model.params.a1)
    return PlantState(
        x=zero,
        v=zero,
        drift=zero + 1.0,
        delay_line=jnp.full((DELAY_LINE_LEN,) + jnp.shape(zero), DUTY_CENTER, jnp.promote_types(zero.dtype, jnp.float32)),
        noise_seed=jnp.asarray(noise_seed, jnp.uint32),
    )


def _hash32(x):
    """lowbias32 integer hash (Wellons): a counter-based generator, one word per call."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


_NOISE_SCALE = float(1.0 / np.sqrt(6.0 + 1.0 / 12.0))  # a Python float: weakly typed, stays float32


def sensor_noise(seed, tick):
    """Unit-variance, near-Gaussian noise for (seed, tick), cheap enough for 1 kHz x 10^4.

    One hashed 32-bit word ``w`` per sample: the popcount of its top 24 bits is
    Binomial(24, 1/2) (mean 12, variance 6, excess kurtosis -1/12); its low 8 bits
    add a uniform dither so the result is continuous. ``(popcount - 12 + dither) /
    sqrt(6 + 1/12)`` has mean 0 and variance 1 and is bounded by about +/- 5.
    Threefry (``jax.random.normal``) costs about 20x more per sample here and would
    dominate the whole closed loop. Stateless: the same (seed, tick) gives the same
    value, so chunked and unchunked runs agree.
    """
    word = _hash32(seed + jnp.asarray(tick).astype(jnp.uint32) * jnp.uint32(0x9E3779B9))
    ones = lax.population_count(word >> 8).astype(jnp.float32)
    dither = ((word & jnp.uint32(0xFF)).astype(jnp.float32) + 0.5) * (1.0 / 256.0) - 0.5
    return (ones - 12.0 + dither) * _NOISE_SCALE


def measure(model: PlantModel, state: PlantState, tick):
    """Sensor reading y(n) = x(n) + noise_std * noise(seed, n) [rad]."""
    return state.x + model.params.noise_std_rad * sensor_noise(state.noise_seed, tick)


def soft_limit(u, limit):
    """Linear for ``|u| <= 0.8 limit``, then a rational knee that saturates at ``limit``.

    Above the knee ``k = 0.8 limit``: ``k + s z / (1 + z)`` with ``s = limit - k`` and
    ``z = (|u| - k) / s``, so the value and the slope are continuous at the knee and
    the output approaches ``limit``. Odd in ``u``. (A rational knee rather than tanh:
    it is a third of the cost inside the 1 kHz loop.) NumPy in, NumPy out (a host-side check).
    """
    xp = array_namespace(u, limit)
    knee = MOMENT_KNEE * limit
    span = limit - knee
    mag = xp.abs(u)
    z = xp.maximum(mag - knee, 0.0) * (1.0 / span)
    return xp.sign(u) * xp.minimum(mag, knee + span * z / (1.0 + z))


def soft_limit_inverse(moment, limit):
    """The input ``u`` whose :func:`soft_limit` is ``moment``: the identity up to the knee
    ``k = 0.8 limit``, then ``k + s z`` with ``z = w / (1 - w)``, ``w = (|moment| - k) / s``.
    A moment at or beyond the limit has no input; it gets the one whose moment is
    :data:`INVERSE_REACH` of the way from the knee to the limit (a large input the duty clamp
    then bounds). NumPy in, NumPy out."""
    moment, limit = np.asarray(moment, float), np.asarray(limit, float)
    knee = MOMENT_KNEE * limit
    span = limit - knee
    mag = np.abs(moment)
    w = np.clip((mag - knee) / span, 0.0, INVERSE_REACH)
    return np.sign(moment) * np.where(mag > knee, knee + span * w / (1.0 - w), mag)


def valve_inverse(params: PlantParams, moment) -> np.ndarray:
    """The shifted duty ``duty - 50`` [duty units] whose valves, chambers and moment limit
    (:func:`actuate`'s chain, averaged PWM, the drift at 1) deliver ``moment`` [duty units]:
    ``v = soft_limit_inverse(moment, moment_limit)``, then ``(v - bias_duty) / gain_pos`` where
    that is >= 0, else ``/ gain_neg``. Not clamped (a moment beyond the limit or the clamp asks
    for more than the valves give). ``params``' leaves broadcast against ``moment``; NumPy."""
    v = soft_limit_inverse(moment, params.moment_limit) - np.asarray(params.bias_duty, float)
    return np.where(v >= 0.0, v / np.asarray(params.gain_pos, float), v / np.asarray(params.gain_neg, float))


def valve_input(duty, t, pwm_hz, dt, switched: bool):
    """Shifted valve input over one tick [duty units] from the (delayed) duty [%].

    Averaged: ``duty - 50``. Switched: the exact mean over ``[t, t + dt)`` of a square
    wave that is ``+50`` for the first ``duty/100`` of each PWM period and ``-50``
    for the rest; its mean over a whole period is again ``duty - 50``.
    """
    if not switched:
        return duty - DUTY_CENTER
    d = duty * 0.01
    p0 = t * pwm_hz
    p0 = p0 - jnp.floor(p0)
    width = dt * pwm_hz

    def on_time(p):
        whole = jnp.floor(p)
        return whole * d + jnp.minimum(p - whole, d)

    on_fraction = (on_time(p0 + width) - on_time(p0)) / width
    return 100.0 * on_fraction - DUTY_CENTER


def delay(line, signal, delay_ticks, tick):
    """Delay ``signal`` by ``delay_ticks`` (per actuator, 0..127) at shared tick ``tick``.

    ``line`` is a time-first ring of ``DELAY_LINE_LEN`` rows: row ``tick % L`` is
    written first (a whole row at a shared index, updated in place), then each
    actuator reads its own row ``(tick - delay) % L`` with one flat gather.

    Returns:
        ``(delayed, line)``: ``signal(tick - delay_ticks)`` and the updated line.
    """
    length = line.shape[0]
    line = lax.dynamic_update_index_in_dim(line, signal, jnp.mod(tick, length), 0)
    # The ring length is a power of two, so a bit mask is the (non-negative) modulo.
    rows = (tick - delay_ticks) & (length - 1)
    width = int(np.prod(line.shape[1:], dtype=np.int64))
    flat_index = rows * width + jnp.arange(width, dtype=jnp.int32).reshape(line.shape[1:])
    # The indices are in bounds by construction; promising it drops a clamp per element.
    delayed = line.reshape(-1).at[flat_index].get(mode="promise_in_bounds", unique_indices=True)
    return delayed, line


def actuate(model: PlantModel, state: PlantState, duty, tick, switched: bool = False):
    """The plant chain up to the core for the duty ``duty`` [%] issued at tick ``tick``:
    clamp, dead time, valves, chamber asymmetry and bias, moment limit, drift.

    Returns:
        ``(moment, delay_line, drift)``: the core's effective input m [duty units] this
        tick, and the updated dead-time line and drift gain.
    """
    p = model.params
    duty = jnp.clip(duty, DUTY_MIN, DUTY_MAX)
    delayed, line = delay(state.delay_line, duty, model.delay_ticks, tick)
    t = jnp.asarray(tick).astype(jnp.float32) * model.dt_s
    u = valve_input(delayed, t, p.pwm_hz, model.dt_s, switched)
    u = jnp.where(u >= 0.0, p.gain_pos, p.gain_neg) * u + p.bias_duty
    drift = state.drift + (p.drift_gain - state.drift) * model.drift_alpha
    return drift * soft_limit(u, p.moment_limit), line, drift


def core_step(model: PlantModel, x, v, moment):
    """One exact zero-order-hold tick of ``x'' + a2 x' + a1 x = b m``: ``(x, v)`` next."""
    phi, gam = model.phi, model.gam
    return (phi[0] * x + phi[1] * v + gam[0] * moment,
            phi[2] * x + phi[3] * v + gam[1] * moment)


def step(model: PlantModel, state: PlantState, duty, tick, switched: bool = False) -> PlantState:
    """Advance one tick under the duty command ``duty`` [%] issued at tick ``tick``."""
    moment, line, drift = actuate(model, state, duty, tick, switched)
    x, v = core_step(model, state.x, state.v, moment)
    return PlantState(x, v, drift, line, state.noise_seed)
