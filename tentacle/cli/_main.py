"""The ``tentacle`` command line: experiments, the main simulation job, system identification, benchmarks."""

from __future__ import annotations

import argparse
import functools
import os
import re
import signal
import sys
import warnings
from pathlib import Path

import segment
import segment.firmware
import sims

from .._compile import trim_compilation_cache_now_and_then
from .._processes import EXIT_INTERRUPTED, EXIT_TERMINATED, WorkerError, add_job_args, join_job
from ._actuators import add_bench_fit_args, add_bench_sim_args, cmd_experiment, cmd_fit, cmd_sim_actuators
from ._common import DEFAULT_OUT, INTERRUPT_NOTE, describe
from ._compare import add_compare_args, with_compare
from ._deploy import add_deploy_commands
from ._deploy_bench import add_deploy_bench_commands
from ._kinematics import add_kinematics_commands
from ._tentacle import add_bench_grad, add_bench_tentacle, add_tentacle_sim_args, add_view_command, run_tentacle_command
from ._tune import add_tune_command


def _cmd_sim(args) -> int:
    """``tentacle sim``: the tentacle (the main job), or ``--actuators N`` independent ones."""
    return cmd_sim_actuators(args) if args.actuators is not None else run_tentacle_command(args)


class _Parser(argparse.ArgumentParser):
    """argparse's own complaints (an unknown flag, ``--segments x``) in the commands' one-line
    form, ``tentacle: error: ...`` and exit 2, naming the flag and the value (argparse would
    print the usage first). Subcommands' parsers are of the same class (``add_subparsers``)."""

    def error(self, message):
        self.exit(2, f"tentacle: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``tentacle`` argument parser: every command and its flags (no JAX work is done here)."""
    # No abbreviations: `bench sim --n 3` must not silently mean --numpy-duration 3.
    parser = _Parser(prog="tentacle", description=__doc__, allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True)

    exp = sub.add_parser("experiment", help="reproduce one of the paper's experiments in simulation", allow_abbrev=False)
    exp.add_argument("name", choices=[*sims.EXPERIMENTS, "ident", "compare"],
                     help="ident: the Sec. III step identification (writes ident-steps.csv into --out); compare: "
                          "every adaptive law x scenario x feedforward (writes compare.json, compare.md into --out)")
    exp.add_argument("--json", action="store_true", help="print machine-readable results")
    exp.add_argument("--out", metavar="DIR", help="write PNG figures into DIR")
    exp.add_argument("--seed", type=int, default=0)
    exp.add_argument("--duration", type=float, help="seconds per run (default: the experiment's)")
    exp.add_argument("--actuators", help="comma-separated named actuators, e.g. 1,2,3")
    exp.add_argument("--pwm", choices=sims.PWM_MODES, default=sims.PWM_MODES[0])
    add_compare_args(exp)
    add_job_args(exp)
    exp.set_defaults(func=with_compare(cmd_experiment))

    sim = sub.add_parser("sim", help="simulate the tentacle (the main job), or --actuators N independent ones",
                         allow_abbrev=False)
    add_tentacle_sim_args(sim)
    sim.add_argument("--actuators", type=int, metavar="N",
                     help="simulate N independent actuators on knob references instead (the population job)")
    sim.add_argument("--duration", type=float, help="simulated seconds (default 20 for the tentacle, 60 with "
                                                    "--actuators)")
    sim.add_argument("--gamma", type=float, help="paper gamma, 1/(deg^2 s) (default: the description's; 0.005 "
                                                 "with --actuators)")
    sim.add_argument("--bm", type=float, help="reference-model gain b_m of every segment (default: the "
                                              f"description's; {segment.BM_STEP_PAPER:g} with --actuators)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--pwm", choices=sims.PWM_MODES, default=sims.PWM_MODES[0])
    sim.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory (default {DEFAULT_OUT})")
    sim.add_argument("--json", action="store_true")
    sim.add_argument("--no-progress", action="store_true")
    add_job_args(sim)
    sim.set_defaults(func=_cmd_sim)

    fit = sub.add_parser("fit", help="fit a1, a2, b (and dead time) per segment from trace files", allow_abbrev=False)
    fit.add_argument("files", nargs="+", metavar="FILE", help="traces: CSV or NPZ with t,u,x,segment[,experiment]")
    fit.add_argument("--model", choices=segment.MODEL_NAMES, default="step",
                     help="step: eq. 2-3 on step responses (the paper's); output-error: any input (default step)")
    fit.add_argument("--delay", action=argparse.BooleanOptionalAction, default=True,
                     help="estimate the dead time (default); --no-delay holds it at 0, as eq. 2 is printed")
    fit.add_argument("--asymmetric", action="store_true", help="separate gains for positive and negative input")
    fit.add_argument("--loss", choices=segment.LOSSES, default=segment.LOSSES[0],
                     help="huber: robust to sensor glitches (optax L-BFGS on the Huber loss; default squared)")
    fit.add_argument("--degrees", action="store_true", help="the x column is in degrees (converted on reading)")
    fit.add_argument("--plot", metavar="PNG", help="plot data against the fitted responses")
    fit.add_argument("--write-config", metavar="TOML", help="write fitted plants + reference model as TOML")
    fit.add_argument("--write-description", metavar="TOML",
                     help="write a tentacle description: --config's (default: the shipped tentacle8) with each "
                          "fitted segment's plant replaced by its fit, for tentacle tune / sim / demo --config")
    fit.add_argument("--config", metavar="TOML", help="the description --write-description starts from")
    fit.add_argument("--json", action="store_true")
    fit.set_defaults(func=cmd_fit)

    add_kinematics_commands(sub)
    add_view_command(sub)
    add_tune_command(sub)

    bench = sub.add_parser("bench", help="benchmarks (JSON with --json)", allow_abbrev=False)
    which = bench.add_subparsers(dest="what", required=True)
    add_bench_sim_args(which.add_parser("sim", help="closed-loop throughput: JAX against NumPy, side by side",
                                     allow_abbrev=False))
    add_bench_fit_args(which.add_parser("fit", help="the batched step fit against SciPy's loop, side by side",
                                     allow_abbrev=False))
    add_bench_tentacle(which)
    add_bench_grad(which)
    add_deploy_commands(sub)
    add_deploy_bench_commands(which)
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


def use_compilation_cache() -> None:
    """Keep compiled programs on disk, so a second ``tentacle fit`` does not recompile
    (``docs/benchmarks.md`` has the measured saving), the least recently used removed past
    :data:`tentacle._compile.CACHE_MAX_BYTES` (looked at hourly). Not for ``bench``, whose
    compile times must be real."""
    import jax

    path = compilation_cache_dir()
    if path is None:
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every program, the small ones too: a command compiles dozens of them (population
    # draws, its setup, eager steps), each reading back in less time than it compiles.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    trim_compilation_cache_now_and_then(path)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that outputs are closed as on Ctrl-C. A
    ``BaseException`` like ``KeyboardInterrupt``: libraries that catch ``Exception`` (rerun's
    logging calls do) must not swallow it."""


def on_sigterm(signum, frame):
    """SIGTERM as an exception (:class:`Terminated`), so that a command ends as on Ctrl-C (exit 143)."""
    raise Terminated()


def _external_errors() -> tuple:
    """User-facing failures of what the commands drive: zenoh (a port in use, a refused login),
    the firmware build (no C compiler), and a tool the command runs (valgrind)."""
    import subprocess

    import zenoh

    return (zenoh.ZError, segment.firmware.FirmwareBuildError, subprocess.CalledProcessError)


#: Set when this process is a worker of a job of several processes.
_IN_JOB: list = []


def main(argv=None) -> int:
    """The command; a worker of a job that fails leaves at once (see ``finish_worker``), and so
    does the program (``argv`` from the command line) after Ctrl-C or SIGTERM: XLA may still be
    compiling or running in a thread (a worker :func:`tentacle.cli._common.interruptible` left),
    and the interpreter's shutdown under it can crash (exit 134 or 139 measured, not 143)."""
    _IN_JOB.clear()
    status = _main(argv)
    if _IN_JOB:
        from .._processes import finish_worker

        return finish_worker(status)
    if argv is None and status in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


#: A value that starts with a minus sign and a digit: a negative number or a list of numbers.
_NEGATIVE_VALUE = re.compile(r"-\d[\d.eE+-]*(,\s*-?[\d.eE+-]+)*")


def join_negative_values(argv: list) -> list:
    """``--angles -10,20`` as ``--angles=-10,20``: argparse takes a value that starts with ``-``
    for an option unless it is a single number, so a list whose first value is negative
    would otherwise fail with "expected one argument"."""
    out = []
    for token in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and _NEGATIVE_VALUE.fullmatch(token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def _main(argv=None) -> int:
    from .._processes import pin_to_core

    pin_to_core()  # a worker of a --processes job: its own core, before JAX starts any thread
    sims.configure_host_devices()  # one XLA CPU device per core; must precede any JAX computation
    parser = build_parser()
    argv = join_negative_values(sys.argv[1:] if argv is None else list(argv))
    args = parser.parse_args(argv)
    if args.command != "bench":
        use_compilation_cache()
    previous = signal.signal(signal.SIGTERM, on_sigterm)
    # Python leaves SIGINT ignored when its parent ignored it (a shell's background job, a
    # test runner's worker): then Ctrl-C or `kill -INT PID` would do nothing and the run
    # would go on. Stopping on it is this command's documented behaviour, so install it.
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    INTERRUPT_NOTE.clear()
    previous_show = warnings.showwarning
    try:
        warnings.showwarning = functools.partial(_show_warning, previous_show)
        status = join_job(args, argv, _IN_JOB)
        return args.func(args) if status is None else status
    # TraceError, DescriptionError, WireError are ValueErrors
    except (ValueError, OSError, WorkerError, *_external_errors()) as exc:
        print(f"tentacle: error: {describe(exc)}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated) as exc:
        what = "interrupted" if isinstance(exc, KeyboardInterrupt) else "terminated"
        note = f" after {INTERRUPT_NOTE[0]}" if INTERRUPT_NOTE else ""
        print(f"\ntentacle: {what}{note}", file=sys.stderr)
        return EXIT_INTERRUPTED if isinstance(exc, KeyboardInterrupt) else EXIT_TERMINATED
    finally:
        warnings.showwarning = previous_show
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)


def _show_warning(otherwise, message, category, filename, lineno, file=None, line=None) -> None:
    """What the library tells a user (a trace row left out) as one line, like its errors;
    other warnings as ``otherwise`` (the display in place before) shows them."""
    if issubclass(category, segment.TraceWarning):
        print(f"tentacle: warning: {message}", file=sys.stderr)
    else:
        otherwise(message, category, filename, lineno, file, line)


if __name__ == "__main__":
    sys.exit(main())
