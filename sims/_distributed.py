"""One simulation across several processes (and hosts): JAX's multi-controller runtime.

Every process runs the same program. :func:`initialize_processes` joins them through
``jax.distributed`` (gloo collectives on CPU), after which ``jax.devices()`` is the
global list of every process's devices and :func:`sims.rollout` builds its mesh over
all of them: each process holds and simulates only its own shard of the population,
and the per-actuator metrics are gathered so that every process sees them all.

A process group is named by three values, given as flags (``tentacle sim --coordinator
HOST:PORT --num-processes P --process-id I``) or in the environment:

==========================  ======================================================
``TENTACLE_COORDINATOR``    ``host:port`` of process 0's coordination service
``TENTACLE_NUM_PROCESSES``  how many processes the job has
``TENTACLE_PROCESS_ID``     this process's index, ``0 .. P-1``
==========================  ======================================================

Start the same command with the same arguments on every host, each with its own id;
``tentacle ... --processes P`` does exactly that on one host, pinning each process to
its own core.
"""

from __future__ import annotations

import os
from typing import NamedTuple

ENV_COORDINATOR = "TENTACLE_COORDINATOR"
ENV_NUM_PROCESSES = "TENTACLE_NUM_PROCESSES"
ENV_PROCESS_ID = "TENTACLE_PROCESS_ID"
#: Where process 0 binds the coordination service (default: every interface, as a job
#: across hosts needs); ``tentacle ... --processes P`` sets it to 127.0.0.1.
ENV_BIND = "TENTACLE_COORDINATOR_BIND"
#: Seconds without a heartbeat after which the coordination service declares a process
#: dead and the others fail. JAX's default (100 s) would let a dead host hold a job that long;
#: much less fails healthy jobs on a loaded machine, whose heartbeats then come late (10 s did,
#: once, with the two cores shared four ways). On one host the launcher sees a dead worker at
#: once by its PID, so this bounds only the cross-host case.
HEARTBEAT_TIMEOUT_S = 30
#: Seconds the processes wait for one another to join.
JOIN_TIMEOUT_S = 120
#: Seconds a process that is done waits at exit for the others (JAX's default is 300 s).
SHUTDOWN_TIMEOUT_S = 30


class ProcessGroup(NamedTuple):
    """Where this process sits in a multi-process job."""

    coordinator: str
    num_processes: int
    process_id: int


def process_group(coordinator: str | None = None, num_processes: int | None = None,
                  process_id: int | None = None, environ=None) -> ProcessGroup | None:
    """The group named by the arguments, else by ``TENTACLE_*`` variables; ``None`` for a
    single-process run. ``ValueError`` when only some of the three are given or one is bad."""
    environ = os.environ if environ is None else environ
    values = {"coordinator": coordinator if coordinator is not None else environ.get(ENV_COORDINATOR),
              "num_processes": num_processes if num_processes is not None else environ.get(ENV_NUM_PROCESSES),
              "process_id": process_id if process_id is not None else environ.get(ENV_PROCESS_ID)}
    given = {k for k, v in values.items() if v is not None and str(v) != ""}
    if not given:
        return None
    if len(given) < 3:
        missing = ", ".join(sorted(set(values) - given))
        raise ValueError(f"a multi-process run needs the coordinator address, the number of processes and the "
                         f"process id; missing: {missing} (flags --coordinator, --num-processes, --process-id "
                         f"or {ENV_COORDINATOR}, {ENV_NUM_PROCESSES}, {ENV_PROCESS_ID})")
    host, sep, port = str(values["coordinator"]).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"the coordinator address must be HOST:PORT, got {values['coordinator']!r}")
    try:
        count, index = int(values["num_processes"]), int(values["process_id"])
    except (TypeError, ValueError):
        raise ValueError(f"the number of processes and the process id must be integers, got "
                         f"{values['num_processes']!r} and {values['process_id']!r}") from None
    if count < 1:
        raise ValueError(f"the number of processes must be >= 1, got {count}")
    if not 0 <= index < count:
        raise ValueError(f"the process id must be in 0..{count - 1}, got {index}")
    return ProcessGroup(str(values["coordinator"]), count, index)


def initialize_processes(group: ProcessGroup, environ=None) -> None:
    """Join ``group`` (``jax.distributed.initialize`` with gloo CPU collectives). Call it
    before any JAX computation; a group of one process is a no-op. ``OSError`` when the job
    cannot form (no coordinator within :data:`JOIN_TIMEOUT_S`, its port taken, ...). Once
    joined, the process puts its PID namespace and PID in the coordination service's store,
    so that :func:`stop_together` in a peer on this machine can tell when it is gone."""
    if group.num_processes == 1:
        return
    import jax

    environ = os.environ if environ is None else environ
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=group.coordinator, num_processes=group.num_processes,
                                   process_id=group.process_id, initialization_timeout=JOIN_TIMEOUT_S,
                                   heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S,
                                   shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S,
                                   coordinator_bind_address=environ.get(ENV_BIND) or None)
    except Exception as exc:  # JaxRuntimeError (a RuntimeError) from the coordination service
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise OSError(f"process {group.process_id} of {group.num_processes} could not join the job at "
                      f"{group.coordinator}: {first}") from exc
    namespace = _pid_namespace()
    if namespace is not None:  # so that a peer on this machine can tell when this process is gone
        from jax._src import distributed

        distributed.global_state.client.key_value_set(f"{_PID_KEY}/{group.process_id}", f"{namespace} {os.getpid()}")


_PID_KEY = "tentacle/pid"
_STOPPED_KEY = "tentacle/stopped"
#: How often a stopping process looks for its peers' word [s].
_STOP_POLL_S = 0.05


def _pid_namespace() -> str | None:
    """This machine's boot and this process's PID namespace (Linux): processes that agree on
    it can see one another's PIDs. ``None`` where ``/proc`` cannot say."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
        return f"{boot}:{os.stat('/proc/self/ns/pid').st_ino}"
    except OSError:
        return None


def process_gone(pid: int) -> bool:
    """Whether process ``pid`` (of this PID namespace) has exited: no such process, or a
    zombie its parent has not reaped yet."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:  # reaped between the two looks
        return True


def _announced_pid(client, peer: int, namespace: str | None):
    """``peer``'s PID when it announced one in ``namespace`` (this machine and PID
    namespace), ``None`` when it runs elsewhere; ``KeyError`` when it has announced nothing
    (yet, or ever: not Linux), or the service is gone."""
    try:
        their_namespace, pid = client.key_value_try_get(f"{_PID_KEY}/{peer}").rsplit(" ", 1)
    except Exception:
        raise KeyError(peer) from None
    return int(pid) if namespace is not None and their_namespace == namespace else None


#: Seconds each process of an interrupted job waits for the others to have stopped (their
#: recordings closed) before it leaves: a process's exit ends its heartbeats (process 0's, the
#: coordination service itself), and the service then aborts a peer still finishing. Less
#: than the launcher's grace before SIGKILL.
STOP_WAIT_S = 8.0
#: Seconds process 0 stays after that, so the others leave first: its exit takes the
#: coordination service down, which aborts a peer not yet gone (after its outputs are
#: closed, but with a crash report instead of its exit status).
LEAVE_LAST_S = 1.0


def stop_together(timeout_s: float = STOP_WAIT_S) -> bool:
    """In an interrupted job: say this process has stopped, then wait (up to ``timeout_s``
    in all) until every other process has said so too, so that none leaves while another
    is still closing its outputs; process 0, the coordination service's host, then
    stays :data:`LEAVE_LAST_S` longer. ``True`` when all did (or the job is one process);
    ``False`` when a peer is dead or too slow (leave anyway). A peer on this machine that
    has exited without saying so (killed: the job failed) ends the wait at once, instead of
    after ``timeout_s``; one on another host is waited for.

    Uses the coordination service's key-value store (``jax._src.distributed``: JAX exposes
    no public handle on it). Call it after this process's outputs are closed."""
    import time

    import jax
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None or jax.process_count() == 1:
        return True
    namespace, pids = _pid_namespace(), {}  # each peer's announcement, read once it is there

    def said_stopped(peer: int) -> bool:
        try:
            client.key_value_try_get(f"{_STOPPED_KEY}/{peer}")
            return True
        except Exception:  # not yet (NOT_FOUND)
            return False

    def gone_here(peer: int) -> bool:  # a peer elsewhere, or one that announced no PID, never is
        if peer not in pids:
            try:
                pids[peer] = _announced_pid(client, peer, namespace)
            except KeyError:
                return False
        return pids[peer] is not None and process_gone(pids[peer])

    try:
        client.key_value_set(f"{_STOPPED_KEY}/{jax.process_index()}", "1")
    except Exception:  # the service already gone: nothing to wait for
        return False
    end = time.monotonic() + timeout_s
    waiting = [peer for peer in range(jax.process_count()) if peer != jax.process_index()]
    while waiting:
        # who is gone is looked at before their word: a peer that said it stopped and then
        # left (between the two looks) is then found to have said so, not taken for killed
        gone = [peer for peer in waiting if gone_here(peer)]
        waiting = [peer for peer in waiting if not said_stopped(peer)]
        if any(peer in gone for peer in waiting) or (waiting and time.monotonic() >= end):
            return False
        if waiting:
            time.sleep(_STOP_POLL_S)
    if jax.process_index() == 0:
        time.sleep(LEAVE_LAST_S)
    return True


def process_index() -> int:
    """This process's index in the job (0 in a single-process run)."""
    import jax

    return jax.process_index()


def process_count() -> int:
    """The processes in the job (1 in a single-process run)."""
    import jax

    return jax.process_count()


# -- the pieces a rollout needs to run on a global mesh -------------------------------------

def batch_devices(n_shards: int, global_mesh: bool) -> list:
    """The devices a batch is split over: the first ``n_shards`` local ones, or every device
    of the job, ordered by process so that each process's actuators are one contiguous block."""
    import jax

    if not global_mesh:
        return jax.local_devices()[:n_shards]
    return sorted(jax.devices(), key=lambda d: (d.process_index, d.id))


def to_global(tree, mesh, specs):
    """Host (or single-device) arrays, the same on every process, as global arrays sharded by
    ``specs``: each process keeps only the slices its devices hold."""
    import jax
    import numpy as np
    from jax.sharding import NamedSharding

    def place(leaf, spec):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, NamedSharding(mesh, spec), lambda index: host[index])

    return jax.tree.map(place, jax.device_get(tree), specs)


def local_columns(array):
    """``(first, values)``: the contiguous block of the last axis that this process holds of a
    global ``array``, as NumPy, and the global index of its first column."""
    import numpy as np

    shards = sorted(array.addressable_shards, key=lambda s: s.index[-1].start or 0)
    first = shards[0].index[-1].start or 0
    return first, np.concatenate([np.asarray(s.data) for s in shards], axis=-1)


def gather(tree):
    """Every leaf of ``tree`` (global arrays) whole, as NumPy, on every process."""
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
