"""``tentacle experiment compare`` (tentacle._compare): the matrix it runs, the payload switch in
the rollout, its measures (recovery time, the moment-limit reason) and the command."""

import doctest
import json
import math

import jax
import numpy as np
import pytest

import sims
import tentacle

LAWS = ("mit", "mit-bias")
#: A small comparison: 2 segments, 2 held-out tentacles, 3.5 s runs (the payload doubles at 2.75 s).
SMALL = dict(laws=LAWS, batch=2, segments=2, duration_s=3.5, sine_duration_s=3.5, steps_duration_s=3.5)


@pytest.fixture(scope="module")
def tuned_file(tmp_path_factory):
    """A tuned description of the 2-segment tentacle: every segment on mit-bias with its default gains."""
    small = tentacle.resize(tentacle.read_tentacle(), 2)
    return tentacle.write_tentacle(tentacle.with_law(small, "mit-bias"), tmp_path_factory.mktemp("tuned") / "t.toml")


@pytest.fixture(scope="module")
def small(tuned_file):
    return tentacle.compare(**SMALL, tuned=tuned_file)


def _strict(obj):
    """``obj`` as strict JSON reads it back (NaN, a step that never settles, as null)."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict(v) for v in obj]
    return None if isinstance(obj, float) and not math.isfinite(obj) else obj


def _finite(value):
    return all(math.isfinite(v) for v in np.ravel(value))


@pytest.mark.slow
def test_every_row_of_the_matrix_asked_for_runs_with_finite_metrics(small):
    keys = [(r["scenario"], r["law"], r["feedforward"], r.get("step_deg")) for r in small.rows]
    assert len(keys) == len(set(keys))
    sine = {("sine", law) for law in LAWS}
    steps = {("steps", law, "eq9-10", s) for law in LAWS for s in (30.0, -30.0)}
    scenarios = ("knob", "figure-eight", "payload")
    coupled = {(s, law, ff, None) for s in scenarios for law in (*LAWS, "tuned") for ff in ("eq9-10", "two-channel")}
    assert {k[:2] for k in keys if k[0] == "sine"} == sine
    assert {k for k in keys if k[0] == "steps"} == steps
    assert {k for k in keys if k[0] in scenarios} == coupled
    for r in small.rows:
        assert _finite([r["ss_error_deg"], r["theta_min"], r["theta_max"], *r["segment_rms_deg"]]), r
        assert 0.0 <= r["duty_saturated"] <= 1.0 and r["theta_min"] <= r["theta_max"]
        if r["scenario"] in scenarios:
            assert r["runs"] == 2 and _finite(r["tip_rms_mm"]) and 0 < r["tip_rms_mm"][0] <= r["tip_rms_mm"][1]
        else:
            assert r["tip_rms_mm"] is None
        if r["scenario"] == "payload":
            assert _finite(r["recovery_s"]) and min(r["recovery_s"]) >= 0.0
    # the actuators have no coupled feedforward: said, not faked
    assert {(n["scenario"], n["feedforward"]) for n in small.not_run} >= {("sine", "two-channel"),
                                                                         ("steps", "two-channel")}
    assert [t["passed"] in (True, False) for t in small.targets] == [True] * 4
    # the targets measure the best law: the lowest figure-eight p50 with the coupled feedforward
    eights = [r for r in small.rows if r["scenario"] == "figure-eight" and r["feedforward"] == "two-channel"]
    best = min(eights, key=lambda r: r["tip_rms_mm"][0])
    first, p95 = small.targets[:2]
    assert first["row"]["law"] == best["law"] and first["measured"] == best["tip_rms_mm"][0]
    assert first["passed"] == (best["tip_rms_mm"][0] <= 4.0) and p95["passed"] == (best["tip_rms_mm"][1] <= 8.0)
    # the payload rows are the figure-eight's with a heavier tip from the switch on
    for r in eights:
        payload = next(p for p in small.rows if p["scenario"] == "payload" and p["law"] == r["law"]
                       and p["feedforward"] == r["feedforward"])
        assert payload["tip_rms_mm"] != r["tip_rms_mm"] and "control_recovery_s" in r
    assert small.parameters["held_out_seed"] == tentacle.HELD_OUT_SEED
    # the coordinator's tip-payload estimate runs in the coupled rows only, by default
    assert small.parameters["payload_gain_per_s"] == tentacle.PAYLOAD_GAIN_DEFAULT > 0.0
    for r in small.rows:
        if r["scenario"] in scenarios:
            assert ("payload_estimate_kg" in r) == (r["feedforward"] == "two-channel"), r
            if r["feedforward"] == "two-channel":
                assert _finite(r["payload_estimate_kg"]) and -0.01 <= r["payload_estimate_kg"][0] <= 99.99


@pytest.mark.slow
def test_tuned_rows_run_the_files_gains_on_the_same_held_out_tentacles(small):
    """The tuned file holds mit-bias at its defaults: its rows are the mit-bias rows, number for number."""
    by = {(r["scenario"], r["law"], r["feedforward"]): r for r in small.rows}
    for (scenario, law, ff), row in by.items():
        if law == "tuned":
            assert row["laws"] == ["mit-bias"]
            # to the gains' round trip through the file (gamma in the paper's units, float32 both ends)
            assert row["tip_rms_mm"] == pytest.approx(by[(scenario, "mit-bias", ff)]["tip_rms_mm"], rel=1e-5)


def test_the_held_out_tentacles_leave_the_nominal_one_out():
    t = tentacle.resize(tentacle.read_tentacle(), 2)
    drawn = tentacle.batch_plants(t, 4, tentacle.HELD_OUT_SEED)
    held = tentacle.held_out_plants(t, 3)
    np.testing.assert_array_equal(held.a1, np.asarray(drawn.a1)[:, 1:])
    assert not np.any(np.isclose(held.a1, np.asarray(t.plants.a1)[:, None]))


def _payload_runs(**switch):
    t = tentacle.resize(tentacle.read_tentacle(), 2)
    plants = tentacle.batch_plants(t, 2, 0)
    a1 = np.asarray(plants.a1)
    geo = lambda payload: tentacle.geometry(t.lengths_m[:, None], t.twists_rad[:, None],  # noqa: E731
                                            np.repeat(t.masses_kg[:, None], 2, 1), payload,
                                            t.stiffness_nm_per_rad[:, None], a1, t.gravity_m_s2)
    setpoints = np.full((60, 2), 12.0, np.float32)
    after = switch.pop("payload", None)
    trace = tentacle.tentacle_rollout(tentacle.segment_columns(t.controllers), plants, geo(t.tip_payload_kg),
                                      setpoints, 10, 0.5, coupling="distributed", record_hz=1000.0,
                                      geometry_after=None if after is None else geo(after), **switch)
    return trace


@pytest.mark.slow
def test_a_payload_switch_changes_the_plant_only_from_its_time_on():
    plain = _payload_runs()
    same = _payload_runs(payload=tentacle.read_tentacle().tip_payload_kg, switch_s=0.2)
    heavier = _payload_runs(payload=10 * tentacle.read_tentacle().tip_payload_kg, switch_s=0.2)
    for name in ("x", "q", "x_m", "u_c", "duty", "theta"):  # the same geometry switched in: bit for bit
        np.testing.assert_array_equal(getattr(same, name), getattr(plain, name))
    before = plain.t <= 0.2 + 1e-9  # q(n) recorded at tick n, before tick n's step: tick 200 still the old plant
    np.testing.assert_array_equal(heavier.q[before], plain.q[before])
    np.testing.assert_array_equal(heavier.duty[before], plain.duty[before])
    assert np.all(np.abs(heavier.q[-1] - plain.q[-1]) > 1e-5)  # every segment of every tentacle feels it
    with pytest.raises(ValueError, match="switch_s"):
        _payload_runs(switch_s=0.2)


def test_recovery_time_of_a_synthetic_error():
    t = np.arange(0.0, 20.0, 0.025)
    burst = np.where((t >= 10.0) & (t < 11.0), 5.0, 1.0)
    # 0.5 s window = 20 samples: the moving RMS is above 2 (the level before, 1, twice) while 3 or more
    # of them are in the burst (k 25 + 20 - k > 80 for k >= 3), the last time at 11.4 s: back at 11.425 s.
    assert tentacle.recovery_time(t, burst, 10.0, window_s=0.5) == pytest.approx(1.425)
    assert tentacle.recovery_time(t, np.ones_like(t), 10.0) == 0.0
    assert tentacle.recovery_time(t, np.where(t >= 10.0, 3.0, 1.0), 10.0) == math.inf
    both = tentacle.recovery_time(t, np.stack([burst, np.ones_like(t)], 1), 10.0, window_s=0.5)
    np.testing.assert_allclose(both, [1.425, 0.0])
    # what came before the blend does not count: a start-up transient leaves the level alone
    late = np.where(t < 2.0, 50.0, burst)
    assert tentacle.recovery_time(t, late, 10.0, window_s=0.5, since_s=2.0) == pytest.approx(1.425)
    with pytest.raises(ValueError, match="t_change"):
        tentacle.recovery_time(t, burst, 30.0)
    runner = doctest.DocTestRunner()  # the docstring's example is this case
    for test in doctest.DocTestFinder().find(tentacle.recovery_time, "recovery_time", globs={}):
        runner.run(test)
    assert runner.summarize(verbose=False).attempted > 0 and runner.summarize(verbose=False).failed == 0


@pytest.mark.slow
def test_a_step_beyond_the_moment_limit_reports_it():
    """Actuator 3 with a moment limit of 15 duty units holds at most b 15 / a1 = 24 deg: +30 stays short."""
    weak = sims.named_actuators(["3"])._replace(moment_limit=np.array([15.0]))
    rows = tentacle.compare_steps(("mit", "lyapunov"), plant=weak, steps_deg=(30.0,), duration_s=3.0)
    for r in rows:
        assert not r["reached"] and r["reason"] == "moment limit" and r["final_deg"] < 26.0, r
    p = jax.tree.map(lambda a: np.asarray(a)[0], sims.named_actuators(["3"]))
    x = np.full(1000, 0.3)  # short of a 0.52 rad target
    assert tentacle.step_limit_reason(x, 0.52, np.full(1000, 80.0), p._replace(moment_limit=15.0), 1e-3) == "moment limit"
    assert tentacle.step_limit_reason(x, 0.52, np.full(1000, 80.0), p._replace(moment_limit=1000.0), 1e-3) == "duty limit"
    assert tentacle.step_limit_reason(x, 0.52, np.full(1000, 62.0), p, 1e-3) == "not settled"


@pytest.mark.slow
def test_the_command_prints_one_json_document_with_the_targets(cli, small, tuned_file):
    r = cli("experiment", "compare", "--json", "--laws", ",".join(LAWS), "--batch", "2", "--segments", "2",
            "--duration", "3.5", "--tuned", str(tuned_file))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert [t["name"] for t in doc["targets"]] == [t["name"] for t in small.targets]
    assert all({"target", "measured", "passed"} <= set(t) for t in doc["targets"])
    # the library's rows, as JSON (the same run: same seeds, same held-out tentacles)
    assert doc["rows"] == _strict(small.rows)
    assert doc["not_run"] and doc["parameters"]["batch"] == 2


@pytest.mark.parametrize("flags, named", [(("--laws", "mit,nope"), "--laws"), (("--batch", "0"), "--batch"),
                                          (("--scenarios", "sine,moon"), "--scenarios"),
                                          (("--held-out-seed", "-1"), "--held-out-seed"),
                                          (("--duration", "2"), "--duration"),
                                          (("--payload-gain", "-1"), "--payload-gain"),
                                          (("--tuned", "/nonexistent/t.toml"), "--tuned: /nonexistent/t.toml")])
def test_a_bad_flag_value_is_one_line_naming_the_flag(cli, flags, named):
    r = cli("experiment", "compare", *flags)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tentacle: error: ") and named in lines[0], r.stderr


def test_the_papers_experiments_refuse_the_comparisons_flags(cli):
    r = cli("experiment", "sine", "--batch", "3")
    assert r.returncode == 2 and "--batch" in r.stderr and "compare" in r.stderr



@pytest.mark.slow  # identifies the held-out tentacles (the 2-segment coupled gradient, cached between runs)
def test_identified_rows_plan_each_held_out_tentacle_on_its_own_fit():
    """``identify=True`` adds the two-channel rows planned on each held-out tentacle's own fit
    (its first seconds, through the coupled model), which explains that run better than the
    description did; the targets weigh them with the two-channel rows."""
    result = tentacle.compare(laws=("combined",), scenarios=("figure-eight",), batch=2, segments=2, duration_s=4.0,
                              identify=True, ident_s=2.5, ident_iterations=15)
    rows = {r["feedforward"]: r for r in result.rows}
    assert set(rows) == {"eq9-10", "two-channel", "two-channel, identified"} and result.parameters["identify"]
    fit = rows["two-channel, identified"]["identified"]
    assert fit["ident_s"] == 2.5 and fit["iterations"] == 15
    assert fit["model_rms_deg"][0] < fit["start_model_rms_deg"][0] and _finite(fit["model_rms_deg"])
    assert _finite(rows["two-channel, identified"]["tip_rms_mm"])
    best = min((rows[ff] for ff in ("two-channel", "two-channel, identified")), key=lambda r: r["tip_rms_mm"][0])
    assert result.targets[0]["row"]["feedforward"] == best["feedforward"]
    assert "identified" not in rows["two-channel"]
