"""Rounded-up sizes, so that similar sizes share one compiled program.

JAX compiles a program per array shape. A batch, a record capacity or a draw's length
rounded up by :func:`round_up_size` takes few distinct values: fits of 5 to 8 segments,
runs of 65 to 128 recorded blocks, draws of 257 to 512 values each share one program.
"""

from __future__ import annotations


def round_up_size(n: int, step: int, smallest: int = 1) -> int:
    """``n`` rounded up to a power of two (at least ``smallest``) up to ``step``, and to a
    multiple of ``step`` beyond: at most twice ``n`` below ``step``, at most ``step - 1`` more
    above it. ``step`` is a power of two."""
    if n <= step:
        return max(smallest, 1 << max(n - 1, 0).bit_length())
    return -(-n // step) * step
