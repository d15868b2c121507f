"""``tentacle kin`` and ``tentacle ik``: forward and inverse kinematics of a tentacle description."""

from __future__ import annotations

import argparse
import math

from ._common import check_finite, interruptible
from ._output import dump as _dump


def _description_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="TOML", help="tentacle description (default: the shipped tentacle8)")
    p.add_argument("--json", action="store_true")


def add_kinematics_commands(sub) -> None:
    """The ``kin`` and ``ik`` subcommands."""
    kin = sub.add_parser("kin", help="forward kinematics (PCC) of a tentacle at given bending angles",
                         allow_abbrev=False)
    _description_args(kin)
    kin.add_argument("--angles", required=True, metavar="DEG,DEG,...",
                     help="one bending angle per segment [deg]; write --angles=-10,20,... when the first is negative")
    kin.set_defaults(func=_cmd_kin)

    ik = sub.add_parser("ik", help="inverse kinematics: bending angles that put the tip at a goal",
                        allow_abbrev=False)
    _description_args(ik)
    ik.add_argument("--tip", required=True, metavar="X,Y,Z",
                    help="tip goal [m], in the frame `tentacle kin` uses (--tip=-0.1,0,0.5 for a negative X)")
    ik.add_argument("--direction", metavar="X,Y,Z", help="optional goal for the tip's tangent (any length)")
    ik.set_defaults(func=_cmd_ik)


def _float_list(flag: str, text: str) -> list:
    """``"10,-5.5,0"`` -> ``[10.0, -5.5, 0.0]`` (finite); a clear error naming ``flag`` otherwise."""
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} must be comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{flag} must be finite numbers, got {text!r}")
    return values


def _cmd_kin(args) -> int:
    """Forward kinematics of a tentacle description at the given bending angles."""
    import jax
    import numpy as np

    from tentacle import read_tentacle, segment_frames

    tentacle = read_tentacle(args.config)
    angles_deg = np.asarray(_float_list("--angles", args.angles))
    n = tentacle.lengths_m.size
    if angles_deg.size != n:
        raise ValueError(f"--angles gives {angles_deg.size} angles; {tentacle.source} has {n} segments")
    q = np.radians(angles_deg)
    low, high = tentacle.ranges_rad.T
    outside = np.flatnonzero((q < low - 1e-12) | (q > high + 1e-12))
    if outside.size:
        i = int(outside[0])
        raise ValueError(f"--angles: segment {i} at {angles_deg[i]:g} deg is outside its range "
                         f"[{np.degrees(low[i]):g}, {np.degrees(high[i]):g}] deg")
    def frames_of(q):
        with jax.enable_x64(True):  # in the worker: JAX's precision setting is per thread
            return np.asarray(segment_frames(q, tentacle.lengths_m, tentacle.twists_rad))

    frames = interruptible(frames_of, q)
    if not np.isfinite(frames).all():
        raise ValueError("kin: the forward kinematics are not finite numbers (check the description's lengths)")
    payload = {"points": frames[:, :3, 3].tolist(),
               "tip_pose": {"position": frames[-1, :3, 3].tolist(), "rotation": frames[-1, :3, :3].tolist()},
               "angles_deg": angles_deg.tolist(), "lengths_m": tentacle.lengths_m.tolist(),
               "twists_rad": tentacle.twists_rad.tolist(), "config": tentacle.source}
    if args.json:
        print(_dump(payload))
    else:
        tip = ", ".join(f"{v * 1e3:.1f}" for v in payload["tip_pose"]["position"])
        print(f"{tentacle.name}: {n} segments; tip at ({tip}) mm")
        for i, point in enumerate(payload["points"]):
            label = "base" if i == 0 else f"end of segment {i - 1}"
            print(f"  {label:>18}: ({', '.join(f'{v * 1e3:8.1f}' for v in point)}) mm")
    return 0


def _cmd_ik(args) -> int:
    """Inverse kinematics of a tentacle description for one tip goal."""
    import jax
    import numpy as np

    from tentacle import read_tentacle, solve_ik

    tentacle = read_tentacle(args.config)
    goal = np.asarray(_float_list("--tip", args.tip))
    if goal.size != 3:
        raise ValueError(f"--tip takes X,Y,Z [m], got {goal.size} numbers")
    direction = None
    if args.direction:
        direction = np.asarray(_float_list("--direction", args.direction))
        if direction.size != 3 or not np.linalg.norm(direction) > 0:
            raise ValueError(f"--direction takes a nonzero X,Y,Z, got {args.direction!r}")
    low, high = tentacle.ranges_rad.T
    def solve():
        with jax.enable_x64(True):  # in the worker: JAX's precision setting is per thread
            return jax.device_get(jax.jit(solve_ik)(goal, tentacle.lengths_m, tentacle.twists_rad, low, high,
                                                    direction=direction))

    result = interruptible(solve)
    check_finite("ik", {"the residual": result.residual_m, **({"the direction error": result.direction_error}
                                                              if direction is not None else {}),
                        "the angles": 1.0 if np.isfinite(result.angles).all() else float("nan")})
    active = ([{"segment": int(i), "limit": "low"} for i in np.flatnonzero(result.at_low)]
              + [{"segment": int(i), "limit": "high"} for i in np.flatnonzero(result.at_high)])
    payload = {"angles_deg": np.degrees(result.angles).tolist(), "residual_m": float(result.residual_m),
               "reachable": bool(result.reachable), "active_limits": sorted(active, key=lambda a: a["segment"]),
               "tip_m": goal.tolist(), "config": tentacle.source}
    if direction is not None:
        payload["direction_error"] = float(result.direction_error)
    if args.json:
        print(_dump(payload))
        return 0
    verdict = "reached" if payload["reachable"] else "UNREACHABLE: the closest pose is"
    print(f"{tentacle.name}: tip goal ({', '.join(f'{v * 1e3:.1f}' for v in goal)}) mm {verdict} "
          f"{payload['residual_m'] * 1e3:.2f} mm away")
    print("angles [deg]: " + ", ".join(f"{a:.2f}" for a in payload["angles_deg"]))
    for a in payload["active_limits"]:
        print(f"  segment {a['segment']} is at its {a['limit']} limit")
    return 0


