"""How a run is cut into chunks that one compiled loop program runs, whatever the run's length.

A run of ``n_ticks`` ticks records the first tick of every block of ``every`` ticks. It is
cut into chunks of ``chunk_blocks`` blocks (for a progress bar, and to bound the records
held on the device); the last chunk may be shorter, and its last block too. The loop
program takes each chunk's block count and last block's ticks as traced values, and
records into a fixed number of rows (its capacity), so one program runs every chunk of
a run, and runs of similar lengths share it. :func:`sims.rollout` and the tentacle
rollout cut their runs the same way (``sims.internal``).
"""

from __future__ import annotations

from segment.internal import round_up_size

#: A chunk program holds up to this many blocks rounded up to a power of two, and beyond it
#: to a multiple of it, so runs of similar lengths share one compiled program.
CAPACITY_STEP = 256


def chunk_capacity(blocks: int) -> int:
    """The record rows of the program that runs chunks of ``blocks`` blocks: the next power
    of two up to :data:`CAPACITY_STEP`, else the next multiple of it. A few programs then
    serve all the run lengths of a session; the unused rows cost device memory only (up to
    twice the records of a short run, at most ``CAPACITY_STEP - 1`` rows more beyond)."""
    return round_up_size(blocks, CAPACITY_STEP)


def chunk_plan(n_ticks: int, every: int, chunk_blocks: int) -> list:
    """``[(blocks, ticks of the last block), ...]``: chunks of ``chunk_blocks`` blocks of
    ``every`` ticks covering exactly ``n_ticks`` ticks (the last block may be shorter)."""
    total_blocks = -(-n_ticks // every)
    last_ticks = n_ticks - (total_blocks - 1) * every
    plan = []
    for start in range(0, total_blocks, chunk_blocks):
        blocks = min(chunk_blocks, total_blocks - start)
        plan.append((blocks, last_ticks if start + blocks == total_blocks else every))
    return plan


#: A run in one chunk gets at least this many record cells (rows x actuators; 1.5 MB for the
#: six signals), so that the short runs of a small population all share one program.
MIN_RECORD_CELLS = 1 << 16


def plan_capacity(plan: list, n_actuators: int = 1) -> int:
    """The record rows of the one program that runs every chunk of ``plan``.

    A run in one chunk gets a rounded-up capacity (:func:`chunk_capacity`), and at least
    the rows that :data:`MIN_RECORD_CELLS` gives ``n_actuators`` (a power of two, at most
    :data:`CAPACITY_STEP`): 8 actuators record up to 256 rows, 6.4 s at 40 Hz, in one
    program, 8192 at least 8. A run in several chunks keeps its chunks' size, so that each
    chunk's valid rows come first and the unused ones, the last chunk's, only at the end
    of the records.
    """
    if len(plan) > 1:
        return plan[0][0]
    floor = 1 << max(0, (MIN_RECORD_CELLS // max(1, n_actuators)).bit_length() - 1)
    return chunk_capacity(max(plan[0][0], min(floor, CAPACITY_STEP)))
