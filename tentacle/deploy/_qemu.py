"""Software in the loop on an emulated board: the firmware's ARM image in QEMU, one per segment.

:func:`start_qemu_segments` is :func:`tentacle.deploy.start_sil_segments` with the host process
replaced by the board: it builds the netduinoplus2 segment image (``segment/firmware/boards/``,
an STM32F405 Cortex-M4F at 168 MHz), boots one ``qemu-system-arm`` per segment with the
board's USART1 on a pty and returns the pty paths, which :func:`tentacle.deploy.start_bridges`
(``tentacle bridge``) opens as it opens ``/dev/ttyUSB0``. The board runs its 1 kHz SysTick
tick in emulated time (QEMU's virtual clock follows the host's; the ticks a descheduled emulator
loses are run late, as the host SIL runs its late ticks), the loop core, codec and ``seg_app``
as a real board runs them, and the description's plant as a stand-in behind the sensor and valve
hooks (the same settings as the host SIL's: :func:`tentacle.deploy.firmware_args`). QEMU runs at
niceness -10 where the host allows it (``segment.firmware.BOARD_NICENESS``).

QEMU's model of the STM32 USART takes one received byte per round trip of the emulator's I/O
thread (some 20 KB/s; a setpoint frame arrives within a few ms, but a loaded host stretches
it). :func:`wait_for_boards` asks each board for its settings until it answers: call it after
:func:`tentacle.deploy.start_bridges` and before the coordinator drives the segments, so the
coordinator starts on lines that carry frames both ways.

A machine without QEMU or the ARM toolchain gets one line naming what to install (a
``segment.firmware.FirmwareBuildError`` from :func:`build_qemu_firmware`).
"""

from __future__ import annotations

import os
import signal
import time

import zenoh

import segment.firmware as _firmware
import transport

from .._description import Tentacle
from .._processes import follow_parent_command, stop_processes
from ._sil import firmware_args


def build_qemu_firmware():
    """The board's segment image (built once, then cached), after checking that QEMU is there:
    ``FirmwareBuildError`` naming the packages to install otherwise."""
    _firmware.qemu_system_arm()
    return _firmware.build_image("segment")


def start_qemu_segments(tentacle: Tentacle, out_dir, watchdog_ms: float = 100.0, exe=None) -> tuple[list, list]:
    """Boot one emulated board per segment (segment ``i`` on ``ports[i]``, the board's log and
    QEMU's messages in ``out_dir/firmware-<i>.log``); returns ``(processes, pty paths)``.

    ``watchdog_ms`` [ms] is each board's setpoint timeout; the boards stamp their frames on this
    host's monotonic clock [ns] (``clock_ns``: the clock at boot, then 1 ms a tick). Each QEMU follows this process
    (SIGTERM when the calling thread ends: :func:`tentacle.deploy.follow_parent_command`) and
    exits with status 0 on SIGTERM. ``exe``: a built :func:`build_qemu_firmware` (default: built here).
    """
    elf = build_qemu_firmware() if exe is None else exe
    procs, ports = [], []
    try:
        for i in range(len(tentacle.lengths_m)):
            # The stamps on the host's monotonic clock, as seg_sil stamps them (from the board's
            # boot on: the ticks QEMU starts late or runs late make the telemetry look older).
            args = [*firmware_args(tentacle, i, watchdog_ms), f"clock_ns={time.monotonic_ns()}"]
            words = _firmware.words_from_args(args)
            proc, port = _firmware.boot_segment(elf, words, os.path.join(out_dir, f"firmware-{i}.log"),
                                                wrap=follow_parent_command, start_new_session=True)
            procs.append(proc)
            ports.append(port)
    except BaseException:
        stop_processes(procs, grace_s=0.0, first_signal=signal.SIGKILL)
        raise
    return procs, ports


def wait_for_boards(session: zenoh.Session, name: str, ids, timeout_s: float = 10.0, stop=None) -> bool:
    """Ask each board ``ids`` of tentacle ``name`` for its settings (a config read through its
    bridge, 0.5 s [s] a try) until it answers, ``timeout_s`` [s] passes or ``stop`` (a
    :class:`threading.Event`) is set; True when all answered."""
    end = time.monotonic() + timeout_s
    for i in ids:
        key = transport.segment_key(name, int(i), "config")
        while not any(r.ok is not None for r in session.get(key, timeout=0.5)):
            if time.monotonic() > end or (stop is not None and stop.is_set()):
                return False
            time.sleep(0.05)
    return True
