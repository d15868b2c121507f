"""``tentacle segment``, ``coordinator``, ``demo``, ``record``, ``bridge`` and ``keys``.

Every argument is checked here, or by the library function before it touches anything, so
that a bad value ends the command with one line, ``tentacle: error: ...`` naming the flag and
the value, and exit status 2, before any output is touched or any process started (argparse's
own complaints, ``--seed x``, take the same form: :func:`tentacle.cli.build_parser`).
"""

from __future__ import annotations

import contextlib
import json
import math
import threading

import numpy as np

import segment
import segment.embedded
import transport
from segment.internal import ParameterError

from ._output import dump

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: The flag that gives each library parameter these commands pass on, where its name is not
#: in :data:`tentacle.cli._common.PARAMETER_FLAGS` (same units).
_FLAGS = {
    "watchdog_ms": "--watchdog-ms", "wait_timeout_s": "--wait-timeout", "resize_to": "--resize", "seed": "--seed",
    "trace_path": "--trace", "rrd_path": "--rrd", "stats_path": "--stats", "wait": "--wait", "out": "--out",
    "setpoint_mode": "--setpoint-mode", "mode": "--setpoint-mode", "trajectory": "--trajectory",
}


@contextlib.contextmanager
def _flags():
    """A library :class:`segment.ParameterError` re-raised naming the command's flag."""
    try:
        yield
    except ParameterError as exc:
        flag = _FLAGS.get(exc.parameter)
        message = str(exc)
        if flag is None or not message.startswith(exc.parameter):
            raise
        raise ParameterError(flag, flag + message[len(exc.parameter):]) from None


def _number(flag: str, value, low: float | None = None, high: float | None = None, *, low_open: bool = False) -> float:
    """``value`` finite and in its range, else a one-line error naming ``flag`` and the value."""
    if value is None or not math.isfinite(value) or (low is not None and (value <= low if low_open else value < low)) \
            or (high is not None and value > high):
        span = ("" if low is None else f"{'>' if low_open else '>='} {low:g}") + \
               ("" if high is None else f"{' and ' if low is not None else ''}<= {high:g}")
        raise ParameterError(flag, f"{flag} must be a finite number{' ' + span if span else ''}, got {value!r}")
    return float(value)


def _zenoh_args(p, *, connect_default=None) -> None:
    g = p.add_argument_group("zenoh (the default: a peer on loopback, no credentials)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default {connect_default or 'none'})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument("--zenoh-mode", choices=transport.MODES, default=None,
                   help="peer (default), client (production segments) or router (the production coordinator)")
    g.add_argument("--user", help="zenoh user name (production: a segment node's segment-<ids>, as `tentacle keys` "
                                  "made it, covering its --ids; or 'coordinator')")
    g.add_argument("--password-file", metavar="FILE", help="a file holding the user's password (not readable by "
                                                           "every user: mode 600)")
    g.add_argument("--tls-ca", metavar="PEM", help="CA certificate to verify a tls/... router with")


def _segment_config(args, connect_default) -> transport.ZenohOptions:
    if (args.user is None) != (args.password_file is None):
        raise ValueError("give --user and --password-file together")
    connect = tuple(args.connect or ([connect_default] if connect_default else []))
    mode = args.zenoh_mode or ("client" if args.user else "peer")
    return transport.ZenohOptions(mode, connect, tuple(args.listen or ()), args.user, args.password_file,
                                  args.tls_ca).check()


def _interrupted_status(stop) -> int | None:
    """128 + the signal that ended the run early (as a shell reports it), if one did."""
    signum = getattr(stop, "signum", None)
    return 128 + signum if stop.is_set() and signum else None


def _cmd_segment(args) -> int:
    from ..deploy import parse_ids, run_segment_node

    _number("--watchdog-ms", args.watchdog_ms)  # the range is the library's (check_watchdog_ms)
    _number("--telemetry-hz", args.telemetry_hz, 0.0, 1000.0, low_open=True)
    _number("--spin-us", args.spin_us, 0.0, 1000.0)
    if args.duration is not None:
        _number("--duration", args.duration, 0.0, low_open=True)
    if args.cpu is not None and args.cpu < 0:
        raise ParameterError("--cpu", f"--cpu must be a CPU number >= 0, got {args.cpu}")
    ids = parse_ids(args.ids)
    options = _segment_config(args, DEFAULT_ENDPOINT)
    stop = threading.Event()
    with _flags():
        stats = run_segment_node(args.config, ids, options, tentacle_name=args.tentacle, mode=args.setpoint_mode,
                                 watchdog_s=args.watchdog_ms * 1e-3, telemetry_hz=args.telemetry_hz,
                                 duration_s=args.duration, stats_path=args.stats, seed=args.seed,
                                 serial_port=args.serial, resize_to=args.resize, spin_s=args.spin_us * 1e-6,
                                 realtime=args.realtime, cpu=args.cpu, stop=stop)
    if args.json:
        print(dump(stats))
    return 0  # a node asked to stop (SIGTERM, Ctrl-C) has done what it should


def _untracked(report) -> None:
    """A run whose report has a segment without tracking errors fails (after its report)."""
    rows = [row for row in report["segments"] if not (np.isfinite(row["rms_deg"]) and np.isfinite(row["model_rms_deg"]))]
    if rows:
        from ..deploy import DeployError

        trips = sum(row["watchdog_trips"] for row in rows)
        raise DeployError(f"segment{'s' if len(rows) > 1 else ''} {', '.join(str(r['segment']) for r in rows)} "
                          "never tracked the plan (no sample scored: it stayed in its safe state"
                          + (f", {trips} watchdog trips" if trips else "") + "); see the segments' logs")


def _cmd_coordinator(args) -> int:
    from ..deploy import run_coordinator

    router = args.zenoh_mode == "router"
    if router and not args.listen:
        raise ValueError("a router coordinator needs --listen ENDPOINT (e.g. tls/0.0.0.0:7447)")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("give --tls-cert and --tls-key together")
    if (args.user is None) != (args.password_file is None):
        raise ValueError("give --user and --password-file together")
    if args.rrd is not None and args.users is not None:
        raise ValueError("--rrd starts an unauthenticated recorder; with --users run `tentacle record` "
                         "with the coordinator's credentials instead")
    if args.angles_csv is not None and args.waypoints is not None:
        raise ValueError("give --angles-csv or --waypoints, not both")
    _number("--duration", args.duration, 0.0, low_open=True)
    _number("--wait-timeout", args.wait_timeout, 0.0, low_open=True)
    options = transport.ZenohOptions(args.zenoh_mode or "peer", tuple(args.connect or ()),
                                     tuple(args.listen or ([] if router else [DEFAULT_ENDPOINT])), args.user,
                                     args.password_file, args.tls_ca, args.users, args.tls_cert, args.tls_key,
                                     acl=router and args.users is not None).check()
    stop = threading.Event()
    with _flags():
        report = run_coordinator(args.config, options, trajectory=args.trajectory, angles_csv=args.angles_csv,
                                 waypoints=args.waypoints, duration_s=args.duration, wait=args.wait,
                                 wait_timeout_s=args.wait_timeout, trace_path=args.trace, rrd_path=args.rrd,
                                 setpoint_mode=args.setpoint_mode, tentacle_name=args.tentacle,
                                 resize_to=args.resize, seed=args.seed, feedforward=args.feedforward, stop=stop)
    print(dump(report) if args.json else _summary_table(report))
    status = _interrupted_status(stop)
    if status is None:
        _untracked(report)
    return status or 0


def _summary_table(report) -> str:
    lines = ["segment  rms x-x_d [deg]  rms x-x_m [deg]  watchdog trips  setpoints  telemetry lost"]
    for row in report["segments"]:
        lines.append(f"{row['segment']:>7}  {row['rms_deg']:>15.2f}  {row['model_rms_deg']:>15.2f}  "
                     f"{row['watchdog_trips']:>14}  {row['setpoints_sent']:>9}  {row['telemetry_lost']:>14}")
    link = report["link"]
    lines.append("link: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in link.items()))
    return "\n".join(lines)


def _cmd_demo(args) -> int:
    from ..deploy import run_demo

    stop = threading.Event()
    with _flags():
        report = run_demo(segments=args.segments, duration_s=args.duration, out=args.out, config=args.config,
                          trajectory=args.trajectory, seed=args.seed, segments_per_node=args.segments_per_node,
                          rrd=not args.no_rrd, sil=args.sil or False, watchdog_ms=args.watchdog_ms,
                          stop=stop, feedforward=args.feedforward)
    print(dump(report) if args.json else _summary_table(report) + f"\ntrace: {report['trace']}  rrd: {report['rrd']}")
    status = _interrupted_status(stop)
    if status is None:
        _untracked(report)
    return status or 0


def _cmd_record(args) -> int:
    from .._description import read_tentacle
    from ..deploy import check_output_file, record_telemetry, stop_on_signals
    from ..deploy._trace_writer import log

    if args.expect is not None:
        segment.internal.check_positive_int("--expect", args.expect)
    if args.duration is not None:
        _number("--duration", args.duration, 0.0, low_open=True)
    check_output_file(args.rrd, "--rrd")
    options = _segment_config(args, DEFAULT_ENDPOINT)
    tentacle = read_tentacle(args.config)
    name = args.tentacle or tentacle.name
    transport.all_segments(name, "telemetry")  # a name the keys can hold
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    stop = threading.Event()
    with stop_on_signals(stop), options.open() as session:
        frames = record_telemetry(session, name, dt, args.rrd, stop, args.duration, args.expect)
    log(f"recorded {frames} telemetry frames into {args.rrd}" if frames else
        f"received no telemetry; {args.rrd} left as it was")
    return 0


def _cmd_bridge(args) -> int:
    from .._description import read_tentacle
    from ..deploy import stop_on_signals
    from ..deploy._trace_writer import log

    _number("--baud", args.baud, 0.0, low_open=True)
    name = args.tentacle or read_tentacle(args.config).name
    transport.all_segments(name, "alive")  # a name the keys can hold
    lines, ports, ids = [], {}, {}
    for item in args.line:
        port, sep, sid = item.rpartition("=")
        if not sep or not port or not sid.isdigit() or int(sid) > 0xFFFF:
            raise ValueError(f"--line must be PORT=SEGMENT_ID (an id in 0..65535), got {item!r}")
        if port in ports:
            raise ValueError(f"--line {item}: port {port} is given twice (also for segment {ports[port]})")
        if int(sid) in ids:
            raise ValueError(f"--line {item}: segment {sid} is given twice (also on {ids[int(sid)]}); one line a segment")
        ports[port], ids[int(sid)] = int(sid), port
        lines.append((port, int(sid)))
    if args.user is not None:  # the router would drop every frame of a line the user does not cover
        try:
            transport.check_segment_user(args.user, list(ids))
        except ValueError as exc:
            raise ValueError(f"--line: {exc}") from None
    for port, _ in lines:
        transport.check_serial_port(port)
    options = _segment_config(args, DEFAULT_ENDPOINT)
    bridges = [transport.SerialBridge(port, name, sid, args.baud) for port, sid in lines]
    stop = threading.Event()
    with stop_on_signals(stop), options.open() as session:
        log(f"bridging {len(bridges)} serial lines at {args.baud:g} baud")
        counts = transport.run_bridges(bridges, session, stop)
    for bridge, c in zip(bridges, counts):
        log(f"segment {bridge.segment_id} on {bridge.port_path}: {c}")
    return 0


def _cmd_keys(args) -> int:
    hosts = tuple(args.host or ("localhost", "127.0.0.1"))
    for host in hosts:
        if not host.strip() or any(c.isspace() or c in "/\\" for c in host):
            raise ValueError(f"--host must be a host name or an IP address, got {host!r}")
    if args.segments is not None and args.node:
        raise ValueError("give --segments N (a user per segment) or --node IDS (a user per node), not both")
    if args.segments is not None and not 1 <= args.segments <= 0x10000:
        raise ParameterError("--segments", f"--segments must be an integer in 1..65536, got {args.segments}")
    nodes = None
    if args.node:
        from ..deploy import parse_ids

        nodes = []
        for text in args.node:
            try:
                nodes.append(parse_ids(text))
            except ParameterError as exc:
                raise ParameterError("--node", "--node" + str(exc)[len("ids"):]) from None
    segments = args.segments
    if segments is None and nodes is None and not args.rotate:
        from .._description import read_tentacle

        segments = len(read_tentacle(args.config).lengths_m)  # a user per segment of the description
    paths = transport.write_credentials(args.out, hosts=hosts, segments=segments, nodes=nodes, force=args.force,
                                        rotate=tuple(args.rotate or ()))
    print(json.dumps(paths, indent=2))
    return 0


def watchdog_help() -> str:
    """The ``--watchdog-ms`` help of every command that has the flag."""
    from ..deploy._errors import MAX_WATCHDOG_MS, MIN_WATCHDOG_MS

    return (f"safe state (valves at 50 %%, theta frozen) this long after the last valid setpoint, on the "
            f"wall clock [ms], {MIN_WATCHDOG_MS:g}..{MAX_WATCHDOG_MS:g} (default "
            f"{segment.embedded.DEFAULT_WATCHDOG_S * 1e3:g})")


def add_deploy_commands(sub) -> None:
    """The deploy commands (the deploy benchmarks are :mod:`tentacle.cli._deploy_bench`'s)."""
    from .._description_checks import FEEDFORWARDS

    watchdog_help_text = watchdog_help()
    seg = sub.add_parser("segment", help="run segment nodes: the 1 kHz MIT-rule loop on zenoh", allow_abbrev=False)
    seg.add_argument("--ids", default="0", help="the segments this process hosts, e.g. 0-7 or 0,2,4 (ascending "
                                                "ranges, each id once; default 0)")
    seg.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    seg.add_argument("--resize", type=int, metavar="N", help="use the description resized to N segments")
    seg.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    seg.add_argument("--setpoint-mode", choices=sorted(segment.embedded.MODES), default="u_c",
                     help="u_c: MRAC on the coordinator's u_c (default); x_d: inverse dynamics on the segment "
                          "(the coordinator must send the same)")
    seg.add_argument("--watchdog-ms", type=float, default=segment.embedded.DEFAULT_WATCHDOG_S * 1e3, help=watchdog_help_text)
    seg.add_argument("--telemetry-hz", type=float, default=100.0,
                     help="telemetry batches per second, up to 1000 (default 100)")
    seg.add_argument("--duration", type=float, help="stop after this many seconds of ticks (default: run until stopped)")
    seg.add_argument("--stats", metavar="JSON", help="write the node's timing and link counters here at exit "
                                                     "(replaced atomically)")
    seg.add_argument("--serial", metavar="PORT", help="drive a valve/sensor board on this serial port "
                                                      "instead of the simulated plant")
    seg.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated plant, 0..2^32-1")
    seg.add_argument("--cpu", type=int, help="pin the loop thread to this CPU (the coordinator on another)")
    seg.add_argument("--realtime", action="store_true",
                     help="run the loop thread SCHED_FIFO (needs CAP_SYS_NICE; logs what it got)")
    seg.add_argument("--spin-us", type=float, default=0.0,
                     help="busy-wait the last SPIN microseconds before each tick, 0..1000: on time to ~50 us instead "
                          "of ~0.5 ms (p99) on a VM, for SPIN/1000 of a core; 1000 never sleeps, which also "
                          "avoids a VM's late wake-ups of 1-10 ms (default 0)")
    seg.add_argument("--json", action="store_true", help="print the stats as JSON at exit")
    _zenoh_args(seg, connect_default=DEFAULT_ENDPOINT)
    seg.set_defaults(func=_cmd_segment)

    co = sub.add_parser("coordinator", help="drive segment nodes with inverse-dynamic setpoints at 100 Hz",
                        allow_abbrev=False)
    co.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    co.add_argument("--resize", type=int, metavar="N", help="use the description resized to N segments")
    co.add_argument("--seed", type=int, default=0, help="seed of the resize and the knob trajectory, 0..2^32-1")
    co.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    co.add_argument("--trajectory", choices=("figure-eight", "circle", "knob"), default="figure-eight")
    co.add_argument("--angles-csv", metavar="CSV", help="per-segment angles: a header t,s0,s1,... and rows of "
                                                        "t [s] and one angle per segment [deg]")
    co.add_argument("--waypoints", metavar="CSV", help="timed tip waypoints t,x,y,z [s, m]")
    co.add_argument("--duration", type=float, default=20.0, help="seconds to drive (default 20)")
    co.add_argument("--wait", type=int, metavar="N", help="segments to wait for before driving (default: all)")
    co.add_argument("--wait-timeout", type=float, default=60.0, help="seconds to wait for them (default 60)")
    co.add_argument("--setpoint-mode", choices=sorted(segment.embedded.MODES), default="u_c",
                    help="what the setpoints carry (default u_c); a segment that runs the other is named when found")
    co.add_argument("--feedforward", choices=FEEDFORWARDS,
                    help="how u_c is planned: the paper's eq. 9-10 per segment, live; the whole tentacle's inverse "
                         "dynamics planned as `tentacle sim` plans it (u_c mode; an open-loop law, for gamma 0); or "
                         "two-channel, eq. 9-10's u_c plus the rest of the inverse dynamics as u_ff on the "
                         "setpoint's second channel (u_c mode); default: the description's")
    co.add_argument("--trace", metavar="CSV", help="append telemetry to this trace file (the fit reads it)")
    co.add_argument("--rrd", metavar="FILE", help="stream telemetry into this rerun recording (a `tentacle record` "
                                                 "process beside this one, logging to FILE.log; FILE is replaced "
                                                 "only once the run drives; as a peer it reaches nodes that listen "
                                                 "on an endpoint, e.g. --listen tcp/127.0.0.1:0, or any node when "
                                                 "the coordinator is the router)")
    co.add_argument("--users", metavar="FILE", help="router: user:password file (mode 600); enables the "
                                                   "access-control list")
    co.add_argument("--tls-cert", metavar="PEM", help="router: certificate for tls/... listen endpoints")
    co.add_argument("--tls-key", metavar="PEM", help="router: its private key (mode 600)")
    co.add_argument("--json", action="store_true")
    _zenoh_args(co)
    co.set_defaults(func=_cmd_coordinator)

    demo = sub.add_parser("demo", help="the deploy path end to end on loopback: nodes, coordinator, trace, rrd",
                          allow_abbrev=False)
    demo.add_argument("--segments", type=int,
                      help="segments: the description resized to N (default: the description's, 8 for the shipped "
                           "tentacle8)")
    demo.add_argument("--segments-per-node", type=int,
                      help="segments one node process hosts (default: one process per CPU core; 1 = a process per "
                           "segment)")
    demo.add_argument("--duration", type=float, default=20.0, help="seconds to drive (default 20)")
    demo.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    demo.add_argument("--trajectory", choices=("figure-eight", "circle", "knob"), default="figure-eight")
    demo.add_argument("--feedforward", choices=FEEDFORWARDS,
                      help="how the coordinator plans (default: the description's); two-channel sends u_ff")
    demo.add_argument("--seed", type=int, default=0, help="seed of the resize and the knob trajectory, 0..2^32-1")
    demo.add_argument("--out", default="tentacle-out/demo", metavar="DIR",
                      help="output directory: trace.csv, demo.rrd, summary.json, the children's logs and stats "
                           "(default tentacle-out/demo)")
    demo.add_argument("--no-rrd", action="store_true", help="do not write the rerun recording")
    demo.add_argument("--watchdog-ms", type=float, default=segment.embedded.DEFAULT_WATCHDOG_S * 1e3,
                      help=watchdog_help_text)
    demo.add_argument("--sil", nargs="?", const="host", choices=("host", "qemu"), metavar="{host,qemu}",
                      help="firmware segments behind a serial bridge (software in the loop): host (the default "
                           "with --sil alone), the C core as processes on ptys; qemu, its Cortex-M4F image on one "
                           "emulated STM32F405 board per segment (needs qemu-system-arm and gcc-arm-none-eabi)")
    demo.add_argument("--json", action="store_true")
    demo.set_defaults(func=_cmd_demo)

    rec = sub.add_parser("record", help="stream the segments' telemetry into a rerun recording (its own process)",
                         allow_abbrev=False)
    rec.add_argument("--rrd", required=True, metavar="FILE",
                     help="the recording to write (made with the first telemetry: a recorder that receives none "
                          "leaves FILE as it was)")
    rec.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    rec.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    rec.add_argument("--duration", type=float, help="stop after this many seconds (default: until stopped)")
    rec.add_argument("--expect", type=int, metavar="N",
                     help="log 'receiving telemetry from all N segments' once N segments' telemetry has come")
    _zenoh_args(rec, connect_default=DEFAULT_ENDPOINT)
    rec.set_defaults(func=_cmd_record)

    br = sub.add_parser("bridge", help="serial lines of firmware segments onto their zenoh keys",
                        allow_abbrev=False)
    br.add_argument("--line", action="append", required=True, metavar="PORT=ID",
                    help="a serial port and the segment on it, repeatable, one line a segment (e.g. /dev/ttyUSB0=3)")
    br.add_argument("--baud", type=float, default=1_000_000, help="the line's rate (default 1000000)")
    br.add_argument("--config", metavar="TOML", help="tentacle description (for its name)")
    br.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    _zenoh_args(br, connect_default=DEFAULT_ENDPOINT)
    br.set_defaults(func=_cmd_bridge)

    keys = sub.add_parser("keys", help="make a CA, a router certificate and user passwords for production",
                          allow_abbrev=False)
    keys.add_argument("--out", required=True, metavar="DIR")
    keys.add_argument("--host", action="append", help="router host name or IP for its certificate, repeatable")
    keys.add_argument("--force", action="store_true",
                      help="replace a credential set already in DIR with a new one (a new CA: every segment needs "
                           "the new CA and passwords)")
    keys.add_argument("--rotate", action="append", choices=transport.ROTATIONS,
                      help="renew part of the set in DIR under its CA: router (a new router key and certificate; "
                           "the segments keep trusting it) or passwords (new passwords for every user of DIR's "
                           "users.txt, or for those --segments or --node name); repeatable")
    keys.add_argument("--segments", type=int, metavar="N",
                      help="a user per segment, segment-0 .. segment-<N-1>, each allowed its own keys alone (default: "
                           "the description's segments)")
    keys.add_argument("--node", action="append", metavar="IDS",
                      help="a user per node process instead, for the segments it hosts (as its --ids: 0-3 makes "
                           "segment-0-3); repeatable, no id in two")
    keys.add_argument("--config", metavar="TOML", help="tentacle description whose segment count is the default "
                                                       "(default: the shipped tentacle8)")
    keys.set_defaults(func=_cmd_keys)
