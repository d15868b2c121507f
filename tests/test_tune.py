"""``tentacle tune`` (tentacle._tune, tentacle.cli._tune): gains tuned by gradient through the
coupled closed loop, on a small case (2 segments, 2 training tentacles, 2.5 s, trained on the lumped
plant: its gradient compiles in a fraction of the distributed plant's time; the held-out check
stays on the distributed plant)."""

import contextlib
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
import tentacle
from tentacle.cli import main

SMALL = dict(segments=2, train=2, duration_s=2.5, plant="full")
FLAGS = ["--segments", "2", "--train", "2", "--duration", "2.5", "--plant", "full"]


@pytest.fixture(scope="module")
def problem():
    return tentacle.tune_problem(law="combined", **SMALL)


def _start(problem):
    return {k: jnp.log(jnp.asarray(v, jnp.float32)) for k, v in problem.start.items()}


@pytest.mark.slow  # compiles the gradient of the coupled closed loop (cached between runs)
def test_the_gradient_is_finite_and_nonzero_for_every_tuned_gain(problem):
    assert problem.names == tentacle.TUNED_GAINS["combined"]  # gamma, b_m and the law's gains; not split
    (loss, tracking), grads = problem.value_and_grad(_start(problem), problem.train)
    assert np.isfinite(float(loss)) and float(loss) >= float(tracking) > 0.0
    assert sorted(grads) == sorted(problem.names)
    for name in problem.names:
        g = np.asarray(grads[name])
        assert g.shape == (2,) and np.all(np.isfinite(g)) and np.all(g != 0.0), (name, g)


@pytest.mark.slow  # the gradient of the small case (cached between runs; one tentacle a part)
def test_a_batch_in_parts_is_the_mean_of_its_tentacles(problem):
    """The batch runs in :func:`tentacle.part_count` equal parts, one thread each (two on this
    2-core machine): its loss and gradient are the mean of each tentacle's alone."""
    assert tentacle.part_count(2) == min(2, len(jax.local_devices()))
    assert tentacle.part_count(3) in (1, 3) and tentacle.part_count(7) in (1, 7)  # parts divide the batch
    z = _start(problem)
    (loss, tracking), grads = problem.value_and_grad(z, problem.train)
    host = jax.tree.map(np.asarray, problem.train)
    alone = [problem.value_and_grad(z, tentacle.take_tentacles(host, np.array([k]))) for k in (0, 1)]
    assert float(alone[0][0][0]) != pytest.approx(float(alone[1][0][0]), rel=1e-3)  # two different tentacles
    assert float(loss) == pytest.approx(np.mean([float(a[0][0]) for a in alone]), rel=1e-5)
    assert float(tracking) == pytest.approx(np.mean([float(a[0][1]) for a in alone]), rel=1e-5)
    for name in problem.names:
        np.testing.assert_allclose(grads[name], np.mean([a[1][name] for a in alone], axis=0), rtol=1e-4, atol=1e-6)
    assert float(problem.loss(z, problem.train)[0]) == pytest.approx(float(loss), rel=1e-5)


def test_the_loss_runs_on_the_plan_tentacle_sim_makes_with_the_traced_bm(problem):
    """b_m enters eq. 9-10: the loss's (u_c, u_ff) are tentacle.plan_channels' for the same b_m,
    at the start and with every b_m raised by 20 %; u_c + u_ff (the inverse, m*) does not move."""
    t, z = problem.tentacle, _start(problem)
    plans = []
    dt = float(np.asarray(t.controllers.dt_s).reshape(-1)[0])
    for factor in (1.0, 1.2):
        model = t.controllers.model._replace(bm=np.asarray(t.controllers.model.bm) * np.float32(factor))
        u_c, u_ff = tentacle.plan_channels(model, tentacle.model_geometry(t), t.plants, problem.plan.x_d,
                                           problem.setpoint_every, dt, feedforward="two-channel")
        got_c, got_ff = (np.asarray(a) for a in problem.channels(dict(z, bm=z["bm"] + np.log(factor))))
        rows = got_c.shape[0]
        np.testing.assert_allclose(got_c, u_c[:rows], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(got_c + got_ff, (u_c + u_ff)[:rows], rtol=1e-4, atol=1e-3)
        plans.append(got_c)
    assert np.abs(plans[1] - plans[0]).max() > 0.1  # the plan really depends on b_m


def test_the_held_out_tentacles_are_none_of_the_training_ones(problem):
    held = tentacle.held_out_plants(problem.tentacle, 64)
    keys = ("a1", "a2", "b", "delay_s", "gain_pos", "gain_neg", "bias_duty")

    def columns(plants):
        stacked = np.stack([np.asarray(getattr(plants, k), float) for k in keys])  # (K, S, B)
        return {tuple(np.round(stacked[:, :, j].ravel(), 9)) for j in range(stacked.shape[2])}

    train = columns(problem.train.plants)
    assert len(train) == 2 and len(columns(held)) == 64
    assert not train & columns(held)
    with pytest.raises(ValueError, match="seed"):
        tentacle.tune_problem(seed=tentacle.HELD_OUT_SEED, **SMALL)  # that seed is the held-out draw


@pytest.mark.slow  # compiles the gradient of the coupled closed loop (cached between runs)
def test_tuning_stops_on_a_plateau_of_a_flat_loss():
    """A learning rate that moves nothing leaves the loss flat: the plateau stops the run after
    the window (4) and one more, long before the cap."""
    result = tentacle.tune(law="combined", held_out=0, iterations=30, learning_rate=1e-9, **SMALL)
    assert result.stop_reason == "plateau" and len(result.history) == 5
    losses = [h["loss_mm2"] for h in result.history]
    assert max(losses) - min(losses) <= 1e-4 * losses[0]


def test_each_pass_of_minibatches_takes_every_training_tentacle_once_in_a_fresh_order():
    steps = tentacle.minibatches(64, 16, seed=3)
    passes = [np.stack([next(steps) for _ in range(4)]) for _ in range(3)]
    for p in passes:
        assert p.shape == (4, 16) and sorted(p.ravel().tolist()) == list(range(64))
    assert not np.array_equal(passes[0], passes[1])
    again = tentacle.minibatches(64, 16, seed=3)
    np.testing.assert_array_equal(np.stack([next(again) for _ in range(4)]), passes[0])
    odd = tentacle.minibatches(10, 4, seed=0)  # 2 steps a pass; the other 2 wait for a later pass
    assert [next(odd).size for _ in range(4)] == [4] * 4


@pytest.mark.slow  # the gradient of the small case (cached between runs; the same shapes as train = 2)
def test_minibatch_steps_run_on_their_tentacles_and_are_judged_by_the_pass_mean():
    """``batch = 2`` of 4 training tentacles: each step's loss is that minibatch's (the loss of
    the tentacles :func:`tentacle.minibatches` names), the pass mean is the mean of a pass's two
    steps, and the kept iterate is judged by it, not by one minibatch's loss."""
    result = tentacle.tune(law="combined", held_out=0, iterations=4, learning_rate=0.08,
                           **dict(SMALL, train=4), batch=2, seed=0)
    h = result.history
    assert result.summary["batch"] == 2 and len(h) == 4 and h[0]["pass_loss_mm2"] is None
    four = tentacle.tune_problem(law="combined", **dict(SMALL, train=4))
    first = tentacle.take_tentacles(jax.tree.map(np.asarray, four.train), next(tentacle.minibatches(4, 2, 0)))
    (loss, _), _ = four.value_and_grad(_start(four), first)  # the program tune ran (its shapes), not another
    assert float(loss) == pytest.approx(h[0]["loss_mm2"], rel=1e-5)
    for i in (1, 2, 3):
        assert h[i]["pass_loss_mm2"] == pytest.approx((h[i - 1]["loss_mm2"] + h[i]["loss_mm2"]) / 2)
    assert result.best_iteration == min((1, 2, 3), key=lambda i: h[i]["pass_loss_mm2"])


@pytest.fixture(scope="module")
def tuned_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "tuned.toml"
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        status = main(["tune", *FLAGS, "--held-out", "2", "--iterations", "3", "--write-config", str(out), "--json"])
    return out, status, stdout.getvalue()


@pytest.mark.slow  # compiles the gradient of the coupled closed loop (cached between runs)
def test_the_training_loss_decreases_and_the_json_reports_it(tuned_run):
    out, status, stdout = tuned_run
    assert status == 0
    doc = json.loads(stdout)  # one JSON document, nothing else on stdout
    losses = [h["loss_mm2"] for h in doc["history"]]
    assert len(losses) == doc["iterations"] == 3 and doc["stop_reason"] == "iterations"
    assert min(losses[1:]) < losses[0]
    assert doc["history"][doc["best_iteration"]]["loss_mm2"] == min(losses)
    for when in ("before", "after"):
        assert doc["held_out"][when]["p95_mm"] >= doc["held_out"][when]["median_mm"] > 0.0
    assert doc["held_out"]["tentacles"] == 2 and doc["held_out"]["seed"] == tentacle.HELD_OUT_SEED
    assert set(doc["gains"]) == set(tentacle.TUNED_GAINS["combined"]) and doc["wall_s"] > 0.0
    assert doc["gains"] != doc["initial_gains"]


@pytest.mark.slow  # compiles the gradient of the coupled closed loop (cached between runs)
def test_the_written_description_reads_back_with_the_tuned_gains_and_sims(tuned_run, tmp_path, capsys):
    out, status, _ = tuned_run
    assert status == 0
    t = tentacle.read_tentacle(out)
    assert t.laws == ("combined", "combined") and t.feedforward == "two-channel"
    again = tentacle.tune_problem(out, law="combined", **SMALL)  # the description's gains are the start
    written = {"gamma": np.asarray(t.controllers.gamma, float), "bm": np.asarray(t.controllers.model.bm, float),
               **{k: np.asarray(getattr(t.controllers.gains, k), float) for k in ("gamma_bias", "normalization",
                                                                                  "sigma")}}
    for name, value in again.start.items():
        np.testing.assert_allclose(value, written[name], rtol=1e-6)
    assert np.all(np.asarray(t.controllers.gains.split) == 1.0)  # split stays as the law sets it
    default = tentacle.with_law(tentacle.resize(tentacle.read_tentacle(), 2, 0), "combined")
    assert not np.allclose(written["gamma_bias"], np.asarray(default.controllers.gains.gamma_bias))
    status = main(["sim", "--config", str(out), "--duration", "2.5", "--coupling", "distributed",
                   "--out", str(tmp_path), "--json"])
    assert status == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["parameters"]["laws"] == ["combined"] and summary["parameters"]["feedforward"] == "two-channel"
    assert np.isfinite(summary["tip_rms_mm"]["mrac"])


@pytest.mark.slow  # compiles the gradient of the coupled closed loop (cached between runs)
def test_the_command_prints_the_loss_of_every_iteration_and_the_table(capsys):
    assert main(["tune", *FLAGS, "--held-out", "0", "--iterations", "2"]) == 0
    captured = capsys.readouterr()
    assert "iteration 1/2  loss" in captured.err and "iteration 2/2  loss" in captured.err
    assert "tuned gamma, bm, gamma_bias, normalization, sigma per segment" in captured.out
    assert "segment" in captured.out and "gamma_bias" in captured.out


@pytest.mark.parametrize("flags, message", [
    (["--train", "0"], "--train must be a positive integer"),
    (["--batch", "0"], "--batch must be a positive integer"),
    (["--iterations", "1.5"], "--iterations: invalid int value"),
    (["--duration", "1"], "--duration must be longer than the 2 s blend"),
    (["--held-out", "-1"], "--held-out must be >= 0"),
    (["--learning-rate", "0"], "--learning-rate must be > 0"),
    (["--law", "nope"], "--law: invalid choice"),
    (["--plant", "nope"], "--plant: invalid choice"),
    (["--seed", "9001"], "--seed 9001 draws the held-out tentacles"),
])
def test_a_bad_flag_value_gets_one_line_naming_the_flag(flags, message, capsys):
    try:
        status = main(["tune", *flags])
    except SystemExit as exc:  # argparse's own (a value of the wrong type, an unknown choice)
        status = exc.code
    assert status == 2
    err = capsys.readouterr().err
    assert err.startswith("tentacle: error: ") and message in err and err.count("\n") == 1


def test_the_laws_tune_the_gains_they_use():
    for law in segment.LAWS:
        names = tentacle.TUNED_GAINS[law]
        assert "bm" in names and "split" not in names and "bias_limit" not in names
        used = {k for k, v in segment.law_gains(law).items() if v and k not in ("split", "bias_limit")}
        assert used - {"gamma"} <= set(names)
