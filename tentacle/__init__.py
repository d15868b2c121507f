"""Many segments acting as one tentacle: coordination, fitting front ends, CLI, visualization.

For now: the main simulation job (:func:`run_sim`), the benchmarks and the CLI.
Visualization (rerun, matplotlib) is imported lazily by the CLI, so importing
``tentacle`` does not import rerun.
"""

from ._sim import SimResult, run_sim

__all__ = ["SimResult", "run_sim"]
