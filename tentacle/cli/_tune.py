"""``tentacle tune``: per-segment gains tuned by gradient through the coupled closed loop."""

from __future__ import annotations

import sys

from segment import LAWS, ParameterError

from ._common import (
    INTERRUPT_NOTE,
    check_distinct_paths,
    check_finite,
    in_main_thread,
    interruptible,
    output_file,
    table,
)
from ._output import dump

#: The flag each of :func:`tentacle.tune`'s parameters is given by (same units).
TUNE_FLAGS = {"train": "--train", "batch": "--batch", "held_out": "--held-out", "validate": "--validate",
              "iterations": "--iterations", "duration_s": "--duration", "seed": "--seed", "law": "--law",
              "learning_rate": "--learning-rate", "plateau": "--plateau", "segments": "--segments",
              "n_segments": "--segments", "window": "--window"}


def add_tune_command(sub) -> None:
    """Register ``tentacle tune`` on the subcommands ``sub``."""
    p = sub.add_parser("tune", help="tune each segment's gains (gamma, b_m, the law's) by gradient through the "
                                    "coupled closed loop", allow_abbrev=False)
    p.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped 8-segment one)")
    p.add_argument("--law", choices=LAWS, default="combined", help="the adaptive law to tune (default combined)")
    p.add_argument("--train", type=int, default=64, metavar="N", help="training tentacles (default 64)")
    p.add_argument("--batch", type=int, default=16, metavar="N",
                   help="training tentacles per Adam step, the training set reshuffled each pass (default 16; "
                        "the plateau and the kept gains judged on a whole pass's mean loss)")
    p.add_argument("--held-out", type=int, default=256, metavar="N",
                   help="held-out tentacles scored before and after, over the whole path (default 256; 0: none)")
    p.add_argument("--validate", type=int, default=0, metavar="N",
                   help="validation tentacles scored each iteration to keep the best iterate (default 0: by the "
                        "training loss)")
    p.add_argument("--iterations", type=int, default=16, metavar="N", help="the most Adam steps (default 16)")
    p.add_argument("--duration", type=float, default=8.0, metavar="S",
                   help="training horizon [s], the first part of the 20 s path (default 8)")
    p.add_argument("--learning-rate", type=float, default=0.08, help="Adam's, on the log gains (default 0.08)")
    p.add_argument("--plateau", type=float, default=0.005,
                   help="stop when 4 iterations improve the best loss by less than this fraction (default 0.005)")
    p.add_argument("--plant", choices=("distributed", "full", "gravity", "none"), default="full",
                   help="the simulated coupling of the training loss (default full: the lumped model the "
                        "coordinator plans on, whose gradient compiles in minutes; distributed, the masses along "
                        "the arcs, compiles for about 40 min); the held-out tentacles run on the distributed plant")
    p.add_argument("--seed", type=int, default=0,
                   help="training seed (fabrication and sensor noise; default 0); the held-out tentacles are "
                        "always tentacle.HELD_OUT_SEED's, which this may not be")
    p.add_argument("--segments", type=int, metavar="N", help="use N segments (the first N; more repeat the last)")
    p.add_argument("--write-config", metavar="OUT", help="write the tuned description (laws and gains) as TOML")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_tune)


def _flagged(exc: ParameterError) -> ValueError:
    message, name = str(exc), exc.parameter
    flag = TUNE_FLAGS.get(name)
    if flag is not None and message.startswith(name):
        message = flag + message[len(name):]
    return ValueError(message)


def _show_progress(stream=None):
    def show(event):
        out = stream or sys.stderr  # at the call: a stream swapped since (a test's capture) is the one
        if event["stage"] == "iteration":
            done, total = event["iteration"] + 1, event["iterations"]
            bar = "#" * int(20 * done / total)
            val = "" if event["validation_mm2"] is None else f"  validation {event['validation_mm2']:.2f}"
            if event.get("pass_loss_mm2") is not None and event["pass_loss_mm2"] != event["loss_mm2"]:
                val = f"  pass mean {event['pass_loss_mm2']:.2f}" + val
            out.write(f"[{bar:<20}] iteration {done}/{total}  loss {event['loss_mm2']:.2f} mm^2 (tracking "
                         f"{event['tracking_mm2']:.2f}){val}  {event['elapsed_s']:.1f} s\n")
        elif event["stage"] == "held-out":
            out.write(f"held-out {event['which']}: median {event['median_mm']:.2f} mm, p95 {event['p95_mm']:.2f} "
                         f"mm  {event['elapsed_s']:.1f} s\n")
        out.flush()

    return show


def cmd_tune(args) -> int:
    """``tentacle tune``: tune, report (a table, or ``--json``), and ``--write-config``."""
    from tentacle import tune, write_tentacle

    out = None
    if args.write_config:
        out = output_file(args.write_config, "--write-config")
        check_distinct_paths({"--write-config": out}, {"--config": args.config})
    progress = None if (args.json or args.no_progress) else in_main_thread(_show_progress())
    INTERRUPT_NOTE[:] = ["tuning; nothing was written"]
    try:
        result = interruptible(tune, args.config, law=args.law, train=args.train, batch=args.batch, held_out=args.held_out,
                               validate=args.validate, iterations=args.iterations, duration_s=args.duration,
                               learning_rate=args.learning_rate, plateau=args.plateau, seed=args.seed, plant=args.plant,
                               segments=args.segments, progress=progress)
    except ParameterError as exc:
        raise _flagged(exc) from None
    s = result.summary
    check_finite("tune", {"the loss": result.history[result.best_iteration]["loss_mm2"],
                          **{f"the held-out {k} median": s["held_out"][k]["median_mm"]
                             for k in ("before", "after") if k in s["held_out"]}})
    if out is not None:
        name = result.tentacle.name
        write_tentacle(result.tentacle._replace(name=name if name.endswith("-tuned") else f"{name}-tuned"), out)
        s = dict(s, wrote=str(out))
    INTERRUPT_NOTE.clear()
    if args.json:
        print(dump(s))
        return 0
    print(f"tuned {', '.join(s['tuned'])} per segment for the {s['law']} law on {s['train']} tentacles "
          f"({s['batch']} a step, {s['plant']} plant, {s['trajectory']}, first {s['duration_s']:g} s): "
          f"{s['iterations']} iterations "
          f"({s['stop_reason']}), kept iteration {s['best_iteration']}, in {s['wall_s']:.1f} s")
    rows = [dict(segment=i, **{k: v[i] for k, v in s["gains"].items()}) for i in range(len(s["gains"][s["tuned"][0]]))]
    print(table(rows, [("segment", "segment", "{}")] + [(k, k, "{:.4g}") for k in s["tuned"]]))
    h = s["held_out"]
    if "before" in h:
        print(table([dict(when=k, median=h[k]["median_mm"], p95=h[k]["p95_mm"]) for k in ("before", "after")],
                    [("when", f"{h['tentacles']} held-out", "{}"), ("median", "tip RMS median [mm]", "{:.2f}"),
                     ("p95", "tip RMS p95 [mm]", "{:.2f}")]))
    if out is not None:
        print(f"wrote {out}")
    return 0
