"""Deployment over zenoh: segment nodes, the coordinator, its trace, the recorder, the demo, SIL.

* A segment node (:func:`run_segment_node`, :class:`SegmentNode`; ``tentacle segment``) runs
  the hosted segments' 1 kHz MIT-rule loop (:class:`segment.embedded.EmbeddedLoop`) on the
  simulated plant of the description or a valve/sensor board, with a watchdog.
* The coordinator (:func:`run_coordinator`, :class:`Coordinator`; ``tentacle coordinator``)
  finds segments by liveliness, writes each its law (:func:`write_laws`: gamma and the adaptive
  gains of the description, acknowledged; again, before its setpoints, to one that joins later:
  :class:`LawKeeper`) and sends inverse-dynamic setpoints (eq. 9-10, or the
  planned ``inverse`` / ``two-channel`` tables: :func:`planned_channels`) at 100 Hz; its
  :class:`TraceWriter` appends their telemetry to a trace in the schema ``tentacle fit`` reads.
* :func:`record_telemetry` streams the telemetry to a rerun file (``tentacle record``, its own
  process); :func:`run_demo` starts nodes, a recorder and a coordinator on loopback
  (``tentacle demo``); :func:`start_sil_segments` and :func:`start_bridges` run the C firmware
  as segments behind serial bridges (software in the loop), :func:`start_qemu_segments` its
  Cortex-M4F image in QEMU, one emulated board per segment (``tentacle demo --sil qemu``).
* Every child a command starts follows it (:func:`start_process`,
  :func:`follow_parent_command`): SIGTERM from Linux when the parent dies, SIGKILL included.
* The checks every command makes before it touches an output or starts a process
  (:func:`check_watchdog_ms`, :func:`check_run_length`, :func:`check_output_dir`,
  :func:`check_output_file`, ...); :func:`measure_watchdog_trips` times a node's watchdog in
  wall time, beside CPU hogs if asked (:func:`start_hogs`).

The wire format and keys are :mod:`transport`'s (``docs/protocol.md``).
"""

from .._processes import follow_parent_command
from ._coordinator import Coordinator
from ._demo import (
    TRAJECTORIES,
    discard_recording,
    link_statistics,
    node_command,
    read_stats,
    record_command,
    recorder_log_path,
    run_demo,
    start_process,
    start_recorder,
    stop_on_signals,
    wait_for_line,
)
from ._errors import (
    MAX_WATCHDOG_MS,
    MIN_WATCHDOG_MS,
    DeployError,
    check_count,
    check_output_dir,
    check_output_file,
    check_run_length,
    check_seconds,
    check_watchdog_ms,
    interruptible,
)
from ._laws import LAW_REPLY_S, LawKeeper, planned_channels, write_laws
from ._link import VERSION_EVIDENCE, SegmentLink
from ._node import SegmentNode, hosted_params, keep_threads_off, parse_ids, run_segment_node
from ._qemu import build_qemu_firmware, start_qemu_segments, wait_for_boards
from ._record import RECORDER_READY, record_telemetry
from ._run_coordinator import DEFAULT_ENDPOINT, run_coordinator
from ._sil import build_sil_firmware, firmware_args, start_bridges, start_sil_segments
from ._trace_writer import FLUSH_S, TRACE_HEADER, TraceWriter
from ._watchdog import measure_watchdog_trips, start_hogs

__all__ = [
    "MAX_WATCHDOG_MS",
    "MIN_WATCHDOG_MS",
    "TRAJECTORIES",
    "build_qemu_firmware",
    "build_sil_firmware",
    "check_count",
    "check_output_dir",
    "check_output_file",
    "check_run_length",
    "check_seconds",
    "check_watchdog_ms",
    "discard_recording",
    "follow_parent_command",
    "interruptible",
    "measure_watchdog_trips",
    "recorder_log_path",
    "start_hogs",
    "start_recorder",
    "wait_for_line",
    "DEFAULT_ENDPOINT",
    "LAW_REPLY_S",
    "FLUSH_S",
    "RECORDER_READY",
    "TRACE_HEADER",
    "Coordinator",
    "VERSION_EVIDENCE",
    "DeployError",
    "SegmentLink",
    "SegmentNode",
    "TraceWriter",
    "firmware_args",
    "hosted_params",
    "keep_threads_off",
    "link_statistics",
    "node_command",
    "parse_ids",
    "planned_channels",
    "read_stats",
    "record_command",
    "record_telemetry",
    "run_coordinator",
    "run_demo",
    "run_segment_node",
    "start_bridges",
    "start_process",
    "start_qemu_segments",
    "start_sil_segments",
    "stop_on_signals",
    "wait_for_boards",
    "write_laws",
    "LawKeeper",
]
