"""Zenoh key expressions of a tentacle deployment.

    tentacle/<tentacle>/segment/<id>/setpoint    coordinator -> segment (inverse-dynamic setpoints)
    tentacle/<tentacle>/segment/<id>/telemetry   segment -> coordinator (batched samples)
    tentacle/<tentacle>/segment/<id>/alive       liveliness token of a running segment node
    tentacle/<tentacle>/segment/<id>/config      queryable: read or change a segment's settings
    tentacle/<tentacle>/segment/<id>/diagnostics segment -> anyone (tick lateness, rejections, 1 Hz)
    tentacle/<tentacle>/coordinator/alive        liveliness token of the coordinator
    tentacle/<tentacle>/segment/<id>/role/<mode>/v<version>
                                                 liveliness token beside ``alive``: the setpoint mode
                                                 (u_c, x_d) and wire version the segment runs, so a
                                                 coordinator names a mismatch at discovery
"""

from __future__ import annotations

import re

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
CHANNELS = ("setpoint", "telemetry", "alive", "config", "diagnostics")


def _check_name(tentacle: str) -> str:
    if not _NAME.match(str(tentacle)):
        raise ValueError(f"tentacle name must match [A-Za-z0-9_-]+, got {tentacle!r}")
    return str(tentacle)


def _check_segment(segment_id) -> int:
    if int(segment_id) != segment_id or not 0 <= int(segment_id) <= 0xFFFF:
        raise ValueError(f"segment id must be an integer in 0..65535, got {segment_id!r}")
    return int(segment_id)


def segment_key(tentacle: str, segment_id: int, channel: str) -> str:
    """The key of one segment's ``channel`` (``setpoint``, ``telemetry`` or ``alive``)."""
    if channel not in CHANNELS:
        raise ValueError(f"unknown channel {channel!r}; choose one of {CHANNELS}")
    return f"tentacle/{_check_name(tentacle)}/segment/{_check_segment(segment_id)}/{channel}"


def all_segments(tentacle: str, channel: str) -> str:
    """The wildcard over every segment's ``channel``."""
    if channel not in CHANNELS:
        raise ValueError(f"unknown channel {channel!r}; choose one of {CHANNELS}")
    return f"tentacle/{_check_name(tentacle)}/segment/*/{channel}"


def parse_segment_key(key: str) -> tuple:
    """``(tentacle, segment_id, channel)`` from a key; ``ValueError`` if it is not one of ours."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != "tentacle" or parts[2] != "segment" or parts[4] not in CHANNELS:
        raise ValueError(f"not a tentacle segment key: {key!r}")
    try:
        return _check_name(parts[1]), _check_segment(int(parts[3])), parts[4]
    except ValueError as exc:
        raise ValueError(f"not a tentacle segment key: {key!r} ({exc})") from None


#: The setpoint modes a role token names (the wire's MODE_UC, MODE_XD).
ROLE_MODES = ("u_c", "x_d")


def role_key(tentacle: str, segment_id: int, mode: str, version: int) -> str:
    """The liveliness key of a segment's role: its setpoint ``mode`` and wire ``version``."""
    if mode not in ROLE_MODES:
        raise ValueError(f"unknown setpoint mode {mode!r}; choose one of {ROLE_MODES}")
    return f"tentacle/{_check_name(tentacle)}/segment/{_check_segment(segment_id)}/role/{mode}/v{int(version)}"


def all_roles(tentacle: str = "*") -> str:
    """The wildcard over every segment's role token (of every tentacle by default)."""
    return f"tentacle/{tentacle if tentacle == '*' else _check_name(tentacle)}/segment/*/role/**"


def parse_role_key(key: str) -> tuple:
    """``(tentacle, segment_id, mode, version)`` from a role key (:func:`role_key`); the mode
    and version as given, so that a newer segment's role is reported rather than refused.
    ``ValueError`` for a key that is not a role key."""
    parts = str(key).split("/")
    if len(parts) != 7 or parts[0] != "tentacle" or parts[2] != "segment" or parts[4] != "role" \
            or not parts[6].startswith("v") or not parts[6][1:].isdigit():
        raise ValueError(f"not a tentacle role key: {key!r}")
    try:
        return _check_name(parts[1]), _check_segment(int(parts[3])), parts[5], int(parts[6][1:])
    except ValueError as exc:
        raise ValueError(f"not a tentacle role key: {key!r} ({exc})") from None


#: Every tentacle's segment liveliness tokens (a coordinator names those of other tentacles).
ALL_ALIVE = "tentacle/*/segment/*/alive"


def coordinator_key(tentacle: str) -> str:
    """The coordinator's liveliness key."""
    return f"tentacle/{_check_name(tentacle)}/coordinator/alive"
