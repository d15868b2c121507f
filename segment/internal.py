"""Semi-public, one theme: the helpers the sibling packages (``sims``, ``tentacle``,
``transport``) use at their API boundaries, as ``equinox.internal`` is for equinox. Not for
users: no stability guarantee, names here may change without notice.

* Argument validation (clear ``ValueError``\\ s naming the parameter before anything is traced).
* :func:`atomic_path`: outputs written to a ``.part`` file, then renamed.
* :func:`array_namespace`: NumPy for host values, ``jax.numpy`` for JAX ones, so that one law
  serves a jitted loop and a host-side check (``sims.soft_limit``).
* :func:`round_up_size`: batch sizes, capacities and lengths rounded up so that similar sizes
  share one compiled program.
* :data:`OLDER_FUSION_EMITTERS` and :func:`older_fusion_emitters_known`: the XLA option the fit's
  programs compile with on CPU (``segment._xla``), which the test suite sets for every program.
"""

from ._files import atomic_path
from ._laws import array_namespace
from ._sizes import round_up_size
from ._validate import (
    ParameterError,
    as_float_array,
    check_float32,
    check_nonnegative,
    check_positive,
    check_positive_int,
    check_range,
    check_seed,
    leading_size,
)
from ._xla import OLDER_FUSION_EMITTERS, older_fusion_emitters_known

__all__ = [
    "ParameterError",
    "atomic_path",
    "array_namespace",
    "round_up_size",
    "OLDER_FUSION_EMITTERS",
    "older_fusion_emitters_known",
    "as_float_array",
    "check_float32",
    "check_nonnegative",
    "check_positive",
    "check_positive_int",
    "check_range",
    "check_seed",
    "leading_size",
]
