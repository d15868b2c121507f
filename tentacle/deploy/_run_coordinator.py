"""``run_coordinator``: a coordinator's whole run, from a description to its report.

The function behind ``tentacle coordinator`` (beside :func:`tentacle.deploy.run_segment_node`):
plan the path, open the session, wait for the segments (and the recorder, if one is asked
for), drive them, and report per-segment tracking and link statistics.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

import transport
from segment.internal import ParameterError, check_positive

from .._description import read_tentacle, resize
from .._plan import plan_path
from .._processes import stop_processes
from ._coordinator import Coordinator
from ._demo import link_statistics, record_command, start_process, wait_for_line
from ._record import RECORDER_READY
from ._trace_writer import log

#: Where a coordinator listens when it is given no endpoint.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def run_coordinator(config=None, zenoh_options: transport.ZenohOptions | None = None, *,
                    trajectory: str = "figure-eight", angles_csv=None, waypoints=None, duration_s: float = 20.0,
                    wait: int | None = None, wait_timeout_s: float = 30.0, trace_path=None, rrd_path=None,
                    setpoint_mode: str = "u_c", tentacle_name: str | None = None, resize_to: int | None = None,
                    seed: int = 0, stop: threading.Event | None = None) -> dict:
    """Drive the segments of the description ``config`` for ``duration_s`` [s] and report.

    Args:
        config: a tentacle description (default: the shipped one); ``resize_to`` segments
            (the first ones, more repeat the last).
        zenoh_options: how to reach zenoh (default: a peer listening on
            :data:`DEFAULT_ENDPOINT`); a ``router`` with ``users_file`` is the production router.
        trajectory, angles_csv, waypoints: the path (:func:`tentacle.plan_path`); a path the
            tentacle cannot reach at any scale falls back to the knob.
        wait: segments to wait for (default: all of the description's), up to
            ``wait_timeout_s`` [s].
        trace_path: append telemetry to this trace (:class:`tentacle.deploy.TraceWriter`).
        rrd_path: also record a rerun file, in a ``tentacle record`` process started here
            (its log beside it, ``rrd_path`` with the suffix ``.log``).
        setpoint_mode: ``u_c`` (MRAC on the coordinator's u_c) or ``x_d``.
        stop: set it to end the run early.

    Returns:
        ``{"segments": [...], "link": {...}}``: per-segment tracking (RMS x - x_d and
        x - x_m [deg], watchdog trips, ...) and the link statistics.

    Raises:
        ParameterError: a bad argument, named; ``zenoh.ZError``: the session cannot open.
        ValueError: fewer segments than ``wait`` came up in time.
    """
    check_positive("duration_s", duration_s)
    check_positive("wait_timeout_s", wait_timeout_s)
    options = zenoh_options or transport.ZenohOptions(listen=(DEFAULT_ENDPOINT,))
    if options.mode == "router" and not options.listen:
        raise ParameterError("zenoh_options", "zenoh_options: a router coordinator needs a listen endpoint "
                                              "(e.g. tls/0.0.0.0:7447)")
    if (options.tls_certificate is None) != (options.tls_private_key is None):
        raise ParameterError("zenoh_options", "zenoh_options: give tls_certificate and tls_private_key together")
    if rrd_path is not None and options.users_file is not None:
        raise ParameterError("rrd_path", "rrd_path starts an unauthenticated recorder; with users_file run "
                                         "`tentacle record` with the coordinator's credentials instead")
    tentacle = read_tentacle(config)
    if resize_to is not None:
        tentacle = resize(tentacle, resize_to, seed)
    plan, used, _ = plan_path(tentacle, trajectory, duration_s + 2.0, seed, angles_csv, waypoints,
                              knob_if_unreachable=True)
    if used != trajectory and angles_csv is None and waypoints is None:
        log(f"the tentacle cannot reach the {trajectory} path at any scale; driving the knob instead")
    coordinator = Coordinator(tentacle, plan, name=tentacle_name, trace_path=trace_path, mode=setpoint_mode)
    expected = len(tentacle.lengths_m) if wait is None else wait
    stop = stop or threading.Event()
    recorder = []
    rrd_log = None if rrd_path is None else Path(rrd_path).with_suffix(".log")
    with zenoh.open(options.config()) as session:
        coordinator.start(session)
        try:
            if rrd_path is not None:
                endpoint = (options.listen or (DEFAULT_ENDPOINT,))[0].replace("0.0.0.0", "127.0.0.1")
                recorder.append(start_process(record_command(endpoint, rrd_path, coordinator.name, expected), rrd_log))
            log(f"waiting for {expected} segments of {coordinator.name!r} (up to {wait_timeout_s:g} s)")
            if not coordinator.wait_for_segments(expected, wait_timeout_s, stop) and not stop.is_set():
                raise ValueError(f"only {sum(link.present for link in coordinator.links)} of {expected} segments "
                                 f"came up within {wait_timeout_s:g} s")
            if recorder and not wait_for_line(rrd_log, RECORDER_READY, wait_timeout_s, stop, recorder[0]) \
                    and not stop.is_set():
                raise ValueError(f"the rerun recorder did not receive every segment's telemetry; see {rrd_log}")
            t0 = time.monotonic()
            coordinator.run(stop, duration_s)
            skipped = f" ({coordinator.skipped_updates} skipped: woken late)" if coordinator.skipped_updates else ""
            log(f"drove {coordinator.updates} updates in {time.monotonic() - t0:.1f} s{skipped}")
        finally:
            stop_processes(recorder)
            coordinator.close()
    return {"segments": coordinator.summary(), "link": link_statistics(coordinator, [])}
