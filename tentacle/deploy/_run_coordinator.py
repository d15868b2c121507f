"""``run_coordinator``: a coordinator's whole run, from a description to its report.

The function behind ``tentacle coordinator`` (beside :func:`tentacle.deploy.run_segment_node`):
check every argument, plan the path, open the session, wait for the segments (and the
recorder, if one is asked for), drive them, and report per-segment tracking and link
statistics. Nothing is written, and no process started, before the arguments are checked and
the path is planned; a recording is replaced only once the run drives.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import segment
import transport
from segment.internal import ParameterError, check_seed

from .._description import read_tentacle, resize
from .._description_checks import check_feedforward
from .._plan import default_balance, plan_path
from .._processes import stop_processes
from ._coordinator import Coordinator
from ._demo import (
    TRAJECTORIES,
    discard_recording,
    link_statistics,
    payload_estimate,
    start_recorder,
    stop_on_signals,
    wait_for_line,
)
from ._errors import (
    DeployError,
    check_count,
    check_output_file,
    check_run_length,
    check_seconds,
    interruptible,
)
from ._record import RECORDER_READY
from ._trace_writer import log

#: Where a coordinator listens when it is given no endpoint.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def run_coordinator(config=None, zenoh_options: transport.ZenohOptions | None = None, *,
                    trajectory: str = "figure-eight", angles_csv=None, waypoints=None, duration_s: float = 20.0,
                    wait: int | None = None, wait_timeout_s: float = 30.0, trace_path=None, rrd_path=None,
                    setpoint_mode: str = "u_c", tentacle_name: str | None = None, resize_to: int | None = None,
                    seed: int = 0, feedforward: str | None = None, stop: threading.Event | None = None) -> dict:
    """Drive the segments of the description ``config`` for ``duration_s`` [s] and report.

    Args:
        config: a tentacle description (default: the shipped one); ``resize_to`` segments
            (the first ones, more repeat the last).
        zenoh_options: how to reach zenoh (default: a peer listening on
            :data:`DEFAULT_ENDPOINT`); a ``router`` with ``users_file`` is the production router.
        trajectory, angles_csv, waypoints: the path (:func:`tentacle.plan_path`; the angle CSV
            in degrees); a path the tentacle cannot reach at any scale falls back to the knob.
        wait: segments to wait for (default: all of the description's), up to
            ``wait_timeout_s`` [s].
        trace_path: append telemetry to this trace (:class:`tentacle.deploy.TraceWriter`).
        rrd_path: also record a rerun file, in a ``tentacle record`` process started here
            (its log beside it: ``<rrd_path>.log``, appended to). The file is replaced only
            once the run drives: a run refused before (segments missing, a role mismatch)
            leaves it as it was.
        setpoint_mode: ``u_c`` (MRAC on the coordinator's u_c) or ``x_d``; a segment that
            runs the other fails the run when it is found.
        feedforward: how u_c is planned (:data:`tentacle.FEEDFORWARDS`; default: the
            description's): ``eq9-10`` live on a mirror of each segment's reference model,
            ``inverse``, the whole tentacle's inverse dynamics planned once as ``tentacle sim``
            plans it (u_c mode only; an open-loop law: run it with the description's gamma 0),
            or ``two-channel``, eq. 9-10's u_c and the rest of the inverse dynamics as u_ff on
            the setpoint's second channel (:func:`tentacle.plan_channels`; u_c mode only).

    Before driving, each segment found is given its law of the description (gamma and the
    adaptive gains, :meth:`Coordinator.write_laws`): a segment that refuses it fails the run.
        stop: set it to end the run early; SIGINT and SIGTERM set it once the path is
            planned (before, they end the planning at once).

    Returns:
        ``{"segments": [...], "link": {...}, "interrupted": bool, "signal": int | None}``:
        per-segment tracking (RMS x - x_d and x - x_m [deg], watchdog trips, ...) and the
        link statistics.

    Raises:
        ParameterError: a bad argument, named; ``zenoh.ZError``: the session cannot open.
        DeployError: fewer segments than ``wait`` came up in time, one's role differs, or one
            refused its law.
    """
    options = (zenoh_options or transport.ZenohOptions(listen=(DEFAULT_ENDPOINT,))).check()
    if options.mode == "router" and not options.listen:
        raise ParameterError("zenoh_options", "zenoh_options: a router coordinator needs a listen endpoint "
                                              "(e.g. tls/0.0.0.0:7447)")
    if rrd_path is not None and options.users_file is not None:
        raise ParameterError("rrd_path", "rrd_path starts an unauthenticated recorder; with users_file run "
                                         "`tentacle record` with the coordinator's credentials instead")
    if setpoint_mode not in segment.embedded.MODES:
        raise ParameterError("setpoint_mode", f"setpoint_mode must be one of {sorted(segment.embedded.MODES)}, "
                                              f"got {setpoint_mode!r}")
    seed = check_seed(seed)
    wait_timeout_s = check_seconds(wait_timeout_s, "wait_timeout_s", 0.01)
    if resize_to is not None:
        resize_to = check_count(resize_to, "resize_to")
    for name, path in (("trace_path", trace_path), ("rrd_path", rrd_path)):
        if path is not None:
            check_output_file(path, name)
    if rrd_path is not None and Path(rrd_path).resolve() == (None if trace_path is None else Path(trace_path).resolve()):
        raise ParameterError("rrd_path", "rrd_path and trace_path name the same file")
    tentacle = read_tentacle(config)
    if resize_to is not None:
        tentacle = resize(tentacle, resize_to, seed)
    n_segments = len(tentacle.lengths_m)
    check_feedforward(tentacle.feedforward if feedforward is None else feedforward, setpoint_mode)
    duration_s = check_run_length(duration_s, n_segments)
    expected = n_segments if wait is None else check_count(wait, "wait", n_segments,
                                                           f" (the description has {n_segments} segments)")
    if tentacle_name is not None:
        transport.coordinator_key(tentacle_name)  # a name the keys can hold
    if angles_csv is None and waypoints is None and trajectory not in TRAJECTORIES:
        raise ParameterError("trajectory", f"trajectory must be one of {', '.join(TRAJECTORIES)}, got {trajectory!r}")
    stop = stop or threading.Event()
    planned = interruptible(plan_path, tentacle, trajectory, duration_s + 2.0, seed, angles_csv, waypoints,
                            knob_if_unreachable=True, stop=stop,
                            balance=default_balance(tentacle.feedforward if feedforward is None else feedforward))
    if planned is None:
        return {"segments": [], "link": {}, "interrupted": True, "signal": getattr(stop, "signum", None)}
    plan, used, _ = planned
    if used != trajectory and angles_csv is None and waypoints is None:
        log(f"the tentacle cannot reach the {trajectory} path at any scale; driving the knob instead")
    coordinator = Coordinator(tentacle, plan, name=tentacle_name, trace_path=trace_path, mode=setpoint_mode,
                              feedforward=feedforward)
    recorder = []
    drove = False
    with stop_on_signals(stop), options.open() as session:
        coordinator.start(session)
        try:
            if rrd_path is not None:
                endpoint = (options.listen or (DEFAULT_ENDPOINT,))[0].replace("0.0.0.0", "127.0.0.1")
                proc, rrd_log, offset = start_recorder(endpoint, rrd_path, coordinator.name, expected)
                recorder.append(proc)
            log(f"waiting for {expected} segments of {coordinator.name!r} (up to {wait_timeout_s:g} s)")
            if not coordinator.wait_for_segments(expected, wait_timeout_s, stop) and not stop.is_set():
                raise DeployError(f"only {sum(link.present for link in coordinator.links)} of {expected} segments "
                                  f"came up within {wait_timeout_s:g} s ({coordinator.discovery()})")
            if not stop.is_set():
                coordinator.write_laws()  # each segment's law of the description, acknowledged
            if recorder and not wait_for_line(rrd_log, RECORDER_READY, wait_timeout_s, stop, recorder[0], offset) \
                    and not stop.is_set():
                raise DeployError(f"the rerun recorder did not receive every segment's telemetry; see {rrd_log}")
            if not stop.is_set():
                drove = True
                t0 = time.monotonic()
                coordinator.run(stop, duration_s)
                skipped = f" ({coordinator.skipped_updates} skipped: woken late)" if coordinator.skipped_updates else ""
                log(f"drove {coordinator.updates} updates in {time.monotonic() - t0:.1f} s{skipped}")
        finally:
            if recorder and not drove:
                discard_recording(recorder, rrd_path)
            stop_processes(recorder)
            coordinator.close()
    return {"segments": coordinator.summary(), "link": link_statistics(coordinator, []),
            "payload_estimate_kg": payload_estimate(coordinator),
            "interrupted": stop.is_set(), "signal": getattr(stop, "signum", None)}
