"""Populations of fabricated actuators, and the three named stand-ins for the paper's.

Every actuator's traits are drawn around the identified model of Sec. III
(:data:`segment.A1_IDENTIFIED`, :data:`segment.A2_IDENTIFIED`, :data:`segment.B_IDENTIFIED`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from segment import A1_IDENTIFIED, A2_IDENTIFIED, B_IDENTIFIED, deg_to_rad
from segment.internal import (
    as_float_array,
    check_float32,
    check_nonnegative,
    check_positive,
    check_positive_int,
    check_range,
    check_seed,
)

from ._plant import MAX_DELAY_TICKS, PlantParams
from ._random import draw, split_draws

_NOMINAL = dict(
    a1=A1_IDENTIFIED,
    a2=A2_IDENTIFIED,
    b=B_IDENTIFIED,
    delay_s=0.05,
    gain_pos=1.0,
    gain_neg=1.0,
    bias_duty=0.0,
    moment_limit=40.0,
    drift_gain=1.0,
    drift_tau_s=20.0,
    noise_std_rad=float(deg_to_rad(0.3)),
    pwm_hz=60.0,
)

#: Three actuators with distinct traits, standing in for the paper's actuators 1-3.
#: "1" is the identified actuator with a negative rest bias (Sec. VI-C) and a
#: slightly weak negative chamber; "2" is stiffer, faster and stronger on the
#: negative side; "3" is softer, slower, with a 20 % weaker negative chamber
#: (errata section 2) and an earlier moment limit.
NAMED_ACTUATORS = {
    "1": dict(_NOMINAL, gain_neg=0.9, bias_duty=-1.0, drift_gain=1.04, drift_tau_s=15.0),
    "2": dict(
        _NOMINAL,
        a1=4750.0,
        a2=520.0,
        b=122.0,
        delay_s=0.04,
        gain_neg=1.05,
        bias_duty=0.6,
        moment_limit=36.0,
        drift_gain=0.97,
        drift_tau_s=25.0,
    ),
    "3": dict(
        _NOMINAL,
        a1=3900.0,
        a2=450.0,
        b=108.0,
        delay_s=0.06,
        gain_neg=0.8,
        bias_duty=-0.5,
        moment_limit=32.0,
        drift_gain=1.05,
        drift_tau_s=10.0,
        noise_std_rad=float(deg_to_rad(0.4)),
    ),
}


def _validated(values: dict) -> dict:
    for name in ("a1", "a2", "b", "gain_pos", "gain_neg", "moment_limit",
                 "drift_gain", "drift_tau_s", "pwm_hz"):
        check_positive(name, values[name])
    check_nonnegative("noise_std_rad", values["noise_std_rad"])
    check_range("delay_s", values["delay_s"], 0.0, MAX_DELAY_TICKS * 1e-3)
    as_float_array("bias_duty", values["bias_duty"])
    return values


def plant_params(**values) -> PlantParams:
    """Validated :class:`PlantParams`; unspecified fields take the nominal values.

    Any field may be an array; all broadcast to one batch shape. Raises
    ``ValueError`` on unknown fields, NaN/inf, non-positive gains or coefficients,
    negative noise, or a dead time beyond the 127-tick buffer (at 1 kHz).
    """
    unknown = set(values) - set(PlantParams._fields)
    if unknown:
        raise ValueError(f"unknown plant parameter(s) {sorted(unknown)}; known: {list(PlantParams._fields)}")
    merged = _validated({**_NOMINAL, **values})
    shape = np.broadcast_shapes(*(np.shape(v) for v in merged.values()))
    # float32 on the host and device_put: jnp.asarray compiles a small program per shape
    return PlantParams(**{k: jax.device_put(np.broadcast_to(check_float32(k, merged[k]), shape).astype(np.float32))
                          for k in PlantParams._fields})


def named_actuators(names=("1", "2", "3")) -> PlantParams:
    """The named actuators stacked along a leading axis, in the order given.

    Raises ``ValueError`` for a name other than "1", "2", "3".
    """
    names = [str(n) for n in names]
    for name in names:
        if name not in NAMED_ACTUATORS:
            raise ValueError(f"unknown actuator {name!r}; the named actuators are {sorted(NAMED_ACTUATORS)}")
    stacked = {k: np.array([NAMED_ACTUATORS[n][k] for n in names]) for k in PlantParams._fields}
    return plant_params(**stacked)


class FabricationSpread(NamedTuple):
    """Fabrication variance of a population (log-normal sigmas unless noted).

    Attributes:
        a1_sigma, a2_sigma, b_sigma: relative spread of a1, a2, b.
        delay_range_s: dead time, uniform in this range [s] (the paper: 20-80 ms).
        asymmetry_sigma: spread of log(gain_neg / gain_pos).
        bias_sigma_duty: spread of the rest bias [duty units] (normal).
        moment_limit_range: uniform range of the moment limit [duty units].
        drift_sigma: spread of the final drift gain (normal around 1).
        drift_tau_range_s: uniform range of the drift time constant [s].
        noise_range_rad: uniform range of the sensor noise std [rad].
    """

    a1_sigma: float = 0.10
    a2_sigma: float = 0.08
    b_sigma: float = 0.12
    delay_range_s: tuple = (0.02, 0.08)
    asymmetry_sigma: float = 0.10
    bias_sigma_duty: float = 0.8
    moment_limit_range: tuple = (30.0, 45.0)
    drift_sigma: float = 0.03
    drift_tau_range_s: tuple = (5.0, 40.0)
    noise_range_rad: tuple = (float(deg_to_rad(0.15)), float(deg_to_rad(0.5)))


def sample_population(n: int, seed: int = 0, spread: FabricationSpread = FabricationSpread()) -> PlantParams:
    """``n`` actuators drawn reproducibly from ``seed`` (same seed, same population).

    Returns :class:`PlantParams` with leading axis ``(n,)``.
    """
    n = check_positive_int("population size", n)
    # ten subkeys, one per trait in this order: normal (a1, a2, b, asymmetry, bias, drift gain)
    # or uniform within a range (dead time, moment limit, drift time constant, noise)
    kinds = ("normal",) * 4 + (spread.delay_range_s, "normal", spread.moment_limit_range, "normal",
                               spread.drift_tau_range_s, spread.noise_range_rad)
    d = [v.astype(np.float64) for v in split_draws(jax.random.key(check_seed(seed)), n, kinds)]
    asym = np.exp(spread.asymmetry_sigma * d[3])
    return plant_params(
        a1=A1_IDENTIFIED * np.exp(spread.a1_sigma * d[0]),
        a2=A2_IDENTIFIED * np.exp(spread.a2_sigma * d[1]),
        b=B_IDENTIFIED * np.exp(spread.b_sigma * d[2]),
        delay_s=np.round(d[4], 3),
        gain_pos=np.sqrt(1.0 / asym),
        gain_neg=np.sqrt(asym),
        bias_duty=spread.bias_sigma_duty * d[5],
        moment_limit=d[6],
        drift_gain=1.0 + spread.drift_sigma * d[7],
        drift_tau_s=d[8],
        noise_std_rad=d[9],
    )


def trial_variation(params: PlantParams, seed: int, gain_sigma: float = 0.02, bias_sigma_duty: float = 0.3) -> PlantParams:
    """The same actuators on another trial: a small run-to-run change of chamber
    gains and rest bias (temperature, tube seating). Leading axis preserved."""
    shape = np.shape(params.b)
    k1, k2, k3 = jax.random.split(jax.random.key(check_seed(seed)), 3)
    f32 = np.float32

    def host(x):  # NumPy, not eager JAX (and device_put, not jnp.asarray): those compile per shape
        return np.asarray(x, f32)

    return params._replace(
        gain_pos=jax.device_put(host(params.gain_pos) * np.exp(f32(gain_sigma) * draw(jax.random.normal, k1, shape))),
        gain_neg=jax.device_put(host(params.gain_neg) * np.exp(f32(gain_sigma) * draw(jax.random.normal, k2, shape))),
        bias_duty=jax.device_put(host(params.bias_duty) + f32(bias_sigma_duty) * draw(jax.random.normal, k3, shape)),
    )
