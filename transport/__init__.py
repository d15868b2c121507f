"""zenoh transport: key expressions, the wire format (v2, ``docs/protocol.md``), sessions.

How a process reaches zenoh (:class:`ZenohOptions`, :func:`session_config`), the credentials
and access-control list of a production deployment, and the serial bridge of a firmware
segment. The segment nodes and the coordinator (:mod:`tentacle.deploy`) build on these.
"""

from ._keys import CHANNELS, all_segments, coordinator_key, parse_segment_key, segment_key
from ._security import COORDINATOR_USER, SEGMENT_USER, access_control, read_password, write_credentials
from ._serial_bridge import SerialBridge, run_bridges
from ._session import MODES, RETRY, ZenohOptions, session_config
from ._wire import (
    ANGLE_BOUND,
    CONFIG,
    CONFIG_APPLIED,
    CONFIG_BOUNDS,
    CONFIG_FIELDS,
    CONFIG_READ,
    CONFIG_WRITE,
    DIAGNOSTICS,
    FLAG_SAFE,
    FLAG_SENSOR_FAULT,
    FLAG_SETPOINT_REJECTED,
    FLAG_WATCHDOG_TRIPPED,
    MAX_TELEMETRY_SAMPLES,
    MESSAGE_TYPES,
    MODE_UC,
    MODE_XD,
    REJECT_REASONS,
    SETPOINT,
    SETPOINT_MODES,
    STATE_RUNNING,
    STATE_SAFE,
    STATE_WAITING,
    TELEMETRY,
    TELEMETRY_DTYPE,
    UC_BOUND,
    VERSION,
    Config,
    Decoder,
    Diagnostics,
    Frame,
    Setpoint,
    Telemetry,
    WireError,
    config_read_request,
    decode,
    encode_config,
    encode_diagnostics,
    encode_setpoint,
    encode_telemetry,
    merge_counts,
    reseal,
    seq_newer,
)

__all__ = [
    "ANGLE_BOUND", "CONFIG_BOUNDS", "UC_BOUND",
    "CHANNELS", "COORDINATOR_USER", "RETRY", "SEGMENT_USER", "access_control", "read_password",
    "write_credentials", "CONFIG", "CONFIG_APPLIED", "CONFIG_FIELDS", "CONFIG_READ", "CONFIG_WRITE", "DIAGNOSTICS",
    "FLAG_SAFE", "FLAG_SENSOR_FAULT", "FLAG_SETPOINT_REJECTED", "FLAG_WATCHDOG_TRIPPED", "MAX_TELEMETRY_SAMPLES",
    "MESSAGE_TYPES", "MODES", "MODE_UC", "MODE_XD", "REJECT_REASONS", "SETPOINT", "SETPOINT_MODES",
    "STATE_RUNNING", "STATE_SAFE", "STATE_WAITING", "TELEMETRY", "TELEMETRY_DTYPE", "VERSION", "Config",
    "Decoder", "Diagnostics", "SerialBridge", "Frame", "Setpoint", "Telemetry", "WireError", "all_segments",
    "config_read_request", "run_bridges",
    "coordinator_key", "decode", "encode_config", "encode_diagnostics", "encode_setpoint", "encode_telemetry",
    "merge_counts", "parse_segment_key", "reseal", "segment_key", "seq_newer", "session_config", "ZenohOptions",
]
