"""The actuator commands: ``experiment``, ``sim --actuators``, ``fit`` and ``bench sim|fit``.

Each ``cmd_*`` (and ``_cmd_*``, behind ``bench``) takes the parsed arguments and returns the
exit status; :func:`tentacle.cli.build_parser` wires them up, with the bench parsers built by
``add_bench_sim_args`` and ``add_bench_fit_args``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import time
import uuid
from pathlib import Path

import numpy as np

import segment
import sims

from .._processes import ENV_RUN_ID
from ._common import (
    DEFAULT_OUT,
    INTERRUPT_NOTE,
    as_flags,
    check_distinct_paths,
    check_finite,
    in_main_thread,
    int_list,
    interruptible,
    output_dir,
    output_file,
    progress_bar,
    signals_held,
    split_list,
    table,
)
from ._output import dump as _dump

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
#: The fields of each experiment's rows that measure its error: NaN there is a failed run (a
#: step's settling time is NaN by design when it never settles, and stays a result).
_EXPERIMENT_ERRORS = {"sine": ("rms_deg_mean", "rms_deg_std"), "theta": ("rms_deg",),
                      "step": ("ss_error_deg", "overshoot_pct"), "knob": ("rms_model_deg", "rms_reference_deg")}
_SIM_COLUMNS = [("actuator", "actuator", "{}"), ("delay_ms", "delay [ms]", "{:.0f}"),
                ("rms_model_deg", "RMS x-x_m [deg]", "{:.2f}"), ("rms_reference_deg", "RMS x-x_d [deg]", "{:.2f}"),
                ("theta_min", "theta min", "{:.3f}"), ("theta_max", "theta max", "{:.3f}"),
                ("duty_saturated", "duty at clamp", "{:.1%}")]


def _print_fit(report, json_out: bool, extra: dict | None = None) -> None:
    from tentacle._fit import fit_table_rows

    if json_out:
        print(_dump({**report.to_json(), **(extra or {})}))
        return
    rows = fit_table_rows(report)
    print(table(rows, [(k, k, "{}") for k in rows[0]]))
    for f in report.fits:
        for w in f.warnings:
            print(f"segment {f.segment}: warning: {as_flags(w)}")
    rec = report.recommendation
    if math.isnan(rec.bm):
        print("no reference model can be recommended:")
    else:
        print(f"recommended reference model: a1m = {rec.a1m:g}, a2m = {rec.a2m:g}, b_m = {rec.bm:g}")
    for reason in rec.reasons:
        print(f"  - {reason}")


def _check_fits(report) -> None:
    """A fit whose estimates or residual are not finite numbers fails the command (before any output)."""
    for f in report.fits:
        check_finite(f"the fit of segment {f.segment}", {name: getattr(f, name) for name in ("a1", "a2", "b", "delay_s",
                                                                                              "rms")})


def cmd_fit(args) -> int:
    from tentacle import fit_files, fitted_description, read_tentacle, write_segment_config, write_tentacle
    from tentacle.viz import plot_fit

    outputs = {flag: output_file(path, flag) for flag, path in (("--plot", args.plot),
                                                                 ("--write-config", args.write_config),
                                                                 ("--write-description", args.write_description))
               if path}
    base = read_tentacle(args.config) if args.write_description else None  # a bad description fails first
    check_distinct_paths(outputs, {f"FILE {path}": path for path in args.files})
    t0 = time.perf_counter()
    report = interruptible(fit_files, args.files, model=args.model, estimate_delay=args.delay,
                           asymmetric=args.asymmetric, angle_unit="deg" if args.degrees else "rad", loss=args.loss)
    elapsed = time.perf_counter() - t0
    _check_fits(report)
    written = []
    if args.plot:
        written.append(str(plot_fit(report, args.plot)))
    if args.write_config:
        written.append(str(write_segment_config(report, args.write_config)))
    if args.write_description:
        written.append(str(write_tentacle(fitted_description(report, base), args.write_description)))
    if not args.json:
        print(f"fitted {len(report.fits)} segment(s) ({args.model} model, dead time "
              f"{'estimated' if args.delay else 'held at 0 (--no-delay)'}) in {elapsed:.1f} s")
    _print_fit(report, args.json, {"elapsed_s": elapsed, "written": written})
    if not args.json:
        for path in written:
            print(f"wrote {path}")
    return 0


def _named_actuators(names):
    """:func:`sims.named_actuators`, its error naming ``--actuators``."""
    try:
        return sims.named_actuators(names)
    except ValueError as exc:
        raise ValueError(f"--actuators: {exc}") from None


def _cmd_ident(args) -> int:
    """The paper's Sec. III identification, in simulation: an 8 psi (u = 30) step per actuator, then the fit."""
    from tentacle import fit_files

    names = split_list("--actuators", "1,2,3" if args.actuators is None else args.actuators, "named actuators (1, 2, 3)")
    plants = _named_actuators(names)
    duration = 3.0 if args.duration is None else args.duration
    out = output_dir(args.out or DEFAULT_OUT)
    csv = output_file(out / "ident-steps.csv", "--out")
    trace = interruptible(sims.rollout, segment.mrac(), segment.controller_params(gamma_paper=0.0), plants,
                          sims.step(30.0, 0.1), duration, seed=args.seed, full_rate=True, pwm=args.pwm)
    if not np.isfinite(trace.x).all():
        raise ValueError("experiment ident: the simulated steps are not finite; nothing was written")
    path = segment.write_trace(csv, trace.to_segment_trace(np.arange(len(names))))
    report = interruptible(fit_files, [path], model="step", estimate_delay=True)
    _check_fits(report)
    truth = [{"segment": i, "actuator": n, "a1": float(plants.a1[i]), "a2": float(plants.a2[i]),
              "b_positive_chamber": float(plants.b[i] * plants.gain_pos[i]), "delay_s": float(plants.delay_s[i])}
             for i, n in enumerate(names)]
    if not args.json:
        print(f"stepped actuators {', '.join(names)} to u = 30 (80 % duty) for {duration:g} s at 1 kHz; "
              f"wrote {path}\ntrue plants (the simulation's; the fit sees only the trace):")
        print(table(truth, [("actuator", "actuator", "{}"), ("a1", "a1", "{:.1f}"), ("a2", "a2", "{:.2f}"),
                             ("b_positive_chamber", "b (pos.)", "{:.2f}"), ("delay_s", "delay [s]", "{:.3f}")]))
        print("fit (eq. 2-3, dead time estimated):")
    _print_fit(report, args.json, {"truth": truth, "trace": str(path)})
    return 0


def cmd_experiment(args) -> int:
    from ..viz import FIGURES

    if args.name == "ident":
        return _cmd_ident(args)

    kwargs = dict(seed=args.seed, pwm=args.pwm)
    if args.duration is not None:
        kwargs["duration_s"] = args.duration
    if args.actuators is not None:
        names = split_list("--actuators", args.actuators, "named actuators (1, 2, 3)")
        _named_actuators(names)
        if args.name in ("theta", "knob"):
            if len(names) != 1:
                raise ValueError(f"experiment {args.name} takes one actuator, got {names}")
            kwargs["actuator"] = names[0]
        else:
            kwargs["actuators"] = names
    if args.out:
        output_dir(args.out)
    t0 = time.perf_counter()
    result = interruptible(sims.EXPERIMENTS[args.name], **kwargs)
    elapsed = time.perf_counter() - t0
    for row in result.results:
        check_finite(f"experiment {args.name}, actuator {row.get('actuator')}",
                     {name: row[name] for name in _EXPERIMENT_ERRORS[args.name]})
    # in a job of several processes every one has the gathered result; process 0 reports it
    figures = [str(p) for p in FIGURES[args.name](result, args.out)] if args.out and sims.process_index() == 0 else []
    if args.json:
        payload = result.to_json()
        payload.update(elapsed_s=elapsed, figures=figures)
        print(_dump(payload))
    else:
        print(f"experiment {args.name}: {len(result.results)} rows in {elapsed:.1f} s "
              f"(parameters: {json.dumps(result.parameters)})")
        print(table(result.results, _EXPERIMENT_COLUMNS[args.name]))
        for path in figures:
            print(f"wrote {path}")
    return 0


def cmd_sim_actuators(args) -> int:
    """``tentacle sim --actuators N``: N independent actuators, each on its own knob."""
    from sims import plan_sim, run_sim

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
    args.bm = segment.BM_STEP_PAPER if args.bm is None else args.bm
    # Every argument is checked before an output is touched: a rejected run loses nothing.
    plan = interruptible(plan_sim, n=args.n, duration_s=args.duration, gamma_paper=args.gamma, bm=args.bm,
                         seed=args.seed, pwm=args.pwm)
    # rerun and matplotlib (about a second to import) only past the checks, and matplotlib only
    # in the process that draws: a rejected run, or a job's other workers, never load them.
    from ..viz import TraceRecorder

    progress = None if (args.json or args.no_progress) else in_main_thread(progress_bar())
    # In a job of several processes each records its own actuators, in sim.p<I>.rrd, as one
    # recording (the same id): `rerun sim.p*.rrd` shows them together.
    index, count = sims.process_index(), sims.process_count()
    rrd_name, recording_id = "sim.rrd", None
    if count > 1:
        rrd_name = f"sim.p{index}.rrd"
        # the same in every process: the launcher's run id, else (a job across hosts) this job's
        job = os.environ.get(ENV_RUN_ID) or f"{json.dumps(plan.parameters)}:{sims.process_group()}:{count}"
        recording_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"tentacle-sim:{job}"))
    out = output_dir(args.out)
    output_file(out / rrd_name, "--out")
    stale_png = output_file(out / "sim.png", "--out")
    t0 = time.perf_counter()
    # The recording grows chunk by chunk in sim.rrd.part (a killed run keeps what it simulated
    # there); it becomes sim.rrd when the run ends, or is interrupted. The PNG belongs to the
    # recording it replaces: it goes when (and only when) this run's recording takes its name.
    recorder = TraceRecorder(out / rrd_name, sims.local_rows(args.n), recording_id=recording_id)
    try:
        with recorder:
            INTERRUPT_NOTE[:] = [f"0.0 s of {args.duration:g} s simulated; {out / rrd_name} holds no samples yet, "
                                  "no PNG was written"]

            def record(t, fields):
                simulated = float(t[-1]) + 1.0 / segment.RECORD_HZ_PAPER
                bad = [k for k in ("x", "x_m", "theta", "duty") if not np.isfinite(fields[k]).all()]
                if bad:  # a diverged run is a failure: its recording never takes the final name
                    raise ValueError(f"the simulation diverged before {simulated:.1f} s ({', '.join(bad)} not "
                                     f"finite); {out / rrd_name} was left as it was")
                with signals_held():  # the chunk is recorded whole and the note says so, or neither
                    recorder.append(t, fields)
                    INTERRUPT_NOTE[:] = [f"{simulated:.1f} s of {args.duration:g} s "
                                          f"simulated; {out / rrd_name} holds them, no PNG was written"]
                if simulated >= args.duration - 1e-9:
                    # The last samples: the recording is complete, under its final name now. In a
                    # job the rollout still gathers the metrics, a wait on the other processes in
                    # which Ctrl-C cannot reach this one (the launcher's SIGKILL after its grace
                    # then leaves this recording whole).
                    recorder.close()

            result = interruptible(run_sim, plan=plan, progress=progress, on_chunk=in_main_thread(record))
    finally:
        if recorder.kept:
            stale_png.unlink(missing_ok=True)
    INTERRUPT_NOTE.clear()
    for row in result.rows:
        check_finite(f"actuator {row['actuator']}", {"RMS(x - x_m)": row["rms_model_deg"],
                                                     "RMS(x - x_d)": row["rms_reference_deg"]})
    elapsed = time.perf_counter() - t0
    rrd = recorder.path
    if index > 0:  # process 0 reports for the job
        return 0
    _remove_stale_parts(out, count)
    from ..viz import sim_figure

    png = sim_figure(result.trace, stale_png)
    if args.json:
        print(_dump(dict(parameters=result.parameters, elapsed_s=elapsed, rrd=str(rrd), png=str(png),
                         actuators=result.rows)))
        return 0
    print(f"simulated {args.n} actuators x {args.duration:g} s (inverse dynamics + MRAC, gamma={args.gamma:g}, "
          f"b_m={args.bm:g}) in {elapsed:.1f} s")
    print(table(result.rows, _SIM_COLUMNS))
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
    from ..bench import bench_fit

    report = interruptible(bench_fit, n=args.n, seed=0, scipy_n=args.scipy_n, repeats=args.repeats)
    check_finite("bench fit", {"the JAX fit's time": report["jax_fit_s"], "the SciPy fit's time": report["scipy_fit_s"],
                               "the speedup": report["speedup"],
                               **{f"the {fitter} median |error| of {k}": v
                                  for fitter, errors in report["median_abs_error"].items() for k, v in errors.items()}})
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


def _cmd_bench_sim(args) -> int:
    from ..bench import bench_sim

    sizes = int_list("--sizes", args.sizes)

    processes = None if args.processes is None else int_list("--processes", args.processes)

    def show(row):
        check_finite(f"bench sim (N={row['n_actuators']}, {row['processes']} process(es))",
                     {"the JAX rate": row["actuator_steps_per_s"], "the NumPy rate": row["numpy_actuator_steps_per_s"],
                      "the ratio": row["ratio"], "the simulated angles": 1.0 if row["finite"] else float("nan")})
        if not args.json:
            print(f"N={row['n_actuators']:>5}, {row['processes']} process(es): JAX "
                  f"{row['actuator_steps_per_s'] / 1e6:8.1f} M/s, "
                  f"NumPy {row['numpy_actuator_steps_per_s'] / 1e6:6.2f} M/s, ratio {row['ratio']:6.1f}x, "
                  f"compile {row['compile_s']:.2f} s, peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)

    # With --processes the JAX side runs in worker processes, which this one waits for in reads
    # that a signal interrupts; without, it compiles and runs here (see `interruptible`).
    run = bench_sim if processes is not None else functools.partial(interruptible, bench_sim)
    report = run(sizes=sizes, duration_s=args.duration, numpy_duration_s=args.numpy_duration,
                 repeats=args.repeats, progress=in_main_thread(show), processes=processes)
    if args.json:
        print(_dump(report))
    return 0


def add_bench_sim_args(p) -> None:
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--sizes", default="1,64,1024,8192", help="comma-separated population sizes")
    p.add_argument("--duration", type=float, default=30.0, help="JAX simulated seconds (default 30)")
    p.add_argument("--numpy-duration", type=float, default=3.0, help="NumPy simulated seconds (default 3)")
    p.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--processes", metavar="P,...",
                   help="run the JAX side as jobs of these many worker processes, each on its own core, "
                        "side by side (e.g. 1,2)")
    p.set_defaults(func=_cmd_bench_sim)


def add_bench_fit_args(p) -> None:
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--n", type=int, default=1024, help="segments (default 1024)")
    p.add_argument("--scipy-n", type=int, help="segments SciPy fits, its time scaled to all (default all)")
    p.add_argument("--repeats", type=int, default=3, help="timed JAX fits (default 3)")
    p.set_defaults(func=_cmd_bench_fit)
