"""The C99 firmware of a segment and its host side: the sources, the build, the ctypes bindings.

The C sources (``seg_ctrl.[ch]``: the loop; ``seg_wire.[ch]``: the wire codec;
``seg_cobs.[ch]``: COBS framing; ``host/``: host drivers for SIL and measurements) live in
this directory. :func:`build` compiles them for the host with the firmware's warning flags
(:data:`WARNINGS`); :class:`FirmwareController` runs the compiled loop through ctypes, tick
for tick beside :class:`segment.embedded.EmbeddedLoop` (the parity tests), and :mod:`wire`
binds the C codec (decode, encode, the UART splitter) for the same purpose.

``boards/`` ports the firmware to a Cortex-M4F board (``boards/netduinoplus2/``, an STM32F405
that QEMU emulates): :func:`build_image` cross-compiles its images with the same warning flags,
:func:`boot_segment` boots the segment image in QEMU with its UART on a pty (software in the
loop on ARM), :func:`replay_on_arm` replays recorded readings through the ARM build and
:func:`tick_instructions` counts a tick's instructions under QEMU ``-icount``.
"""

from . import _wire as wire
from ._arm import (
    ARM_FLAGS,
    BOARD,
    BOARD_NICENESS,
    CORE_MHZ,
    IMAGES,
    INSTALL_HINT,
    N_COUNTERS,
    OUTPUT,
    arm_flags,
    arm_tool,
    board_words,
    boot_segment,
    build_image,
    feed_frames,
    image_size,
    missing_tools,
    qemu_system_arm,
    replay_on_arm,
    run_image,
    symbols,
    tick_cycles,
    tick_instructions,
    words_from_args,
)
from ._build import FIRMWARE_DIR, SANITIZERS, WARNINGS, FirmwareBuildError, build, build_dir, compiler
from ._ctrl import ERRORS, MAX_HORIZON, FirmwareController, FirmwareSample, error_text, seg_params, watchdog_ticks
from ._ctrl import library as ctrl_library

__all__ = [
    "ARM_FLAGS",
    "BOARD",
    "BOARD_NICENESS",
    "CORE_MHZ",
    "FIRMWARE_DIR",
    "IMAGES",
    "INSTALL_HINT",
    "ERRORS",
    "MAX_HORIZON",
    "N_COUNTERS",
    "OUTPUT",
    "SANITIZERS",
    "WARNINGS",
    "FirmwareBuildError",
    "FirmwareController",
    "ctrl_library",
    "FirmwareSample",
    "arm_flags",
    "arm_tool",
    "board_words",
    "boot_segment",
    "build",
    "build_dir",
    "build_image",
    "compiler",
    "error_text",
    "feed_frames",
    "image_size",
    "missing_tools",
    "qemu_system_arm",
    "replay_on_arm",
    "run_image",
    "seg_params",
    "symbols",
    "tick_cycles",
    "tick_instructions",
    "watchdog_ticks",
    "wire",
    "words_from_args",
]
