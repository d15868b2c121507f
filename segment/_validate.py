"""Argument checks at the API boundary: clear errors before anything is traced."""

from __future__ import annotations

import jax
import numpy as np


class ParameterError(ValueError):
    """A bad argument; :attr:`parameter` is the parameter's name, the message starts with it.

    The library names its parameters (``duration_s``, ``telemetry_hz``); the command line
    turns the name into its own flag (``--duration``) when it reports the error.
    """

    def __init__(self, parameter: str, message: str):
        super().__init__(message)
        self.parameter = parameter


ParameterError.__module__ = "segment"  # as users name it (``segment.ParameterError``)


def as_float_array(name: str, value) -> np.ndarray:
    """``value`` as a float64 NumPy array; raises ``ValueError`` if any entry is NaN/inf."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, f"{name} must be numeric, got {value!r}") from exc
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ParameterError(name, f"{name} must be finite; {bad} entr{'y is' if bad == 1 else 'ies are'} NaN or inf")
    return arr


#: The largest magnitude the float32 loops hold.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_float32(name: str, value, given: str | None = None) -> np.ndarray:
    """``value`` (already finite) also fits float32, the precision the loops run at.

    ``given`` names the value as the user gave it, when ``value`` was derived from it
    (``gamma`` from ``gamma_paper``), so the message speaks of what the user typed.
    """
    arr = as_float_array(name, value)
    if np.any(np.abs(arr) > FLOAT32_MAX):
        worst = float(arr.flat[int(np.argmax(np.abs(arr)))])
        source = f" (from {given})" if given else ""
        raise ParameterError(name, f"{name} = {worst:.3g}{source} is too large: the loop runs in float32, which "
                                   f"holds magnitudes up to {FLOAT32_MAX:.3g}")
    return arr


def check_positive(name: str, value) -> np.ndarray:
    arr = as_float_array(name, value)
    if np.any(arr <= 0):
        raise ParameterError(name, f"{name} must be > 0, got min {arr.min():g}")
    return arr


def check_nonnegative(name: str, value) -> np.ndarray:
    arr = as_float_array(name, value)
    if np.any(arr < 0):
        raise ParameterError(name, f"{name} must be >= 0, got min {arr.min():g}")
    return arr


def check_range(name: str, value, low: float, high: float) -> np.ndarray:
    arr = as_float_array(name, value)
    if np.any(arr < low) or np.any(arr > high):
        raise ParameterError(name, f"{name} must lie in [{low:g}, {high:g}], got [{arr.min():g}, {arr.max():g}]")
    return arr


def check_positive_int(name: str, value) -> int:
    """``value`` as an ``int`` >= 1; raises ``ValueError`` naming ``name`` for anything else
    (fractions, NaN, inf, booleans, non-numbers)."""
    try:
        ok = not isinstance(value, bool) and int(value) == value and int(value) >= 1
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ParameterError(name, f"{name} must be a positive integer, got {value!r}")
    return int(value)


#: Seeds are 32-bit: JAX's PRNG keys and the sensor-noise hash take 0 .. 2**32 - 1.
SEED_MAX = 2**32 - 1


def check_seed(value, name: str = "seed") -> int:
    """``value`` as a seed ``0 <= seed <= 2**32 - 1``; ``ValueError`` naming ``name`` otherwise."""
    try:
        ok = not isinstance(value, bool) and int(value) == value and 0 <= int(value) <= SEED_MAX
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ParameterError(name, f"{name} must be an integer in 0..{SEED_MAX} (32 bits), got {value!r}")
    return int(value)


def leading_size(tree) -> int:
    """The common leading dimension of every leaf of a batched pytree.

    Raises ``ValueError`` naming the field when the leaves disagree or are scalars.
    """
    sizes = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        name = jax.tree_util.keystr(path).lstrip(".")
        shape = np.shape(leaf)
        if not shape:
            raise ParameterError(name, f"{name} is a scalar; batched inputs need a leading actuator axis")
        sizes.setdefault(shape[0], name)
    if len(sizes) > 1:
        detail = ", ".join(f"{name} has {n}" for n, name in sizes.items())
        raise ValueError(f"mismatched batch sizes: {detail}")
    return next(iter(sizes))
