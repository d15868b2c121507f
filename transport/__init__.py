"""zenoh transport: key expressions, the wire format of setpoints and telemetry, session config.

The coordinator and the segment nodes build on these (see the deployment issue).
"""

from ._keys import CHANNELS, all_segments, parse_segment_key, segment_key
from ._session import MODES, session_config
from ._wire import (
    KIND_SETPOINT,
    KIND_TELEMETRY,
    MAX_SAMPLES,
    SETPOINT_DTYPE,
    TELEMETRY_DTYPE,
    Frame,
    WireError,
    decode,
    encode,
)

__all__ = [
    "CHANNELS",
    "KIND_SETPOINT",
    "KIND_TELEMETRY",
    "MAX_SAMPLES",
    "MODES",
    "SETPOINT_DTYPE",
    "TELEMETRY_DTYPE",
    "Frame",
    "WireError",
    "all_segments",
    "decode",
    "encode",
    "parse_segment_key",
    "segment_key",
    "session_config",
]
