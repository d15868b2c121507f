"""``tentacle experiment compare``: every adaptive law x scenario x feedforward (:func:`tentacle.compare`).

:func:`add_compare_args` adds the comparison's own flags to ``tentacle experiment``;
:func:`with_compare` wraps the experiment command so that ``compare`` runs here and the
paper's experiments refuse the comparison's flags.
"""

from __future__ import annotations

import json
import time

import segment
import sims
from segment.internal import ParameterError

from ._common import choice_list, describe, in_main_thread, interruptible, output_dir, output_file, progress_bar
from ._output import dump

#: The flag of each :func:`tentacle.compare` parameter (its errors name the flag).
_FLAGS = {"laws": "--laws", "scenarios": "--scenarios", "tuned": "--tuned", "held_out_seed": "--held-out-seed",
          "batch": "--batch", "duration_s": "--duration", "segments": "--segments", "seed": "--seed",
          "payload_switch_s": "--duration", "sine_duration_s": "--duration", "steps_duration_s": "--duration",
          "n_segments": "--segments", "payload_gain": "--payload-gain"}
#: The flags only ``compare`` takes (``dest`` -> flag).
_OWN = {"batch": "--batch", "tuned": "--tuned", "laws": "--laws", "scenarios": "--scenarios",
        "held_out_seed": "--held-out-seed", "segments": "--segments", "config": "--config", "identify": "--identify",
        "payload_gain": "--payload-gain"}


def add_compare_args(parser) -> None:
    """The flags of ``tentacle experiment compare`` (a group of the ``experiment`` parser)."""
    from .._compare import DEFAULT_BATCH, HELD_OUT_SEED, SCENARIOS
    from .._payload import PAYLOAD_GAIN_DEFAULT

    g = parser.add_argument_group("compare (every adaptive law x scenario x feedforward: docs/compare.md)")
    g.add_argument("--batch", type=int, metavar="N",
                   help=f"held-out tentacles per row of the tentacle scenarios (default {DEFAULT_BATCH}; 256 for the "
                        "p95 of record)")
    g.add_argument("--tuned", metavar="FILE", help="a description from `tentacle tune --write-config`: its per-segment "
                                                   "laws and gains add rows 'tuned'")
    g.add_argument("--laws", metavar="A,B", help=f"adaptive laws to compare (default all: {', '.join(segment.LAWS)})")
    g.add_argument("--scenarios", metavar="A,B", help=f"scenarios (default all: {', '.join(SCENARIOS)})")
    g.add_argument("--held-out-seed", type=int, metavar="SEED",
                   help=f"fabrication seed of the held-out tentacles (default {HELD_OUT_SEED}; `tentacle tune` "
                        "trains on other seeds)")
    g.add_argument("--segments", type=int, metavar="N", help="resize the tentacle to N segments")
    g.add_argument("--config", metavar="TOML", help="the tentacle description (default: the shipped one)")
    g.add_argument("--identify", action="store_true", default=None,
                   help="also rows 'two-channel, identified': each held-out tentacle identified from its first 5 s "
                        "through the coupled model (tentacle.fit_coupled), its plan made on its own fit")
    g.add_argument("--payload-gain", type=float, metavar="PER_S",
                   help="the coordinator's tip-payload estimate in the two-channel rows, gamma_p [1/s] (default "
                        f"{PAYLOAD_GAIN_DEFAULT:g}; 0: off; docs/concepts.md)")


def with_compare(otherwise):
    """The ``experiment`` command: ``compare`` here (:func:`cmd_compare`), the rest by
    ``otherwise``, which refuses the comparison's flags."""

    def command(args) -> int:
        if args.name == "compare":
            return cmd_compare(args)
        for dest, flag in _OWN.items():
            if getattr(args, dest, None) is not None:
                raise ValueError(f"{flag} is for `tentacle experiment compare`, not experiment {args.name}")
        return otherwise(args)

    return command


def _library_errors(fn, *args, **kwargs):
    """``fn`` with its :class:`segment.ParameterError` naming the flag (``--laws``) instead of the parameter."""
    try:
        return interruptible(fn, *args, **kwargs)
    except ParameterError as exc:
        flag = _FLAGS.get(exc.parameter)
        message = describe(exc)
        if flag is not None and message.startswith(exc.parameter):
            message = flag + message[len(exc.parameter):]
        raise ValueError(message) from None


def cmd_compare(args) -> int:
    """``tentacle experiment compare``: run :func:`tentacle.compare`, print the table (or one
    JSON document with ``--json``), and with ``--out DIR`` write ``compare.json`` and ``compare.md``."""
    from .._compare import SCENARIOS, compare, compare_table, targets_table

    if args.actuators is not None:
        raise ValueError("--actuators: experiment compare runs the paper's actuators (sine grid) and actuator 3 "
                         "(steps); drop --actuators")
    if sims.process_count() > 1:
        raise ValueError("experiment compare runs in one process (drop --processes and the job flags)")
    kwargs = dict(seed=args.seed, pwm=args.pwm, config=args.config, tuned=args.tuned, segments=args.segments,
                  identify=bool(args.identify))
    if args.laws is not None:
        kwargs["laws"] = choice_list("--laws", args.laws, segment.LAWS)
    if args.scenarios is not None:
        kwargs["scenarios"] = choice_list("--scenarios", args.scenarios, SCENARIOS)
    if args.batch is not None:
        kwargs["batch"] = args.batch
    if args.held_out_seed is not None:
        kwargs["held_out_seed"] = args.held_out_seed
    if args.payload_gain is not None:
        kwargs["payload_gain"] = args.payload_gain
    if args.duration is not None:  # every scenario's run
        kwargs.update(duration_s=args.duration, sine_duration_s=args.duration, steps_duration_s=args.duration)
    out = None
    if args.out:
        out = output_dir(args.out)
        for name in ("compare.json", "compare.md"):
            output_file(out / name, "--out")
    progress = None if args.json else in_main_thread(progress_bar())
    t0 = time.perf_counter()
    result = _library_errors(compare, progress=progress, **kwargs)
    elapsed = time.perf_counter() - t0
    payload = {**result.to_json(), "elapsed_s": elapsed}
    table = compare_table(result) + "\n\n" + targets_table(result)
    written = []
    if out is not None:
        (out / "compare.json").write_text(dump(payload) + "\n", encoding="utf-8")
        (out / "compare.md").write_text(table + "\n", encoding="utf-8")
        written = [str(out / "compare.json"), str(out / "compare.md")]
    if args.json:
        print(dump({**payload, "written": written}))
        return 0
    print(f"experiment compare: {len(result.rows)} rows in {elapsed:.1f} s (parameters: "
          f"{json.dumps(result.parameters)})")
    print(table)
    for row in result.not_run:
        print(f"not run: {row['scenario']} with {row['feedforward']} feedforward: {row['reason']}")
    for path in written:
        print(f"wrote {path}")
    return 0
