"""The C99 firmware of a segment and its host side: the sources, the build, the ctypes bindings.

The C sources (``seg_ctrl.[ch]``: the loop; ``seg_wire.[ch]``: the wire codec;
``seg_cobs.[ch]``: COBS framing; ``host/``: host drivers for SIL and measurements) live in
this directory. :func:`build` compiles them for the host with the firmware's warning flags
(:data:`WARNINGS`); :class:`FirmwareController` runs the compiled loop through ctypes, tick
for tick beside :class:`segment.embedded.EmbeddedLoop` (the parity tests), and :mod:`wire`
binds the C codec (decode, encode, the UART splitter) for the same purpose.
"""

from . import _wire as wire
from ._build import FIRMWARE_DIR, SANITIZERS, WARNINGS, FirmwareBuildError, build, build_dir, compiler
from ._ctrl import MAX_HORIZON, FirmwareController, FirmwareSample, error_text, seg_params, watchdog_ticks

__all__ = [
    "FIRMWARE_DIR",
    "MAX_HORIZON",
    "SANITIZERS",
    "WARNINGS",
    "FirmwareBuildError",
    "FirmwareController",
    "FirmwareSample",
    "build",
    "build_dir",
    "compiler",
    "error_text",
    "seg_params",
    "watchdog_ticks",
    "wire",
]
