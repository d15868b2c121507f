"""The ``tentacle`` command line: experiments, the main simulation job, system identification, benchmarks."""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import time
import uuid
from pathlib import Path

import segment
import sims

from ._cli_deploy import add_deploy_commands
from ._cli_kinematics import add_kinematics_commands
from ._cli_tentacle import add_bench_tentacle, add_tentacle_sim_args, add_view_command
from ._output import dump as _dump
from ._processes import ENV_RUN_ID, WorkerError, add_job_args, join_job

DEFAULT_OUT = "tentacle-out"


def _table(rows, columns) -> str:
    """A plain-text table of ``rows`` (dicts) over ``columns`` (key, header, format)."""
    cells = [[header for _, header, _ in columns]]
    for row in rows:
        cells.append([(fmt.format(row[key]) if not (isinstance(row[key], float) and math.isnan(row[key])) else "-")
                      for key, _, fmt in columns])
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


_EXPERIMENT_COLUMNS = {
    "sine": [("actuator", "actuator", "{}"), ("freq_hz", "f [Hz]", "{:g}"), ("gamma_paper", "gamma", "{:g}"),
             ("rms_deg_mean", "RMS [deg]", "{:.2f}"), ("rms_deg_std", "+/- std", "{:.2f}")],
    "theta": [("actuator", "actuator", "{}"), ("freq_hz", "f [Hz]", "{:g}"), ("gamma_paper", "gamma", "{:g}"),
              ("theta_min", "theta min", "{:.3f}"), ("theta_max", "theta max", "{:.3f}"),
              ("theta_mean_rising", "mean rising", "{:.3f}"), ("theta_mean_falling", "mean falling", "{:.3f}"),
              ("rms_deg", "RMS [deg]", "{:.2f}")],
    "step": [("actuator", "actuator", "{}"), ("step_deg", "step [deg]", "{:+g}"), ("controller", "controller", "{}"),
             ("ss_error_deg", "ss error [deg]", "{:+.2f}"), ("overshoot_pct", "overshoot [%]", "{:.1f}"),
             ("settling_time_s", "settling [s]", "{:.2f}"), ("ss_theta", "ss theta", "{:.3f}")],
    "knob": [("actuator", "actuator", "{}"), ("gamma_paper", "gamma", "{:g}"),
             ("rms_model_deg", "RMS x-x_m [deg]", "{:.2f}"), ("rms_reference_deg", "RMS x-x_d [deg]", "{:.2f}"),
             ("theta_min", "theta min", "{:.3f}"), ("theta_max", "theta max", "{:.3f}")],
}
_SIM_COLUMNS = [("actuator", "actuator", "{}"), ("delay_ms", "delay [ms]", "{:.0f}"),
                ("rms_model_deg", "RMS x-x_m [deg]", "{:.2f}"), ("rms_reference_deg", "RMS x-x_d [deg]", "{:.2f}"),
                ("theta_min", "theta min", "{:.3f}"), ("theta_max", "theta max", "{:.3f}"),
                ("duty_saturated", "duty at clamp", "{:.1%}")]


def _progress_bar(stream=sys.stderr):
    start = time.perf_counter()

    def show(done_s, total_s):
        frac = done_s / total_s if total_s else 1.0
        bar = "#" * int(30 * frac)
        stream.write(f"\r[{bar:<30}] {done_s:6.1f}/{total_s:.1f} s simulated  {time.perf_counter() - start:5.1f} s")
        if frac >= 1.0:
            stream.write("\n")
        stream.flush()

    return show


def _output_dir(path) -> Path:
    """``path`` as a directory the run can write into, made if needed, checked before any work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path}: the output directory is an existing file")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{path}: cannot create the output directory ({_describe(exc, with_file=False)})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: the output directory is not writable")
    return path


def _output_file(path) -> Path:
    """``path`` as a file the run can write (its directory checked as :func:`_output_dir`)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: the output is an existing directory; give a file name")
    _output_dir(path.parent)
    return path


def _print_fit(report, json_out: bool, extra: dict | None = None) -> None:
    from tentacle._fit import fit_table_rows

    if json_out:
        print(_dump({**report.to_json(), **(extra or {})}))
        return
    rows = fit_table_rows(report)
    print(_table(rows, [(k, k, "{}") for k in rows[0]]))
    for f in report.fits:
        for w in f.warnings:
            print(f"segment {f.segment}: warning: {w}")
    rec = report.recommendation
    if math.isnan(rec.bm):
        print("no reference model can be recommended:")
    else:
        print(f"recommended reference model: a1m = {rec.a1m:g}, a2m = {rec.a2m:g}, b_m = {rec.bm:g}")
    for reason in rec.reasons:
        print(f"  - {reason}")


def _cmd_fit(args) -> int:
    from tentacle._fit import fit_files, plot_fit, write_segment_config

    for path in (args.plot, args.write_config):
        if path:
            _output_file(path)
    t0 = time.perf_counter()
    report = fit_files(args.files, model=args.model, estimate_delay=args.delay, asymmetric=args.asymmetric,
                       angle_unit="deg" if args.degrees else "rad", loss=args.loss)
    elapsed = time.perf_counter() - t0
    written = []
    if args.plot:
        written.append(str(plot_fit(report, args.plot)))
    if args.write_config:
        written.append(str(write_segment_config(report, args.write_config)))
    if not args.json:
        print(f"fitted {len(report.fits)} segment(s) ({args.model} model, dead time "
              f"{'estimated' if args.delay else 'held at 0 (--no-delay)'}) in {elapsed:.1f} s")
    _print_fit(report, args.json, {"elapsed_s": elapsed, "written": written})
    if not args.json:
        for path in written:
            print(f"wrote {path}")
    return 0


def _cmd_ident(args) -> int:
    """The paper's Sec. III identification, in simulation: an 8 psi (u = 30) step per actuator, then the fit."""
    import numpy as np

    from tentacle._fit import fit_files

    names = [a.strip() for a in (args.actuators or "1,2,3").split(",") if a.strip()]
    plants = sims.named_actuators(names)
    duration = 3.0 if args.duration is None else args.duration
    out = _output_dir(args.out or DEFAULT_OUT)
    trace = sims.rollout(segment.mrac(), segment.controller_params(gamma_paper=0.0), plants, sims.step(30.0, 0.1),
                         duration, seed=args.seed, full_rate=True, pwm=args.pwm)
    path = segment.write_trace(out / "ident-steps.csv", trace.to_segment_trace(np.arange(len(names))))
    report = fit_files([path], model="step", estimate_delay=True)
    truth = [{"segment": i, "actuator": n, "a1": float(plants.a1[i]), "a2": float(plants.a2[i]),
              "b_positive_chamber": float(plants.b[i] * plants.gain_pos[i]), "delay_s": float(plants.delay_s[i])}
             for i, n in enumerate(names)]
    if not args.json:
        print(f"stepped actuators {', '.join(names)} to u = 30 (80 % duty) for {duration:g} s at 1 kHz; "
              f"wrote {path}\ntrue plants (the simulation's; the fit sees only the trace):")
        print(_table(truth, [("actuator", "actuator", "{}"), ("a1", "a1", "{:.1f}"), ("a2", "a2", "{:.2f}"),
                             ("b_positive_chamber", "b (pos.)", "{:.2f}"), ("delay_s", "delay [s]", "{:.3f}")]))
        print("fit (eq. 2-3, dead time estimated):")
    _print_fit(report, args.json, {"truth": truth, "trace": str(path)})
    return 0


def _cmd_experiment(args) -> int:
    from tentacle._figures import FIGURES

    if args.out:
        _output_dir(args.out)
    if args.name == "ident":
        return _cmd_ident(args)

    kwargs = dict(seed=args.seed, pwm=args.pwm)
    if args.duration is not None:
        kwargs["duration_s"] = args.duration
    if args.actuators is not None:
        names = [a.strip() for a in args.actuators.split(",") if a.strip()]
        if args.name in ("theta", "knob"):
            if len(names) != 1:
                raise ValueError(f"experiment {args.name} takes one actuator, got {names}")
            kwargs["actuator"] = names[0]
        else:
            kwargs["actuators"] = names
    t0 = time.perf_counter()
    result = sims.EXPERIMENTS[args.name](**kwargs)
    elapsed = time.perf_counter() - t0
    # in a job of several processes every one has the gathered result; process 0 reports it
    figures = [str(p) for p in FIGURES[args.name](result, args.out)] if args.out and sims.process_index() == 0 else []
    if args.json:
        payload = result.to_json()
        payload.update(elapsed_s=elapsed, figures=figures)
        print(_dump(payload))
    else:
        print(f"experiment {args.name}: {len(result.results)} rows in {elapsed:.1f} s "
              f"(parameters: {json.dumps(result.parameters)})")
        print(_table(result.results, _EXPERIMENT_COLUMNS[args.name]))
        for path in figures:
            print(f"wrote {path}")
    return 0


def _cmd_sim(args) -> int:
    if args.actuators is None:
        from tentacle._cli_tentacle import run_tentacle_command

        return run_tentacle_command(args, _output_dir, _output_file, _progress_bar, _INTERRUPT_NOTE)
    return _cmd_sim_actuators(args)


def _cmd_sim_actuators(args) -> int:
    """``tentacle sim --actuators N``: N independent actuators, each on its own knob."""
    from tentacle._figures import sim_figure
    from tentacle._rerun import TraceRecorder
    from tentacle._sim import plan_sim, run_sim

    for flag, value in (("--config", args.config), ("--segments", args.segments), ("--batch", args.batch),
                        ("--coupling", args.coupling), ("--trajectory", args.trajectory),
                        ("--angles-csv", args.angles_csv), ("--waypoints", args.waypoints),
                        ("--controller", args.controller),
                        ("--rrd", args.rrd), ("--png", args.png)):
        if value is not None:
            raise ValueError(f"{flag} is for the tentacle; --actuators simulates independent actuators")
    args.n = args.actuators
    args.duration = 60.0 if args.duration is None else args.duration
    args.gamma = 0.005 if args.gamma is None else args.gamma
    # Every argument is checked before an output is touched: a rejected run loses nothing.
    plan = plan_sim(n=args.n, duration_s=args.duration, gamma_paper=args.gamma, bm=args.bm, seed=args.seed,
                    pwm=args.pwm)
    progress = None if (args.json or args.no_progress) else _progress_bar()
    out = _output_dir(args.out)
    stale_png = out / "sim.png"
    t0 = time.perf_counter()
    # In a job of several processes each records its own actuators, in sim.p<I>.rrd, as one
    # recording (the same id): `rerun sim.p*.rrd` shows them together.
    index, count = sims.process_index(), sims.process_count()
    rrd_name, recording_id = "sim.rrd", None
    if count > 1:
        rrd_name = f"sim.p{index}.rrd"
        # the same in every process: the launcher's run id, else (a job across hosts) this job's
        job = os.environ.get(ENV_RUN_ID) or f"{json.dumps(plan.parameters)}:{sims.process_group()}:{count}"
        recording_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"tentacle-sim:{job}"))
    # The recording grows chunk by chunk in sim.rrd.part (a killed run keeps what it simulated
    # there); it becomes sim.rrd when the run ends, or is interrupted.
    with TraceRecorder(out / rrd_name, sims.local_rows(args.n), recording_id=recording_id) as recorder:
        _INTERRUPT_NOTE[:] = [f"0.0 s of {args.duration:g} s simulated; {out / rrd_name} holds no samples yet, "
                              "no PNG was written"]
        stale_png.unlink(missing_ok=True)  # it belongs to the recording this run replaces

        def record(t, fields):
            recorder.append(t, fields)
            _INTERRUPT_NOTE[:] = [f"{float(t[-1]) + 1.0 / segment.RECORD_HZ_PAPER:.1f} s of {args.duration:g} s "
                                  f"simulated; {out / rrd_name} holds them, no PNG was written"]

        result = run_sim(plan=plan, progress=progress, on_chunk=record)
    _INTERRUPT_NOTE.clear()
    elapsed = time.perf_counter() - t0
    rrd = recorder.path
    if index > 0:  # process 0 reports for the job
        return 0
    _remove_stale_parts(out, count)
    png = sim_figure(result.trace, stale_png)
    if args.json:
        print(_dump(dict(parameters=result.parameters, elapsed_s=elapsed, rrd=str(rrd), png=str(png),
                         actuators=result.rows)))
        return 0
    print(f"simulated {args.n} actuators x {args.duration:g} s (inverse dynamics + MRAC, gamma={args.gamma:g}, "
          f"b_m={args.bm:g}) in {elapsed:.1f} s")
    print(_table(result.rows, _SIM_COLUMNS))
    rms = [r["rms_model_deg"] for r in result.rows]
    print(f"RMS(x - x_m) over the population: median {sorted(rms)[len(rms) // 2]:.2f} deg, worst {max(rms):.2f} deg")
    if count > 1:
        print(f"wrote {', '.join(str(out / f'sim.p{i}.rrd') for i in range(count))} (one recording, a part per "
              f"process: view them together with `rerun {out}/sim.p*.rrd`, or join them with `rerun rrd merge`)")
        print(f"wrote {png} (the actuators process 0 simulated)")
    else:
        print(f"wrote {rrd}\nwrote {png}")
    return 0


def _remove_stale_parts(out: Path, count: int) -> None:
    """Recordings of an earlier run of another process count, which this run's would be mixed up with."""
    stale = [] if count == 1 else [out / "sim.rrd"]
    for path in out.glob("sim.p*.rrd*"):
        part = re.fullmatch(r"sim\.p(\d+)\.rrd(\.part)?", path.name)
        if part and (count == 1 or int(part.group(1)) >= count):
            stale.append(path)
    for path in stale:
        path.unlink(missing_ok=True)


def _cmd_bench_fit(args) -> int:
    from tentacle._bench_fit import bench_fit

    report = bench_fit(n=args.n, seed=0, scipy_n=args.scipy_n, repeats=args.repeats)
    if args.json:
        print(_dump(report))
        return 0
    err = report["median_abs_error"]
    print(f"{report['n_segments']} segments x {report['samples_per_segment']} samples: JAX "
          f"{report['jax_fit_s']:.2f} s (compile {report['compile_s']:.1f} s), SciPy loop "
          f"{report['scipy_fit_s']:.2f} s, speedup {report['speedup']:.1f}x")
    for k in err["jax"]:
        print(f"  median |error| {k}: JAX {err['jax'][k]:.4g}, SciPy {err['scipy'][k]:.4g}")
    return 0


def _int_list(flag: str, text: str) -> tuple:
    """``"1,64,1024"`` -> ``(1, 64, 1024)``; a clear error naming ``flag`` otherwise."""
    from segment.internal import check_positive_int

    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} must be comma-separated positive integers, got {text!r}") from None
    return tuple(check_positive_int(f"{flag} entries", v) for v in values)


def _cmd_bench_sim(args) -> int:
    from tentacle._bench import bench_sim

    sizes = _int_list("--sizes", args.sizes)

    processes = None if args.processes is None else _int_list("--processes", args.processes)

    def show(row):
        if not args.json:
            print(f"N={row['n_actuators']:>5}, {row['processes']} process(es): JAX "
                  f"{row['actuator_steps_per_s'] / 1e6:8.1f} M/s, "
                  f"NumPy {row['numpy_actuator_steps_per_s'] / 1e6:6.2f} M/s, ratio {row['ratio']:6.1f}x, "
                  f"compile {row['compile_s']:.2f} s, peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)

    report = bench_sim(sizes=sizes, duration_s=args.duration, numpy_duration_s=args.numpy_duration,
                       repeats=args.repeats, progress=show, processes=processes)
    if args.json:
        print(_dump(report))
    return 0


def _bench_sim_args(p) -> None:
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--sizes", default="1,64,1024,8192", help="comma-separated population sizes")
    p.add_argument("--duration", type=float, default=30.0, help="JAX simulated seconds (default 30)")
    p.add_argument("--numpy-duration", type=float, default=3.0, help="NumPy simulated seconds (default 3)")
    p.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--processes", metavar="P,...",
                   help="run the JAX side as jobs of these many worker processes, each on its own core, "
                        "side by side (e.g. 1,2)")
    p.set_defaults(func=_cmd_bench_sim)


def _bench_fit_args(p) -> None:
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--n", type=int, default=1024, help="segments (default 1024)")
    p.add_argument("--scipy-n", type=int, help="segments SciPy fits, its time scaled to all (default all)")
    p.add_argument("--repeats", type=int, default=3, help="timed JAX fits (default 3)")
    p.set_defaults(func=_cmd_bench_fit)


def build_parser() -> argparse.ArgumentParser:
    # No abbreviations: `bench sim --n 3` must not silently mean --numpy-duration 3.
    parser = argparse.ArgumentParser(prog="tentacle", description=__doc__, allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True)

    exp = sub.add_parser("experiment", help="reproduce one of the paper's experiments in simulation", allow_abbrev=False)
    exp.add_argument("name", choices=[*sims.EXPERIMENTS, "ident"],
                     help="ident: the Sec. III step identification (writes ident-steps.csv into --out)")
    exp.add_argument("--json", action="store_true", help="print machine-readable results")
    exp.add_argument("--out", metavar="DIR", help="write PNG figures into DIR")
    exp.add_argument("--seed", type=int, default=0)
    exp.add_argument("--duration", type=float, help="seconds per run (default: the experiment's)")
    exp.add_argument("--actuators", help="comma-separated named actuators, e.g. 1,2,3")
    exp.add_argument("--pwm", choices=sims.PWM_MODES, default=sims.PWM_MODES[0])
    add_job_args(exp)
    exp.set_defaults(func=_cmd_experiment)

    sim = sub.add_parser("sim", help="simulate the tentacle (the main job), or --actuators N independent ones",
                         allow_abbrev=False)
    add_tentacle_sim_args(sim)
    sim.add_argument("--actuators", type=int, metavar="N",
                     help="simulate N independent actuators on knob references instead (the population job)")
    sim.add_argument("--duration", type=float, help="simulated seconds (default 20 for the tentacle, 60 with "
                                                    "--actuators)")
    sim.add_argument("--gamma", type=float, help="paper gamma, 1/(deg^2 s) (default: the description's; 0.005 "
                                                 "with --actuators)")
    sim.add_argument("--bm", type=float, default=segment.BM_STEP_PAPER,
                     help=f"--actuators: reference-model gain b_m (default {segment.BM_STEP_PAPER:g})")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--pwm", choices=sims.PWM_MODES, default=sims.PWM_MODES[0])
    sim.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory (default {DEFAULT_OUT})")
    sim.add_argument("--json", action="store_true")
    sim.add_argument("--no-progress", action="store_true")
    add_job_args(sim)
    sim.set_defaults(func=_cmd_sim)

    fit = sub.add_parser("fit", help="fit a1, a2, b (and dead time) per segment from trace files", allow_abbrev=False)
    fit.add_argument("files", nargs="+", metavar="FILE", help="traces: CSV or NPZ with t,u,x,segment[,experiment]")
    fit.add_argument("--model", choices=list(segment.MODELS), default="step",
                     help="step: eq. 2-3 on step responses (the paper's); output-error: any input (default step)")
    fit.add_argument("--delay", action=argparse.BooleanOptionalAction, default=True,
                     help="estimate the dead time (default); --no-delay holds it at 0, as eq. 2 is printed")
    fit.add_argument("--asymmetric", action="store_true", help="separate gains for positive and negative input")
    fit.add_argument("--loss", choices=segment.LOSSES, default=segment.LOSSES[0],
                     help="huber: robust to sensor glitches (optax L-BFGS on the Huber loss; default squared)")
    fit.add_argument("--degrees", action="store_true", help="the x column is in degrees (converted on reading)")
    fit.add_argument("--plot", metavar="PNG", help="plot data against the fitted responses")
    fit.add_argument("--write-config", metavar="TOML", help="write fitted plants + reference model as TOML")
    fit.add_argument("--json", action="store_true")
    fit.set_defaults(func=_cmd_fit)

    add_kinematics_commands(sub)
    add_view_command(sub)

    bench = sub.add_parser("bench", help="benchmarks (JSON with --json)", allow_abbrev=False)
    which = bench.add_subparsers(dest="what", required=True)
    _bench_sim_args(which.add_parser("sim", help="closed-loop throughput: JAX against NumPy, side by side",
                                     allow_abbrev=False))
    _bench_fit_args(which.add_parser("fit", help="the batched step fit against SciPy's loop, side by side",
                                     allow_abbrev=False))
    add_bench_tentacle(which)
    add_deploy_commands(sub, which)
    return parser


#: Where compiled XLA programs are kept between runs; ``TENTACLE_JAX_CACHE=off`` disables it.
CACHE_ENV = "TENTACLE_JAX_CACHE"


def compilation_cache_dir() -> Path | None:
    """The persistent compilation cache directory: ``$TENTACLE_JAX_CACHE``, else
    ``$XDG_CACHE_HOME/tentacle/jax`` (``~/.cache/tentacle/jax``); ``None`` when set to ``off``."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "off", "0", "none") else Path(value)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tentacle" / "jax"


def _use_compilation_cache() -> None:
    """Keep compiled programs on disk, so a second ``tentacle fit`` does not recompile
    (``docs/benchmarks.md`` has the measured saving). Not for ``bench``, whose compile
    times must be real."""
    import jax

    path = compilation_cache_dir()
    if path is None:
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


#: What an interrupted command has done so far (set as it goes; printed after "interrupted").
_INTERRUPT_NOTE: list = []


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that outputs are closed as on Ctrl-C. A
    ``BaseException`` like ``KeyboardInterrupt``: libraries that catch ``Exception`` (rerun's
    logging calls do) must not swallow it."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _describe(exc: Exception, with_file: bool = True) -> str:
    """One line for a user error; an ``OSError`` names its file and the reason."""
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename and with_file else ""
        return f"{where}{exc.strerror[0].lower()}{exc.strerror[1:]}"
    return str(exc)


def _external_errors() -> tuple:
    """User-facing failures of what the commands drive: zenoh (a port in use, a refused login),
    the firmware build (no C compiler), and a tool the command runs (valgrind)."""
    import subprocess

    import zenoh

    return (zenoh.ZError, segment.internal.firmware.FirmwareBuildError, subprocess.CalledProcessError)


#: Set when this process is a worker of a job of several processes.
_IN_JOB: list = []


def main(argv=None) -> int:
    """The command; a worker of a job that fails leaves at once (see ``finish_worker``)."""
    _IN_JOB.clear()
    status = _main(argv)
    if _IN_JOB:
        from ._processes import finish_worker

        return finish_worker(status)
    return status


def _main(argv=None) -> int:
    from ._processes import pin_to_core

    pin_to_core()  # a worker of a --processes job: its own core, before JAX starts any thread
    sims.configure_host_devices()  # one XLA CPU device per core; must precede any JAX computation
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if args.command != "bench":
        _use_compilation_cache()
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    # Python leaves SIGINT ignored when its parent ignored it (a shell's background job, a
    # test runner's worker): then Ctrl-C or `kill -INT PID` would do nothing and the run
    # would go on. Stopping on it is this command's documented behaviour, so install it.
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    _INTERRUPT_NOTE.clear()
    try:
        status = join_job(args, argv, _IN_JOB)
        return args.func(args) if status is None else status
    # TraceError, DescriptionError, WireError are ValueErrors
    except (ValueError, OSError, WorkerError, *_external_errors()) as exc:
        print(f"tentacle: error: {_describe(exc)}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated) as exc:
        what = "interrupted" if isinstance(exc, KeyboardInterrupt) else "terminated"
        note = f" after {_INTERRUPT_NOTE[0]}" if _INTERRUPT_NOTE else ""
        print(f"\ntentacle: {what}{note}", file=sys.stderr)
        return 130 if isinstance(exc, KeyboardInterrupt) else 143
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)


if __name__ == "__main__":
    sys.exit(main())
