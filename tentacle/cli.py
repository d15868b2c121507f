"""The ``tentacle`` command line: experiments, the main simulation job, benchmarks."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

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


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def _dump(obj) -> str:
    """JSON text; NaN (a step that never settles) becomes null, so the output is strict JSON."""
    return json.dumps(_nan_to_none(obj), indent=2, default=_json_default, allow_nan=False)


def _nan_to_none(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    return obj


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


def _cmd_experiment(args) -> int:
    import sims
    from tentacle._figures import FIGURES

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
    figures = [str(p) for p in FIGURES[args.name](result, args.out)] if args.out else []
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
    from tentacle._figures import sim_figure
    from tentacle._rerun import TraceRecorder
    from tentacle._sim import run_sim

    if int(args.n) != args.n or args.n < 1:
        raise ValueError(f"population size must be a positive integer, got {args.n!r}")
    progress = None if (args.json or args.no_progress) else _progress_bar()
    out = Path(args.out)
    t0 = time.perf_counter()
    # The recording grows chunk by chunk: a run stopped early keeps what it simulated.
    with TraceRecorder(out / "sim.rrd", range(args.n)) as recorder:
        result = run_sim(n=args.n, duration_s=args.duration, gamma_paper=args.gamma, bm=args.bm, seed=args.seed,
                         pwm=args.pwm, progress=progress, on_chunk=recorder.append)
    elapsed = time.perf_counter() - t0
    rrd = recorder.path
    png = sim_figure(result.trace, out / "sim.png")
    if args.json:
        print(_dump(dict(parameters=result.parameters, elapsed_s=elapsed, rrd=str(rrd), png=str(png),
                         actuators=result.rows)))
        return 0
    print(f"simulated {args.n} actuators x {args.duration:g} s (inverse dynamics + MRAC, gamma={args.gamma:g}, "
          f"b_m={args.bm:g}) in {elapsed:.1f} s")
    print(_table(result.rows, _SIM_COLUMNS))
    rms = [r["rms_model_deg"] for r in result.rows]
    print(f"RMS(x - x_m) over the population: median {sorted(rms)[len(rms) // 2]:.2f} deg, worst {max(rms):.2f} deg")
    print(f"wrote {rrd}\nwrote {png}")
    return 0


def _cmd_bench(args) -> int:
    from tentacle._bench import bench_sim

    sizes = tuple(int(s) for s in args.sizes.split(","))
    if any(s < 1 for s in sizes):
        raise ValueError(f"--sizes must be positive integers, got {args.sizes!r}")

    def show(row):
        if not args.json:
            print(f"N={row['n_actuators']:>5}: JAX {row['actuator_steps_per_s'] / 1e6:8.1f} M/s, "
                  f"NumPy {row['numpy_actuator_steps_per_s'] / 1e6:6.2f} M/s, ratio {row['ratio']:6.1f}x, "
                  f"compile {row['compile_s']:.2f} s, peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)

    report = bench_sim(sizes=sizes, duration_s=args.duration, numpy_duration_s=args.numpy_duration,
                       repeats=args.repeats, progress=show)
    if args.json:
        print(_dump(report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tentacle", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    exp = sub.add_parser("experiment", help="reproduce one of the paper's experiments in simulation")
    exp.add_argument("name", choices=["sine", "theta", "step", "knob"])
    exp.add_argument("--json", action="store_true", help="print machine-readable results")
    exp.add_argument("--out", metavar="DIR", help="write PNG figures into DIR")
    exp.add_argument("--seed", type=int, default=0)
    exp.add_argument("--duration", type=float, help="seconds per run (default: the experiment's)")
    exp.add_argument("--actuators", help="comma-separated named actuators, e.g. 1,2,3")
    exp.add_argument("--pwm", choices=["averaged", "switched"], default="averaged")
    exp.set_defaults(func=_cmd_experiment)

    sim = sub.add_parser("sim", help="simulate a heterogeneous population (the main job)")
    sim.add_argument("--n", type=int, default=64, help="number of actuators (default 64)")
    sim.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    sim.add_argument("--gamma", type=float, default=0.005, help="paper gamma, 1/(deg^2 s) (default 0.005)")
    sim.add_argument("--bm", type=float, default=100.0, help="reference-model gain b_m (default 100)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--pwm", choices=["averaged", "switched"], default="averaged")
    sim.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory (default {DEFAULT_OUT})")
    sim.add_argument("--json", action="store_true")
    sim.add_argument("--no-progress", action="store_true")
    sim.set_defaults(func=_cmd_sim)

    bench = sub.add_parser("bench", help="benchmarks (JSON with --json)")
    bench.add_argument("what", choices=["sim"])
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--sizes", default="1,64,1024,8192")
    bench.add_argument("--duration", type=float, default=30.0, help="JAX simulated seconds (default 30)")
    bench.add_argument("--numpy-duration", type=float, default=3.0, help="NumPy simulated seconds (default 3)")
    bench.add_argument("--repeats", type=int, default=3)
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv=None) -> int:
    from sims import configure_host_devices

    configure_host_devices()  # one XLA CPU device per core; must precede any JAX computation
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"tentacle: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
