"""Visualization: rerun recordings and matplotlib figures; the only importers of either.

Both are imported on first use of a name here, so ``import tentacle.viz`` costs nothing and a
process that never draws never loads them.

* rerun: :func:`write_trace_rrd` (independent actuators), :func:`write_tentacle_rrd` (the
  tentacle in 3D with its time series), :class:`TraceRecorder` (a long run streamed chunk by
  chunk), :class:`TelemetryRecorder` (a deployment's telemetry, ``tentacle record``).
* matplotlib: the paper's figures (:data:`FIGURES`: ``sine``, ``theta``, ``step``, ``knob``),
  :func:`sim_figure`, :func:`tentacle_figure`, :func:`plot_fit`.
"""

_LAZY = {
    "SEGMENT_COLORS": "._rerun",
    "TENTACLE_SIGNALS": "._rerun",
    "TelemetryRecorder": "._rerun",
    "TraceRecorder": "._rerun",
    "write_tentacle_rrd": "._rerun",
    "write_trace_rrd": "._rerun",
    "FIGURES": "._figures",
    "knob_figures": "._figures",
    "plot_fit": "._figures",
    "sim_figure": "._figures",
    "sine_figures": "._figures",
    "step_figures": "._figures",
    "tentacle_figure": "._figures",
    "theta_figures": "._figures",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted(_LAZY)
