"""Zenoh session configuration (eclipse-zenoh 1.x), in one place.

The values go through ``Config.insert_json5``, which takes JSON5 *text*: a mode of
``peer`` is written ``'"peer"'``. Always close a session (``with zenoh.open(conf)``):
a session left open with Python callbacks hangs the interpreter at exit.
"""

from __future__ import annotations

import json

import zenoh

MODES = ("peer", "client", "router")


def session_config(mode: str = "peer", listen=(), connect=(), multicast_scouting: bool = False,
                   lease_ms: int | None = None) -> zenoh.Config:
    """A :class:`zenoh.Config` for ``mode`` with explicit endpoints.

    Multicast scouting is off by default (deterministic tests, no stray peers);
    ``scouting/delay`` is 0 so that a connecting peer opens without a 0.5 s wait.
    ``lease_ms`` shortens the transport lease so a hung peer is declared gone sooner.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    conf.insert_json5("scouting/delay", "0")
    if lease_ms is not None:
        if int(lease_ms) <= 0:
            raise ValueError(f"lease_ms must be > 0, got {lease_ms!r}")
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf
