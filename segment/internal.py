"""Semi-public: what the sibling packages (``sims``, ``tentacle``, ``transport``) and the
tests share with ``segment`` beyond its public API, as ``equinox.internal`` is for
equinox. Not for users: names here may change without notice.

* Argument validation at API boundaries (clear ``ValueError``\\ s before anything is traced).
* :mod:`firmware`: building the C firmware for the host (parity tests, SIL) and its flags.
* :class:`RingStats`: a window of timings for percentiles (the node and the coordinator), and
  :func:`collector_off`, the garbage-collector setting a 1 kHz loop runs under.
* COBS framing of serial links (:func:`cobs_encode`, :func:`cobs_decode`, :class:`FrameSplitter`):
  the valve-board adapter and the firmware bridge frame their UART bytes the same way.
* :func:`atomic_path`: outputs written to a ``.part`` file, then renamed.
* :func:`array_namespace`: NumPy for host values, ``jax.numpy`` for JAX ones, so that one law
  serves a jitted loop and a host-side check (``sims.soft_limit``).
* :func:`round_up_size`: batch sizes, capacities and lengths rounded up so that similar sizes
  share one compiled program.
* :data:`OLDER_FUSION_EMITTERS` and :func:`older_fusion_emitters_known`: the XLA option the fit's
  programs compile with on CPU (``segment._xla``), which the test suite sets for every program.
"""

from . import _firmware as firmware
from ._embedded import RingStats, collector_off
from ._files import atomic_path
from ._laws import array_namespace
from ._serial import FrameSplitter, cobs_decode, cobs_encode
from ._sizes import round_up_size
from ._validate import (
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
    "firmware",
    "FrameSplitter",
    "cobs_decode",
    "cobs_encode",
    "RingStats",
    "collector_off",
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
