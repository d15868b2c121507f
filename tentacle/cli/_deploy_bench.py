"""``tentacle bench firmware``, ``bench link`` and ``bench chaos``: the deploy path's benchmarks.

Their arguments are checked here, or by the library function before it starts anything, as the
deploy commands' are (:mod:`tentacle.cli._deploy`).
"""

from __future__ import annotations

import json
import threading

import segment
import segment.embedded
from segment.internal import ParameterError

from ._common import int_list
from ._deploy import _flags, _interrupted_status, _number, watchdog_help
from ._output import dump


def _cmd_bench_firmware(args) -> int:
    from ..bench import bench_firmware

    report = bench_firmware()
    print(dump(report) if args.json else json.dumps(report, indent=2))
    return 0


def _cmd_bench_link(args) -> int:
    from ..bench import bench_link
    from ..deploy import check_output_dir, check_run_length

    sizes = int_list("--sizes", str(args.sizes))
    for n in sizes:
        if n > 0xFFFF:
            raise ParameterError("--sizes", f"--sizes entries must be at most 65535 segments, got {n}")
    # a second at least: the figures are rates and percentiles over the run
    _number("--duration", args.duration, 1.0)
    check_run_length(args.duration, max(sizes), "--duration")
    if args.kill_trials < 0:
        raise ParameterError("--kill-trials", f"--kill-trials must be an integer >= 0, got {args.kill_trials}")
    if args.watchdog_trials is not None and args.watchdog_trials < 0:
        raise ParameterError("--watchdog-trials", f"--watchdog-trials must be an integer >= 0, got "
                                                  f"{args.watchdog_trials}")
    check_output_dir(args.out, "--out")
    report = bench_link(sizes, args.duration, args.out, kill_trials=args.kill_trials,
                        watchdog_trials=args.watchdog_trials)
    print(dump(report) if args.json else "\n".join(json.dumps(r) for r in report["results"]))
    return 0


def _cmd_bench_chaos(args) -> int:
    from ..bench import bench_chaos

    _number("--duration", args.duration, 1.0, 86_400.0)
    _number("--corrupt-fraction", args.corrupt_fraction, 0.0, 1.0, low_open=True)
    _number("--watchdog-ms", args.watchdog_ms)  # the range is the library's (check_watchdog_ms)
    _number("--quiet-s", args.quiet_s, 0.0, 300.0)
    _number("--drop-s", args.drop_s, 0.01, 600.0)
    _number("--corrupt-s", args.corrupt_s, 0.01, 600.0)
    stop = threading.Event()
    with _flags():
        report = bench_chaos(args.duration, args.out, seed=args.seed, watchdog_ms=args.watchdog_ms,
                             corrupt_fraction=args.corrupt_fraction, quiet_s=(args.quiet_s, 2.0 * args.quiet_s),
                             drop_s=args.drop_s, corrupt_s=args.corrupt_s, stop=stop)
    print(dump(report if args.json else {k: report[k] for k in _CHAOS_HEADLINE}))
    return _interrupted_status(stop) or 0


#: What ``bench chaos`` prints without ``--json``.
_CHAOS_HEADLINE = ("ran_s", "faults", "safe_state", "stop_resume", "setpoints", "telemetry", "trace", "corruption",
                   "spurious_trips", "left_behind", "unexpected_exits", "within_bound")


def add_deploy_bench_commands(bench_which) -> None:
    """``bench firmware``, ``bench link`` and ``bench chaos`` under ``tentacle bench``."""
    fw = bench_which.add_parser("firmware", help="firmware size on a Cortex-M4F, the tick's cost on the ARM build "
                                                 "(QEMU) and on the host (callgrind), serial link",
                                allow_abbrev=False)
    fw.add_argument("--json", action="store_true")
    fw.set_defaults(func=_cmd_bench_firmware)

    link = bench_which.add_parser("link", help="setpoint latency, loss and loop lateness over real zenoh",
                                  allow_abbrev=False)
    link.add_argument("--sizes", default="8,64", help="segments per run, comma-separated (default 8,64)")
    link.add_argument("--duration", type=float, default=60.0, help="seconds per run, at least 1 (default 60)")
    link.add_argument("--kill-trials", type=int, default=3, metavar="K",
                      help="SIGKILLs of a node per size, timing how soon the coordinator marks it gone (default 3)")
    link.add_argument("--watchdog-trials", type=int, metavar="T",
                      help="watchdog trips per size timed in wall time, quiet and beside 2 CPU hogs (default: K)")
    link.add_argument("--out", default="tentacle-out/bench-link", metavar="DIR")
    link.add_argument("--json", action="store_true")
    link.set_defaults(func=_cmd_bench_link)

    chaos = bench_which.add_parser("chaos", help="8 segments on 4 node processes under a seeded schedule of faults",
                                   allow_abbrev=False)
    chaos.add_argument("--duration", type=float, default=600.0,
                       help="seconds of faults after the demo is up (default 600; the first round of every kind "
                            "always completes)")
    chaos.add_argument("--seed", type=int, default=0, help="seed of the schedule and the corruption, 0..2^32-1")
    chaos.add_argument("--watchdog-ms", type=float, default=segment.embedded.DEFAULT_WATCHDOG_S * 1e3,
                       help=watchdog_help())
    chaos.add_argument("--corrupt-fraction", type=float, default=0.05,
                       help="fraction of the setpoint and telemetry frames corrupted on a link, in (0, 1] "
                            "(default 0.05)")
    chaos.add_argument("--quiet-s", type=float, default=2.0, metavar="S",
                       help="quiet time between two faults: drawn from S..2S seconds (default 2)")
    chaos.add_argument("--drop-s", type=float, default=2.0, metavar="S",
                       help="how long a dropped link stays down [s] (default 2)")
    chaos.add_argument("--corrupt-s", type=float, default=5.0, metavar="S",
                       help="how long frames are corrupted on a link [s] (default 5)")
    chaos.add_argument("--out", default="tentacle-out/bench-chaos", metavar="DIR",
                       help="logs, node stats and the coordinators' trace (default tentacle-out/bench-chaos)")
    chaos.add_argument("--json", action="store_true")
    chaos.set_defaults(func=_cmd_bench_chaos)
