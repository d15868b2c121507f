"""The loop a lab runs, one command per step, on simulated hardware (docs/getting-started.md):

deploy and record (``tentacle demo``) -> fit the segments from that trace into a description
(``tentacle fit --write-description``) -> tune the gains by gradient (``tentacle tune
--write-config``) -> simulate the tuned tentacle (``tentacle sim``) -> deploy it (``tentacle demo
--config --feedforward two-channel``), whose segments then run the tuned law and receive the
two-channel feedforward.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import segment
import tentacle


@pytest.mark.slow
def test_fit_describe_tune_simulate_deploy(cli, tmp_path):
    base = tentacle.write_tentacle(tentacle.resize(tentacle.read_tentacle(), 2)._replace(name="two"),
                                   tmp_path / "two.toml")
    first = tmp_path / "first"
    proc = cli("demo", "--config", str(base), "--duration", "5", "--no-rrd", "--out", str(first), "--json")
    assert proc.returncode == 0, proc.stderr
    described = tentacle.read_tentacle(base)

    fitted = tmp_path / "fitted.toml"
    proc = cli("fit", str(first / "trace.csv"), "--model", "output-error", "--config", str(base),
               "--write-description", str(fitted), "--json")
    assert proc.returncode == 0, proc.stderr
    fits = {f["segment"]: f for f in json.loads(proc.stdout)["segments"]}
    after_fit = tentacle.read_tentacle(fitted)
    assert sorted(fits) == [0, 1]
    for i in range(2):  # the description now holds the fit (the slow pole b / a1 is well determined)
        assert float(after_fit.plants.a1[i]) == pytest.approx(fits[i]["a1"], rel=1e-6)
        gain_fit = float(after_fit.plants.b[i] / after_fit.plants.a1[i])
        gain_true = float(described.plants.b[i] / described.plants.a1[i])
        assert gain_fit == pytest.approx(gain_true, rel=0.1)
    assert np.array_equal(after_fit.lengths_m, described.lengths_m)  # the rest is the base's

    tuned = tmp_path / "tuned.toml"
    # tests/test_tune.py's shapes (2 segments, 2 tentacles, 2.5 s, combined, the lumped plant): its compiled
    # gradient serves here
    proc = cli("tune", "--config", str(fitted), "--law", "combined", "--plant", "full", "--train", "2", "--held-out", "0",
               "--iterations", "1", "--duration", "2.5", "--write-config", str(tuned), "--json", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    after_tune = tentacle.read_tentacle(tuned)
    assert after_tune.laws == ("combined", "combined") and after_tune.feedforward == "two-channel"
    assert np.array_equal(after_tune.plants.a1, after_fit.plants.a1)  # tuning keeps the fitted plants

    proc = cli("sim", "--config", str(tuned), "--duration", "2.5", "--json",
               "--out", str(tmp_path / "sim"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["parameters"]["laws"] == ["combined"] and summary["parameters"]["feedforward"] == "two-channel"
    assert summary["parameters"]["balance"] == "duty"  # the two-channel plan's poses are balanced (--balance)
    assert np.isfinite(summary["tip_rms_mm"]["mrac"])

    # the deployed description turns the coordinator's tip-payload estimate on (payload_gain_per_s)
    deployed = tentacle.write_tentacle(after_tune._replace(payload_gain_per_s=2.0), tmp_path / "deployed.toml")
    proc = cli("demo", "--config", str(deployed), "--feedforward", "two-channel", "--duration", "3", "--no-rrd",
               "--out", str(tmp_path / "second"), "--json")
    assert proc.returncode == 0, proc.stderr
    assert "wrote the law of 2 segments (combined)" in proc.stderr
    report = json.loads(proc.stdout)
    assert np.isfinite(report["payload_estimate_kg"]) and report["payload_estimate_kg"] != 0.0
    assert [s["watchdog_trips"] for s in report["segments"]] == [0, 0]
    assert report["link"]["lost_setpoints"] == 0
    trace = segment.read_trace(tmp_path / "second" / "trace.csv")
    assert np.isfinite(trace.x).all() and trace.x.size > 0
