"""``tentacle sim`` (the tentacle), ``tentacle view`` and ``tentacle bench tentacle``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import sims
from segment import LAWS

from .._plan import BALANCES
from ._common import (
    INTERRUPT_NOTE,
    check_distinct_paths,
    check_finite,
    choice_list,
    in_main_thread,
    int_list,
    interruptible,
    output_dir,
    output_file,
    progress_bar,
    split_list,
    table,
)
from ._output import dump

#: ``--segments`` of ``sim`` and ``bench tentacle``: the description resized (:func:`tentacle.resize`).
SEGMENTS_HELP = "use N segments (the first N; more repeat the last)"


def add_tentacle_sim_args(p) -> None:
    p.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped 8-segment one)")
    p.add_argument("--segments", type=int, metavar="N", help=SEGMENTS_HELP)
    p.add_argument("--batch", type=int, metavar="B",
                   help="B tentacles with fabrication variance per segment (Monte Carlo; default 1)")
    p.add_argument("--coupling", choices=("full", "gravity", "none", "distributed"),
                   help="the simulated plant: full Lagrangian model (default), gravity moment only, independent "
                        "segments, or the full model with each segment's mass along its arc")
    p.add_argument("--feedforward", choices=("eq9-10", "inverse", "two-channel"),
                   help="how the coordinator plans u_c: the paper's eq. 9-10 per segment, the whole tentacle's "
                        "inverse dynamics (an open-loop law: compare the open-loop row), or both on two channels "
                        "(eq. 9-10's u_c and the inverse's remainder past the reference model); default: the "
                        "description's")
    p.add_argument("--law", choices=LAWS,
                   help="every segment's adaptive law, with its default gains (segment.LAWS; default: the "
                        "description's, the paper's MIT rule unless it says otherwise)")
    p.add_argument("--balance", choices=BALANCES,
                   help="how a tip path's poses are chosen among those that reach each goal: off the ranges' "
                        "edges and the duty room (duty), off the ranges' edges (range), or as IK finds them "
                        "(none); default: duty with the two-channel feedforward, else none")
    p.add_argument("--payload-gain", type=float, metavar="PER_S",
                   help="the coordinator's tip-payload estimate, which corrects the two-channel plan from the "
                        "segments' tracking errors, gamma_p [1/s] (0: off; default: the description's "
                        "payload_gain_per_s)")
    p.add_argument("--trajectory", choices=("figure-eight", "circle", "knob"),
                   help="tip path (figure-eight, circle) or random per-segment angles (knob); default figure-eight")
    p.add_argument("--angles-csv", metavar="CSV", help="per-segment angles to follow: t [s], one column per "
                                                        "segment [deg]")
    p.add_argument("--waypoints", metavar="CSV", help="timed tip waypoints to pass through: t [s], x, y, z [m] in "
                                                       "the base frame (smoothstep between them)")
    p.add_argument("--controller", choices=("inverse_dynamics_mrac", "inverse_dynamics"),
                   help="the run recorded and tabulated (both always run, for the comparison)")
    p.add_argument("--rrd", metavar="FILE", help="the rerun recording (default OUT/tentacle.rrd)")
    p.add_argument("--png", metavar="FILE", help="the report figure (default OUT/tentacle.png)")


_SEGMENT_COLUMNS = [("segment", "segment", "{}"), ("rms_deg", "RMS q-x_d [deg]", "{:.2f}"),
                    ("rms_model_deg", "RMS x-x_m [deg]", "{:.2f}"), ("theta_min", "theta min", "{:.3f}"),
                    ("theta_max", "theta max", "{:.3f}"), ("duty_saturated", "duty at clamp", "{:.1%}")]


def _tentacle_outputs(args) -> tuple[Path, Path]:
    """The recording and the figure of ``tentacle sim``, each proved writable and distinct
    (from each other and from the inputs), before any work."""
    out = output_dir(args.out)
    rrd = output_file(args.rrd, "--rrd") if args.rrd else output_file(out / "tentacle.rrd", "--out")
    png = output_file(args.png, "--png") if args.png else output_file(out / "tentacle.png", "--out")
    check_distinct_paths({"--rrd" if args.rrd else "the recording": rrd, "--png" if args.png else "the figure": png},
                         {"--config": args.config, "--angles-csv": args.angles_csv, "--waypoints": args.waypoints})
    return rrd, png


def _check_summary(summary: dict) -> None:
    """A run whose tip or segment errors are not finite numbers fails (before anything is written)."""
    tip = summary["tip_rms_mm"]
    values = {"the tip RMS error with MRAC": tip["mrac"], "the tip RMS error without MRAC": tip["open_loop"]}
    for run, d in summary.get("tip_rms_mm_distribution", {}).items():
        if isinstance(d, dict):  # the mean is NaN if any tentacle of the batch is
            values[f"the mean tip RMS error ({run})"] = d["mean"]
    for row in summary["segments"]:
        values[f"segment {row['segment']}'s RMS error"] = row["rms_deg"]
        values[f"segment {row['segment']}'s RMS model error"] = row["rms_model_deg"]
    check_finite("the tentacle simulation", values)


def run_tentacle_command(args) -> int:
    """``tentacle sim`` (the tentacle, the main job): plan, run, write the ``.rrd`` and the PNG, report.

    Planning and simulating run in a worker thread (:func:`tentacle.cli._common.interruptible`):
    compiling the loop holds its thread in C++ for tens of seconds at a few dozen segments, and
    Ctrl-C or SIGTERM end the command at once all the same.
    """
    from tentacle import backbone_path, plan_tentacle_sim, run_tentacle_sim

    from ..viz import tentacle_figure, write_tentacle_rrd

    if args.trajectory is not None and (args.angles_csv or args.waypoints):
        given = "--angles-csv" if args.angles_csv else "--waypoints"
        raise ValueError(f"--trajectory {args.trajectory} and {given}: {given} is the path to follow; give one")
    INTERRUPT_NOTE[:] = ["planning the tentacle run; nothing was written"]
    plan = interruptible(plan_tentacle_sim, args.config, segments=args.segments,
                         batch=1 if args.batch is None else args.batch, coupling=args.coupling or "full",
                         trajectory=args.trajectory or "figure-eight",
                         duration_s=20.0 if args.duration is None else args.duration,
                         controller=args.controller or "inverse_dynamics_mrac", gamma_paper=args.gamma, bm=args.bm,
                         seed=args.seed, angles_csv=args.angles_csv, waypoints_csv=args.waypoints, pwm=args.pwm,
                         feedforward=args.feedforward, law=args.law, balance=args.balance,
                         payload_gain=args.payload_gain)
    rrd, png = _tentacle_outputs(args)
    progress = None if (args.json or args.no_progress) else in_main_thread(progress_bar())
    INTERRUPT_NOTE[:] = ["starting the tentacle run; nothing was written"]
    t0 = time.perf_counter()
    result = interruptible(run_tentacle_sim, plan, progress=progress)
    elapsed = time.perf_counter() - t0
    _check_summary(result.summary)
    INTERRUPT_NOTE[:] = [f"the simulation finished; {rrd} and {png} were not both written (a recording cut "
                         f"short stays in {rrd.name}.part)"]
    trace, tentacle = result.trace, plan.tentacle
    shown = 0 if plan.parameters["controller"] == "inverse_dynamics_mrac" else plan.parameters["batch"]
    q = trace.q[:, :, shown]
    backbones = interruptible(backbone_path, tentacle.lengths_m, tentacle.twists_rad, q)
    if sims.process_index() > 0:  # in a job of several processes, process 0 writes and reports
        INTERRUPT_NOTE.clear()
        return 0
    x_d = result.x_d
    write_tentacle_rrd(rrd, trace.t, backbones, result.tips[:, :, shown], result.goal,
                       dict(x=trace.x[:, :, shown], x_m=trace.x_m[:, :, shown], x_d=x_d,
                            theta=trace.theta[:, :, shown], duty=trace.duty[:, :, shown]))
    tentacle_figure(trace.t, backbones, result.tips[:, :, shown], result.goal, q, x_d, png)
    INTERRUPT_NOTE.clear()
    summary = dict(result.summary, elapsed_s=elapsed, rrd=str(rrd), png=str(png))
    if args.json:
        print(dump(summary))
        return 0
    p = plan.parameters
    print(f"simulated {p['batch']} x 2 tentacles ({p['segments']} segments, {p['coupling']} coupling, "
          f"{p['trajectory']}, {p['duration_s']:g} s, {p['feedforward']} feedforward, with and without MRAC) "
          f"in {elapsed:.1f} s")
    print(table(summary["segments"], _SEGMENT_COLUMNS))
    tip = summary["tip_rms_mm"]
    print(f"tip RMS error: {tip['mrac']:.1f} mm with MRAC, {tip['open_loop']:.1f} mm without (the feedforward "
          f"alone){' (medians over the batch)' if p['batch'] > 1 else ''}")
    if "tip_rms_mm_distribution" in summary:
        d = summary["tip_rms_mm_distribution"]
        print(f"  with MRAC p10/p50/p90 {d['mrac']['p10']:.1f}/{d['mrac']['p50']:.1f}/{d['mrac']['p90']:.1f} mm, "
              f"without {d['open_loop']['p10']:.1f}/{d['open_loop']['p50']:.1f}/{d['open_loop']['p90']:.1f} mm; "
              f"MRAC better in {d['mrac_better_fraction']:.0%} of the tentacles")
    if p["unreachable_goals"]:
        print(f"warning: {p['unreachable_goals']} goal samples were out of reach (IK residual > 1 mm)")
    print(f"wrote {rrd}\nwrote {png}")
    return 0


def has_display() -> bool:
    """Whether a viewer window can open here (an X11 or Wayland display, or macOS / Windows)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _cmd_view(args) -> int:
    path = Path(args.file)
    if not path.is_file():
        raise ValueError(f"{path}: no such recording")
    viewer = Path(sys.executable).parent / "rerun"
    viewer = str(viewer) if viewer.exists() else shutil.which("rerun")
    if viewer is None:
        raise ValueError("the rerun viewer is not installed (pip install rerun-sdk)")
    if not has_display():
        raise ValueError(f"no display here (DISPLAY and WAYLAND_DISPLAY are unset): copy {path} to a machine "
                         f"with one and run `rerun {path.name}` there, or check it with `rerun rrd verify {path}`")
    return subprocess.call([viewer, str(path)])


def add_view_command(sub) -> None:
    view = sub.add_parser("view", help="open a .rrd recording in the rerun viewer", allow_abbrev=False)
    view.add_argument("file", metavar="RRD")
    view.set_defaults(func=_cmd_view)


def _cmd_bench_tentacle(args) -> int:
    from ..bench import bench_tentacle

    def show(row):
        check_finite(f"bench tentacle ({row['coupling']}, B={row['n_tentacles']})",
                     {"the JAX rate": row["segment_steps_per_s"], "the NumPy rate": row["numpy_segment_steps_per_s"],
                      "the ratio": row["ratio"], "the simulated angles": 1.0 if row["finite"] else float("nan")})
        if not args.json:
            print(f"{row['coupling']:>7} B={row['n_tentacles']:>5} x S={row['n_segments']}: JAX "
                  f"{row['segment_steps_per_s'] / 1e6:7.2f} M/s, NumPy {row['numpy_segment_steps_per_s'] / 1e6:6.3f} "
                  f"M/s, ratio {row['ratio']:6.1f}x, compile {row['compile_s']:.1f} s", flush=True)

    report = interruptible(bench_tentacle, batches=int_list("--batches", args.batches),
                           couplings=choice_list("--couplings", args.couplings, ("full", "gravity", "none")),
                           duration_s=args.duration, numpy_duration_s=args.numpy_duration, repeats=args.repeats,
                           segments=args.segments, progress=in_main_thread(show))
    if args.json:
        print(dump(report))
    return 0


def add_bench_tentacle(which) -> None:
    p = which.add_parser("tentacle", help="coupled closed-loop throughput: JAX against NumPy, side by side",
                         allow_abbrev=False)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--batches", default="1,100,1000", help="comma-separated tentacle counts (default 1,100,1000)")
    p.add_argument("--couplings", default="full,gravity", help="comma-separated couplings (default full,gravity)")
    p.add_argument("--duration", type=float, default=2.0, help="JAX simulated seconds (default 2)")
    p.add_argument("--numpy-duration", type=float, default=0.1, help="NumPy simulated seconds (default 0.1)")
    p.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--segments", type=int, metavar="N", help=SEGMENTS_HELP)
    p.set_defaults(func=_cmd_bench_tentacle)


def _cmd_bench_grad(args) -> int:
    from ..bench import bench_grad

    def show(row):
        if not args.json:
            memory = row.get("gradient_xla_memory", {}).get("buffers_bytes")
            text = row.get("error") or (f"gradient {row['gradient_s']:.2f} s, forward {row['forward_s']:.2f} s, "
                                        f"XLA buffers {memory / 2**20:.1f} MiB, peak RSS "
                                        f"{row['peak_rss_bytes'] / 2**30:.2f} GiB" if row.get("ran") else
                                        f"compiled only: XLA buffers {memory / 2**20:.1f} MiB")
            print(f"checkpoint {row['checkpoint_ticks']}: {text}", flush=True)

    ticks = tuple(None if c == "none" else int_list("--checkpoint", c)[0]
                  for c in split_list("--checkpoint", args.checkpoint, "tick counts or 'none'"))
    report = bench_grad(batch=args.batch, duration_s=args.duration, segments=args.segments, checkpoint_ticks=ticks,
                        repeats=args.repeats, progress=show)
    for row in report["results"]:  # a variant that failed, or ran to a non-finite gradient, fails the command
        if row.get("error"):
            raise ValueError(f"bench grad: the variant with checkpoint {row['checkpoint_ticks']} failed: {row['error']}")
        if row.get("ran") and not row.get("finite"):
            raise ValueError(f"bench grad: the variant with checkpoint {row['checkpoint_ticks']} gave a non-finite "
                             "loss or gradient")
    if args.json:
        print(dump(report))
    return 0


def add_bench_grad(which) -> None:
    p = which.add_parser("grad", help="memory and time of a gradient through the coupled closed loop",
                         allow_abbrev=False)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--batch", type=int, default=64, help="tentacles (default 64)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds at 1 kHz (default 20)")
    p.add_argument("--segments", type=int, metavar="N", help=SEGMENTS_HELP)
    p.add_argument("--checkpoint", default="200,none",
                   help="comma-separated ticks per checkpointed block, 'none' for one plain scan (default 200,none)")
    p.add_argument("--repeats", type=int, default=1, help="timed runs of each program (default 1)")
    p.set_defaults(func=_cmd_bench_grad)
