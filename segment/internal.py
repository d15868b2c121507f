"""Semi-public: what the sibling packages (``sims``, ``tentacle``, ``transport``) and the
tests share with ``segment`` beyond its public API, as ``equinox.internal`` is for
equinox. Not for users: names here may change without notice.

* Argument validation at API boundaries (clear ``ValueError``\\ s before anything is traced).
* :class:`RingStats`: a window of timings for percentiles (the node and the coordinator).
* :func:`atomic_path`: outputs written to a ``.part`` file, then renamed.
"""

from ._embedded import RingStats
from ._files import atomic_path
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

__all__ = [
    "RingStats",
    "atomic_path",
    "as_float_array",
    "check_float32",
    "check_nonnegative",
    "check_positive",
    "check_positive_int",
    "check_range",
    "check_seed",
    "leading_size",
]
