"""PNG figures of the paper's experiments and of simulation runs (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from segment import DEG_PER_RAD as _DEG_PER_RAD  # noqa: E402
from segment import rad_to_deg  # noqa: E402
from segment.internal import atomic_path  # noqa: E402


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return path


def sine_figures(result, out_dir) -> list:
    """Fig. 3 (RMS bars per actuator, frequency, gamma) and Fig. 2 (example trajectories)."""
    p = result.parameters
    rows = result.results
    actuators, freqs, gammas = p["actuators"], p["freqs_hz"], p["gammas_paper"]
    fig, axes = plt.subplots(1, len(actuators), figsize=(4.2 * len(actuators), 3.4), sharey=True, squeeze=False)
    width = 0.8 / len(gammas)
    for ax, name in zip(axes[0], actuators):
        for k, g in enumerate(gammas):
            sel = [r for r in rows if r["actuator"] == name and r["gamma_paper"] == g]
            ax.bar(np.arange(len(freqs)) + (k - (len(gammas) - 1) / 2) * width, [r["rms_deg_mean"] for r in sel],
                   width, yerr=[r["rms_deg_std"] for r in sel], label=f"gamma={g:g}", capsize=2)
        ax.set_xticks(np.arange(len(freqs)), [f"{f:g} Hz" for f in freqs])
        ax.set_title(f"actuator {name}")
    axes[0, 0].set_ylabel("RMS(x - x_m) [deg]")
    axes[0, -1].legend(fontsize=7)
    paths = [_save(fig, Path(out_dir) / "sine_rms.png")]

    trace, grid = result.traces["trace"], result.traces["grid"]
    fig, axes = plt.subplots(len(freqs), 1, figsize=(8, 2.3 * len(freqs)), squeeze=False)
    for ax, f in zip(axes[:, 0], freqs):
        for g, style in ((0.0, ":"), (0.005, "-")):
            idx = next((i for i, row in enumerate(grid) if row[0] == actuators[0] and row[1] == f and row[2] == g
                        and row[3] == 0), None)
            if idx is None:
                continue
            ax.plot(trace.t, rad_to_deg(trace.x[idx]), style, label=f"x, gamma={g:g}")
            if g == 0.005:
                ax.plot(trace.t, rad_to_deg(trace.x_m[idx]), "k--", lw=0.8, label="x_m")
        ax.set_xlim(0, min(trace.t[-1], 4.0 / f))
        ax.set_ylabel(f"{f:g} Hz [deg]")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    paths.append(_save(fig, Path(out_dir) / "sine_trajectories.png"))
    return paths


def theta_figures(result, out_dir) -> list:
    """Fig. 4: theta over time with the model and plant angles."""
    trace = result.traces["trace"]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    a0.plot(trace.t, rad_to_deg(trace.x[0]), label="x")
    a0.plot(trace.t, rad_to_deg(trace.x_m[0]), "k--", lw=0.8, label="x_m")
    a0.set_ylabel("angle [deg]")
    a0.legend(fontsize=7)
    a1.plot(trace.t, trace.theta[0])
    a1.set_ylabel("theta [-]")
    a1.set_xlabel("t [s]")
    a1.set_xlim(0, min(trace.t[-1], 10.0))
    return [_save(fig, Path(out_dir) / "theta.png")]


def step_figures(result, out_dir) -> list:
    """Fig. 5/6 (step responses, open loop vs MRAC) and Fig. 7 (steady-state theta)."""
    trace, grid = result.traces["trace"], result.traces["grid"]
    actuators, steps = result.parameters["actuators"], result.parameters["steps_deg"]
    fig, axes = plt.subplots(len(actuators), len(steps), figsize=(2.4 * len(steps), 2.0 * len(actuators)),
                             sharex=True, squeeze=False)
    for i, row in enumerate(grid):
        ax = axes[actuators.index(row[0]), steps.index(row[1])]
        ax.plot(trace.t, rad_to_deg(trace.x[i]), lw=0.8, label=row[2])
        if row[2] == "mrac":
            ax.plot(trace.t, rad_to_deg(trace.x_m[i]), "k--", lw=0.6, label="x_m")
            ax.axhline(row[1], color="gray", lw=0.5)
        ax.set_title(f"act {row[0]}, {row[1]:+g} deg", fontsize=8)
    axes[0, 0].legend(fontsize=6)
    paths = [_save(fig, Path(out_dir) / "step_responses.png")]
    fig, ax = plt.subplots(figsize=(6, 3))
    for name in actuators:
        sel = [r for r in result.results if r["actuator"] == name and r["controller"] == "mrac"]
        ax.plot([r["step_deg"] for r in sel], [r["ss_theta"] for r in sel], "o-", label=f"actuator {name}")
    ax.set_xlabel("step [deg]")
    ax.set_ylabel("steady-state theta")
    ax.legend(fontsize=7)
    paths.append(_save(fig, Path(out_dir) / "step_theta.png"))
    return paths


def knob_figures(result, out_dir) -> list:
    """Fig. 8/9: knob reference, model and plant for each gamma."""
    trace = result.traces["trace"]
    gammas = result.parameters["gammas_paper"]
    fig, axes = plt.subplots(len(gammas), 1, figsize=(9, 2.3 * len(gammas)), sharex=True, squeeze=False)
    for i, (ax, g) in enumerate(zip(axes[:, 0], gammas)):
        ax.plot(trace.t, rad_to_deg(trace.reference[i]), color="gray", lw=0.8, label="x_d (knob)")
        ax.plot(trace.t, rad_to_deg(trace.x_m[i]), "k--", lw=0.8, label="x_m")
        ax.plot(trace.t, rad_to_deg(trace.x[i]), lw=0.9, label="x")
        ax.set_ylabel(f"gamma={g:g} [deg]")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    return [_save(fig, Path(out_dir) / "knob.png")]


def sim_figure(trace, path, max_lines: int = 8) -> Path:
    """Tracking of the first few actuators of a ``tentacle sim`` run, and every theta."""
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for i in range(min(max_lines, trace.x.shape[0])):
        a0.plot(trace.t, rad_to_deg(trace.x[i]), lw=0.7)
    a0.plot(trace.t, rad_to_deg(trace.x_m[0]), "k--", lw=0.8, label="x_m (actuator 0)")
    a0.set_ylabel("angle [deg]")
    a0.legend(fontsize=7)
    a1.plot(trace.t, trace.theta.T, lw=0.4)
    a1.set_ylabel("theta [-]")
    a1.set_xlabel("t [s]")
    return _save(fig, path)


FIGURES = {"sine": sine_figures, "theta": theta_figures, "step": step_figures, "knob": knob_figures}


def tentacle_figure(t, backbones, tips, goal, q, x_d, path, instants: int = 5) -> Path:
    """The report figure of a tentacle run: its shape at a few instants (side and top views),
    the tip path against the goal, and each segment's tracking error ``q - x_d`` [deg].

    ``backbones`` ``(R, S, P, 3)``, ``tips`` and ``goal`` ``(R, 3)`` [m], ``q`` and ``x_d``
    ``(R, S)`` [rad], at times ``t`` ``(R,)``.
    """
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    shape_ax, path_ax, err_ax = axes
    n_seg = backbones.shape[1]
    colors = plt.get_cmap("tab10")(np.arange(n_seg) % 10)
    picks = np.linspace(0, len(t) - 1, instants).round().astype(int)
    for k, r in enumerate(picks):
        alpha = 0.35 + 0.65 * k / max(1, instants - 1)
        for i in range(n_seg):
            pts = backbones[r, i]
            shape_ax.plot(pts[:, 0], -pts[:, 2], color=colors[i], alpha=alpha, lw=2)
        shape_ax.annotate(f"{t[r]:.0f} s", (tips[r, 0], -tips[r, 2]), fontsize=7)
    shape_ax.set_aspect("equal")
    shape_ax.set_xlabel("x [m]")
    shape_ax.set_ylabel("-z [m] (hanging down)")
    shape_ax.set_title("shape at a few instants (side view)")
    ok = np.all(np.isfinite(goal), axis=1)
    path_ax.plot(goal[ok, 0] * 1e3, goal[ok, 1] * 1e3, color="0.5", lw=2, label="goal")
    path_ax.plot(tips[:, 0] * 1e3, tips[:, 1] * 1e3, color="C1", lw=1, label="tip")
    path_ax.set_aspect("equal")
    path_ax.set_xlabel("x [mm]")
    path_ax.set_ylabel("y [mm]")
    path_ax.set_title("tip path against the goal (top view)")
    path_ax.legend(fontsize=8)
    for i in range(n_seg):
        err_ax.plot(t, rad_to_deg(q[:, i] - x_d[:, i]), color=colors[i], lw=0.8, label=f"segment {i}")
    err_ax.set_xlabel("t [s]")
    err_ax.set_ylabel("q - x_d [deg]")
    err_ax.set_title("tracking error per segment")
    err_ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


def plot_fit(report, path, max_series: int = 12) -> Path:
    """Data against the fitted responses of a :class:`tentacle.FitReport`, one panel per segment
    (up to ``max_series``), as a PNG at ``path``."""
    from .._fit import fitted_response

    by_segment = {f.segment: f for f in report.fits}
    shown = report.series[:max_series]
    fig, axes = plt.subplots(len(shown), 1, figsize=(8, 2.2 * len(shown)), squeeze=False, sharex=True)
    for ax, s in zip(axes[:, 0], shown, strict=True):
        fit = by_segment[s.segment]
        ax.plot(s.t - s.t[0], s.x * _DEG_PER_RAD, ".", ms=2, color="0.5", label="data")
        ax.plot(s.t - s.t[0], fitted_response(fit, s) * _DEG_PER_RAD, "-", color="C3",
                label=f"fit: a1={fit.a1:.0f}, a2={fit.a2:.0f}, b={fit.b:.1f}, delay={fit.delay_s * 1e3:.0f} ms")
        ax.set_ylabel(f"seg {s.segment}\nangle [deg]")
        ax.legend(loc="lower right", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
