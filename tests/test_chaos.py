"""``tentacle bench chaos``: the demo of 8 segments on 4 node processes under a seeded schedule of
faults, run as a user runs it. Behaviour only (every kind injected, every node back, nothing
lost outside the fault windows, no process left); the timing figures are the benchmark's
(docs/benchmarks.md), which load may move and no test asserts."""

import json
import os

import pytest

from tentacle.bench import bench_chaos
from tests.helpers import run

pytestmark = pytest.mark.slow

#: The suite's run: one round of faults (each kind once, however long that takes: about 25 s
#: here, a node and a coordinator started again included, with shorter quiet times, drop and
#: corruption than the benchmark's), then no more rounds. The 600 s benchmark repeats the
#: rounds; what one round checks is the same.
SUITE_DURATION_S = 20
#: The schedule's seed. Seed 0's draws flip a telemetry frame's version byte: a coordinator
#: once took that for a segment of another wire version and ended the run (fixed: another
#: version is believed from an intact frame or several in a row); the run checks it no longer does.
SUITE_SEED = 0
KINDS = ("node_kill", "node_stop", "coordinator_restart", "link_drop", "corrupt")


def gone(pid: int) -> bool:
    """No process ``pid`` (or only its zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


def test_bench_chaos_injects_every_fault_recovers_and_loses_nothing_outside_the_fault_windows(tmp_path):
    result = run("bench", "chaos", "--duration", str(SUITE_DURATION_S), "--seed", str(SUITE_SEED), "--quiet-s", "0.5",
                 "--drop-s", "1", "--corrupt-s", "2", "--out", str(tmp_path), "--json", timeout=900)
    assert result.returncode == 0, result.stderr[-4000:]
    report = json.loads(result.stdout)
    log = report["fault_log"]
    # every kind of fault was injected (none said to be impossible here), in a seeded order
    for kind in KINDS:
        assert report["faults"][kind]["injected"] >= 1 and "not_injected" not in report["faults"][kind], kind
    # every fault ended with its segments driven again: each killed node, the restarted
    # coordinator, the resumed node, the restored link
    assert all(row["rejoin_ms"] is not None for row in log), log
    # every segment cut off from its setpoints was seen in its safe state (how soon is the bench's figure)
    assert report["safe_state"]["n"] >= 8 + 2 and report["safe_state"]["not_seen_safe"] == 0, report["safe_state"]
    # the applied setpoint's send stamp is known (the watch's, or an earlier one's where SIGKILL
    # cut the watch's copy: counted in from_earlier_setpoint)
    assert report["safe_state"]["unknown_last_setpoint"] == 0, report["safe_state"]
    assert all(row["restarted_safe"] for row in log if row["kind"] == "node_kill")  # a new node starts safe
    # a SIGSTOPped node, on SIGCONT, trips at once or resumes on a setpoint that came meanwhile
    assert report["stop_resume"]["not_seen_safe"] == 0, report["stop_resume"]
    # frames were corrupted both ways, and every corrupted setpoint was refused by the node's CRC
    # check (trips meanwhile are counted, not asserted: a starved coordinator trips watchdogs too)
    corruption = report["corruption"]
    assert corruption["setpoints"] > 0 and corruption["telemetry"] > 0, corruption
    assert corruption["setpoints_to_final_incarnations"] == corruption["refused_by_final_incarnations"], corruption
    # nothing lost outside the fault windows: setpoints (each came into force, or a newer one
    # did before the node's next tick), telemetry, and the trace's rows
    setpoints = report["setpoints"]
    assert setpoints["outside_windows"] > 1000 and setpoints["lost"] == 0, setpoints
    assert setpoints["node_seq_gaps_unexplained"] == 0 and setpoints["node_stats_of"] == [0, 1, 2, 3], setpoints
    assert report["telemetry"]["batches"] > 1000 and report["telemetry"]["lost_outside_windows"] == 0
    trace = report["trace"]
    assert trace["gaps"] >= 8 and trace["gaps_outside_windows"] == 0 and trace["unmapped_gaps"] == 0, trace
    # every process was sampled (descriptors and memory) and none is left: by the report, and here by PID
    assert report["left_behind"] == [] and report["unexpected_exits"] == [], report["unexpected_exits"]
    roles = [p["role"] for p in report["processes"]]
    assert sum(r.startswith("node") for r in roles) >= 4 + 1 and sum(r.startswith("coordinator") for r in roles) >= 2
    assert all(p["start"] and p["end"] for p in report["processes"]), report["processes"]
    assert all(gone(p["pid"]) for p in report["processes"] if p["pid"] != os.getpid())
    for name in ("trace.csv", "node-0.log", "coordinator-0.log", "coordinator-1.log"):
        assert (tmp_path / name).exists(), name


@pytest.mark.parametrize(("kwargs", "parameter"), [({"duration_s": 0.5}, "duration_s"),
                                                   ({"corrupt_fraction": 0.0}, "corrupt_fraction"),
                                                   ({"watchdog_ms": 5.0}, "watchdog_ms"),
                                                   ({"quiet_s": (3.0, 1.0)}, "quiet_s"),
                                                   ({"seed": -1}, "seed")])
def test_bench_chaos_names_a_bad_argument_before_starting_anything(tmp_path, kwargs, parameter):
    import segment

    with pytest.raises(segment.ParameterError) as info:
        bench_chaos(out=tmp_path / "out", **kwargs)
    assert info.value.parameter == parameter
    assert not (tmp_path / "out").exists()

