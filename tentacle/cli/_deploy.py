"""``tentacle segment``, ``tentacle coordinator``, ``tentacle demo``, ``tentacle keys`` and ``tentacle bench link``."""

from __future__ import annotations

import json
import threading

import numpy as np
import zenoh

import segment
import segment.embedded
import transport

from ._output import dump

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _zenoh_args(p, *, connect_default=None) -> None:
    g = p.add_argument_group("zenoh (the default: a peer on loopback, no credentials)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default {connect_default or 'none'})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument("--zenoh-mode", choices=transport.MODES, default=None,
                   help="peer (default), client (production segments) or router (the production coordinator)")
    g.add_argument("--user", help="zenoh user name (production: 'segment' or 'coordinator')")
    g.add_argument("--password-file", metavar="FILE", help="a file holding the user's password")
    g.add_argument("--tls-ca", metavar="PEM", help="CA certificate to verify a tls/... router with")


def _segment_config(args, connect_default):
    if (args.user is None) != (args.password_file is None):
        raise ValueError("give --user and --password-file together")
    connect = tuple(args.connect or ([connect_default] if connect_default else []))
    mode = args.zenoh_mode or ("client" if args.user else "peer")
    return transport.ZenohOptions(mode, connect, tuple(args.listen or ()), args.user, args.password_file, args.tls_ca)


def _cmd_segment(args) -> int:
    from ..deploy import parse_ids, run_segment_node

    stop = threading.Event()
    from ..deploy import stop_on_signals

    options = _segment_config(args, DEFAULT_ENDPOINT)
    with stop_on_signals(stop):
        stats = run_segment_node(args.config, parse_ids(args.ids), options, tentacle_name=args.tentacle,
                                 mode=args.setpoint_mode, watchdog_s=args.watchdog_ms * 1e-3,
                                 telemetry_hz=args.telemetry_hz, duration_s=args.duration, stats_path=args.stats,
                                 seed=args.seed, serial_port=args.serial, resize_to=args.resize,
                                 spin_s=args.spin_us * 1e-6, realtime=args.realtime, cpu=args.cpu,
                                 stop=stop)
    if args.json:
        print(dump(stats))
    return 0


def _cmd_coordinator(args) -> int:
    from ..deploy import run_coordinator, stop_on_signals

    password_file = args.password_file
    router = args.zenoh_mode == "router"
    options = transport.ZenohOptions(args.zenoh_mode or "peer", tuple(args.connect or ()),
                                     tuple(args.listen or ([] if router else [DEFAULT_ENDPOINT])), args.user,
                                     password_file, args.tls_ca, args.users, args.tls_cert, args.tls_key,
                                     acl=router and args.users is not None)
    if router and not args.listen:
        raise ValueError("a router coordinator needs --listen ENDPOINT (e.g. tls/0.0.0.0:7447)")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("give --tls-cert and --tls-key together")
    if args.rrd is not None and args.users is not None:
        raise ValueError("--rrd starts an unauthenticated recorder; with --users run `tentacle record` "
                         "with the coordinator's credentials instead")
    stop = threading.Event()
    with stop_on_signals(stop):
        report = run_coordinator(args.config, options, trajectory=args.trajectory, angles_csv=args.angles_csv,
                                 waypoints=args.waypoints, duration_s=args.duration, wait=args.wait,
                                 wait_timeout_s=args.wait_timeout, trace_path=args.trace, rrd_path=args.rrd,
                                 setpoint_mode=args.setpoint_mode, tentacle_name=args.tentacle,
                                 resize_to=args.resize, seed=args.seed, stop=stop)
    print(dump(report) if args.json else _summary_table(report))
    return 0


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

    report = run_demo(segments=args.segments, duration_s=args.duration, out=args.out, config=args.config,
                      trajectory=args.trajectory, seed=args.seed, segments_per_node=args.segments_per_node,
                      rrd=not args.no_rrd, sil=args.sil, watchdog_ms=args.watchdog_ms)
    print(dump(report) if args.json else _summary_table(report) + f"\ntrace: {report['trace']}  rrd: {report['rrd']}")
    return 128 + report["signal"] if report["interrupted"] and report["signal"] else 0


def _cmd_record(args) -> int:
    from .._description import read_tentacle
    from ..deploy import record_telemetry, stop_on_signals
    from ..deploy._trace_writer import log

    if args.expect is not None:
        segment.internal.check_positive_int("--expect", args.expect)
    tentacle = read_tentacle(args.config)
    dt = float(np.asarray(tentacle.controllers.dt_s).reshape(-1)[0])
    options = _segment_config(args, DEFAULT_ENDPOINT)
    stop = threading.Event()
    with stop_on_signals(stop), zenoh.open(options.config()) as session:
        frames = record_telemetry(session, args.tentacle or tentacle.name, dt, args.rrd, stop, args.duration,
                                  args.expect)
    log(f"recorded {frames} telemetry frames into {args.rrd}")
    return 0


def _cmd_bridge(args) -> int:
    from .._description import read_tentacle
    from ..deploy import stop_on_signals
    from ..deploy._trace_writer import log

    lines = []
    for item in args.line:
        port, sep, sid = item.rpartition("=")
        if not sep or not port or not sid.isdigit():
            raise ValueError(f"--line must be PORT=SEGMENT_ID, got {item!r}")
        lines.append(transport.SerialBridge(port, args.tentacle or read_tentacle(args.config).name, int(sid), args.baud))
    options = _segment_config(args, DEFAULT_ENDPOINT)
    stop = threading.Event()
    with stop_on_signals(stop), zenoh.open(options.config()) as session:
        log(f"bridging {len(lines)} serial lines at {args.baud:g} baud")
        counts = transport.run_bridges(lines, session, stop)
    for bridge, c in zip(lines, counts):
        log(f"segment {bridge.segment_id} on {bridge.port_path}: {c}")
    return 0


def _cmd_keys(args) -> int:
    paths = transport.write_credentials(args.out, hosts=tuple(args.host or ("localhost", "127.0.0.1")))
    print(json.dumps(paths, indent=2))
    return 0


def _cmd_bench_firmware(args) -> int:
    from ..bench import bench_firmware

    report = bench_firmware()
    print(dump(report) if args.json else json.dumps(report, indent=2))
    return 0


def _cmd_bench_link(args) -> int:
    from ..bench import bench_link

    sizes = [int(s) for s in str(args.sizes).split(",") if s.strip()]
    report = bench_link(sizes, args.duration, args.out, kill_trials=args.kill_trials)
    print(dump(report) if args.json else "\n".join(json.dumps(r) for r in report["results"]))
    return 0


def add_deploy_commands(sub, bench_which) -> None:
    seg = sub.add_parser("segment", help="run segment nodes: the 1 kHz MIT-rule loop on zenoh", allow_abbrev=False)
    seg.add_argument("--ids", default="0", help="the segments this process hosts, e.g. 0-7 (default 0)")
    seg.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    seg.add_argument("--resize", type=int, metavar="N", help="use the description resized to N segments")
    seg.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    seg.add_argument("--setpoint-mode", choices=sorted(segment.embedded.MODES), default="u_c",
                     help="u_c: MRAC on the coordinator's u_c (default); x_d: inverse dynamics on the segment")
    seg.add_argument("--watchdog-ms", type=float, default=segment.embedded.DEFAULT_WATCHDOG_S * 1e3,
                     help="safe state after this long without a valid setpoint (default 100)")
    seg.add_argument("--telemetry-hz", type=float, default=100.0, help="telemetry batches per second (default 100)")
    seg.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    seg.add_argument("--stats", metavar="JSON", help="write the node's timing and link counters here at exit")
    seg.add_argument("--serial", metavar="PORT", help="drive a valve/sensor board on this serial port "
                                                      "instead of the simulated plant")
    seg.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated plant")
    seg.add_argument("--cpu", type=int, help="pin the loop thread to this CPU (the coordinator on another)")
    seg.add_argument("--realtime", action="store_true",
                     help="run the loop thread SCHED_FIFO (needs CAP_SYS_NICE; logs what it got)")
    seg.add_argument("--spin-us", type=float, default=0.0,
                     help="busy-wait the last SPIN microseconds before each tick: on time to ~50 us instead "
                          "of ~0.5 ms (p99) on a VM, for SPIN/1000 of a core; 1000 never sleeps, which also "
                          "avoids a VM's late wake-ups of 1-10 ms (default 0)")
    seg.add_argument("--json", action="store_true", help="print the stats as JSON at exit")
    _zenoh_args(seg, connect_default=DEFAULT_ENDPOINT)
    seg.set_defaults(func=_cmd_segment)

    co = sub.add_parser("coordinator", help="drive segment nodes with inverse-dynamic setpoints at 100 Hz",
                        allow_abbrev=False)
    co.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    co.add_argument("--resize", type=int, metavar="N", help="use the description resized to N segments")
    co.add_argument("--seed", type=int, default=0)
    co.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    co.add_argument("--trajectory", choices=("figure-eight", "circle", "knob"), default="figure-eight")
    co.add_argument("--angles-csv", metavar="CSV", help="per-segment angles t,q0..q(S-1) [s, rad]")
    co.add_argument("--waypoints", metavar="CSV", help="timed tip waypoints t,x,y,z [s, m]")
    co.add_argument("--duration", type=float, default=20.0, help="seconds to drive (default 20)")
    co.add_argument("--wait", type=int, metavar="N", help="segments to wait for before driving (default: all)")
    co.add_argument("--wait-timeout", type=float, default=60.0, help="seconds to wait for them (default 60)")
    co.add_argument("--setpoint-mode", choices=sorted(segment.embedded.MODES), default="u_c")
    co.add_argument("--trace", metavar="CSV", help="append telemetry to this trace file (the fit reads it)")
    co.add_argument("--rrd", metavar="FILE", help="stream telemetry into this rerun recording (a `tentacle record` "
                                                 "process beside this one; as a peer it reaches nodes that listen "
                                                 "on an endpoint, e.g. --listen tcp/127.0.0.1:0, or any node when "
                                                 "the coordinator is the router)")
    co.add_argument("--users", metavar="FILE", help="router: user:password file; enables the access-control list")
    co.add_argument("--tls-cert", metavar="PEM", help="router: certificate for tls/... listen endpoints")
    co.add_argument("--tls-key", metavar="PEM", help="router: its private key")
    co.add_argument("--json", action="store_true")
    _zenoh_args(co)
    co.set_defaults(func=_cmd_coordinator)

    demo = sub.add_parser("demo", help="the deploy path end to end on loopback: nodes, coordinator, trace, rrd",
                          allow_abbrev=False)
    demo.add_argument("--segments", type=int, default=8, help="segments (default 8)")
    demo.add_argument("--segments-per-node", type=int,
                      help="segments one node process hosts (default: one process per CPU core; 1 = a process per "
                           "segment)")
    demo.add_argument("--duration", type=float, default=20.0, help="seconds to drive (default 20)")
    demo.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    demo.add_argument("--trajectory", choices=("figure-eight", "circle", "knob"), default="figure-eight")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", default="tentacle-out/demo", metavar="DIR", help="output directory")
    demo.add_argument("--no-rrd", action="store_true", help="do not write the rerun recording")
    demo.add_argument("--watchdog-ms", type=float, default=segment.embedded.DEFAULT_WATCHDOG_S * 1e3,
                      help="the segments' setpoint timeout (default 100)")
    demo.add_argument("--sil", action="store_true", help="firmware segments: the C core as processes on ptys, "
                                                         "behind a serial bridge (software in the loop)")
    demo.add_argument("--json", action="store_true")
    demo.set_defaults(func=_cmd_demo)

    rec = sub.add_parser("record", help="stream the segments' telemetry into a rerun recording (its own process)",
                         allow_abbrev=False)
    rec.add_argument("--rrd", required=True, metavar="FILE", help="the recording to write")
    rec.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    rec.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    rec.add_argument("--duration", type=float, help="stop after this many seconds (default: until stopped)")
    rec.add_argument("--expect", type=int, metavar="N",
                     help="log 'receiving telemetry from all N segments' once N segments' telemetry has come")
    _zenoh_args(rec, connect_default=DEFAULT_ENDPOINT)
    rec.set_defaults(func=_cmd_record)

    br = sub.add_parser("bridge", help="serial lines of firmware segments onto their zenoh keys", allow_abbrev=False)
    br.add_argument("--line", action="append", required=True, metavar="PORT=ID",
                    help="a serial port and the segment on it, repeatable (e.g. /dev/ttyUSB0=3)")
    br.add_argument("--baud", type=float, default=1_000_000, help="the line's rate (default 1000000)")
    br.add_argument("--config", metavar="TOML", help="tentacle description (for its name)")
    br.add_argument("--tentacle", help="tentacle name in the keys (default: the description's)")
    _zenoh_args(br, connect_default=DEFAULT_ENDPOINT)
    br.set_defaults(func=_cmd_bridge)

    keys = sub.add_parser("keys", help="make a CA, a router certificate and user passwords for production",
                          allow_abbrev=False)
    keys.add_argument("--out", required=True, metavar="DIR")
    keys.add_argument("--host", action="append", help="router host name or IP for its certificate, repeatable")
    keys.set_defaults(func=_cmd_keys)

    fw = bench_which.add_parser("firmware", help="firmware size on a Cortex-M4F, instructions per tick, serial link",
                                allow_abbrev=False)
    fw.add_argument("--json", action="store_true")
    fw.set_defaults(func=_cmd_bench_firmware)

    link = bench_which.add_parser("link", help="setpoint latency, loss and loop lateness over real zenoh",
                                  allow_abbrev=False)
    link.add_argument("--sizes", default="8,64", help="segments per run, comma-separated (default 8,64)")
    link.add_argument("--duration", type=float, default=60.0, help="seconds per run (default 60)")
    link.add_argument("--kill-trials", type=int, default=3, metavar="K",
                      help="SIGKILLs of a node per size, timing how soon the coordinator marks it gone (default 3)")
    link.add_argument("--out", default="tentacle-out/bench-link", metavar="DIR")
    link.add_argument("--json", action="store_true")
    link.set_defaults(func=_cmd_bench_link)

