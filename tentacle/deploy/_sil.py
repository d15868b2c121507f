"""Software in the loop: firmware segments (``seg_sil``, the C core on a serial line) behind bridges.

:func:`start_sil_segments` builds the host firmware (``segment/firmware/host/seg_sil.c`` with
the core and codec), gives each segment a pty pair, starts one firmware process per segment on
the pty's master (the MCU's UART) and returns the pty slave paths, which a
:class:`transport.SerialBridge` opens as it would open ``/dev/ttyUSB0``. The firmware's
simulated actuator is the description's plant (its ZOH matrices from :func:`sims.discretize_on_host`,
dead time, asymmetry, bias and moment limit; no drift and no sensor noise).
"""

from __future__ import annotations

import os
import subprocess
import threading

import jax
import numpy as np
import zenoh

import segment.firmware as _firmware
import sims
import transport

from .._description import Tentacle
from .._processes import follow_parent_command

SIL_SOURCES = ("host/seg_sil.c", "seg_ctrl.c", "seg_wire.c", "seg_cobs.c")


def build_sil_firmware():
    """The host firmware executable (built once, then cached); ``FirmwareBuildError`` without a C compiler."""
    return _firmware.build(SIL_SOURCES, "seg_sil", shared=False)


def firmware_args(tentacle: Tentacle, i: int, watchdog_ms: float = 100.0, telemetry_every: int = 10) -> list:
    """``key=value`` arguments of segment ``i``'s firmware process (u_c mode), the law's gains included."""
    plant = jax.tree.map(lambda a: np.asarray(a, np.float32)[i] if np.ndim(a) else np.float32(a), tentacle.plants)
    ctrl = jax.tree.map(lambda a: float(np.asarray(a).reshape(-1)[i if np.size(a) > 1 else 0]), tentacle.controllers)
    dt = ctrl.dt_s
    model = sims.discretize_on_host(jax.tree.map(lambda a: np.atleast_1d(a), plant), np.float32(dt))
    phi, gam = np.asarray(model.phi, float).reshape(4), np.asarray(model.gam, float).reshape(2)
    values = dict(segment=i, horizon=0, a1m=ctrl.model.a1m, a2m=ctrl.model.a2m, bm=ctrl.model.bm,
                  hold_s=ctrl.model.hold_s, uc_limit=ctrl.model.uc_limit, gamma=ctrl.gamma, theta_init=ctrl.theta_init,
                  theta_min=ctrl.theta_min, theta_max=ctrl.theta_max, duty_center=ctrl.duty_center,
                  duty_min=ctrl.duty_min, duty_max=ctrl.duty_max, dt=dt,
                  watchdog_ticks=max(1, round(watchdog_ms * 1e-3 / dt)), telemetry_every=telemetry_every,
                  delay_ticks=int(np.asarray(model.delay_ticks).reshape(-1)[0]), gain_pos=float(plant.gain_pos),
                  gain_neg=float(plant.gain_neg), bias=float(plant.bias_duty), moment_limit=float(plant.moment_limit),
                  phi0=phi[0], phi1=phi[1], phi2=phi[2], phi3=phi[3], gam0=gam[0], gam1=gam[1],
                  **ctrl.gains._asdict())  # the law's gains (segment.AdaptiveGains)
    return [f"{k}={float(v)!r}" for k, v in values.items()]


def start_sil_segments(tentacle: Tentacle, out_dir, watchdog_ms: float = 100.0, exe=None) -> tuple[list, list]:
    """Start one firmware process per segment (segment ``i`` on ``ports[i]``, its log
    ``firmware-<i>.log`` in ``out_dir``); returns ``(processes, slave port paths)``. Each
    follows this process (SIGTERM when the calling thread ends, a SIGKILL of this process
    included: :func:`tentacle.deploy.follow_parent_command`). ``exe``: a built
    :func:`build_sil_firmware` (default: built here)."""
    exe = build_sil_firmware() if exe is None else exe
    procs, ports = [], []
    try:
        for i in range(len(tentacle.lengths_m)):
            master, slave = os.openpty()
            try:
                ports.append(os.ttyname(slave))
                with open(os.path.join(out_dir, f"firmware-{i}.log"), "wb") as log:
                    cmd = follow_parent_command([str(exe), f"fd:{master}", *firmware_args(tentacle, i, watchdog_ms)])
                    procs.append(subprocess.Popen(cmd, pass_fds=[master], stdout=log, stderr=subprocess.STDOUT,
                                                  stdin=subprocess.DEVNULL, start_new_session=True))
            finally:
                # The firmware holds the master; nobody holds the slave until a bridge opens it,
                # so closing a bridge's port really is pulling the cable.
                os.close(master)
                os.close(slave)
    except BaseException:
        for p in procs:
            p.kill()
            p.wait()
        raise
    return procs, ports


def start_bridges(session: zenoh.Session, name: str, ports, stop: threading.Event, baud: float = 1_000_000):
    """:func:`transport.run_bridges` for segment ``i`` on ``ports[i]``, in a thread; returns
    ``(bridges, thread)``."""
    bridges = [transport.SerialBridge(port, name, sid, baud) for sid, port in enumerate(ports)]
    thread = threading.Thread(target=transport.run_bridges, args=(bridges, session, stop), name="serial-bridges")
    thread.start()
    return bridges, thread
