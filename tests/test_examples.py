"""The scripts in examples/ run as a user runs them, on small sizes, and do what they say."""

import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_example(name, *args, monkeypatch, capsys) -> str:
    """``python examples/<name> ARGS`` in this process (its compiled programs shared with the suite)."""
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / name), *map(str, args)])
    runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    return capsys.readouterr().out


def test_every_example_is_short_and_tested():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    tested = {"simulate_population.py", "fit_and_describe.py", "kinematics_and_ik.py", "tune_gamma.py",
              "custom_controller.py", "deploy_loopback.py", "identify_coupled.py"}
    assert set(scripts) == tested
    for name in scripts:
        assert len((EXAMPLES / name).read_text().splitlines()) <= 70, name


def test_simulate_population(monkeypatch, capsys):
    out = run_example("simulate_population.py", 16, 4.0, monkeypatch=monkeypatch, capsys=capsys)
    assert "gamma_paper = 0.005: RMS(x - x_d) median" in out and "over 16 actuators" in out


def test_kinematics_and_ik(monkeypatch, capsys):
    out = run_example("kinematics_and_ik.py", monkeypatch=monkeypatch, capsys=capsys)
    assert "tip Jacobian rank: 3" in out and "IK residual" in out


def test_custom_controller(monkeypatch, capsys):
    out = run_example("custom_controller.py", 8, 4.0, monkeypatch=monkeypatch, capsys=capsys)
    swing = {line.split(":")[0].strip(): float(line.rsplit(" ", 1)[1]) for line in out.splitlines()}
    assert set(swing) == {"mrac", "mit_sigma"}
    assert swing["mit_sigma"] < swing["mrac"]  # the leak narrows theta's swing


def test_fit_and_describe(monkeypatch, capsys, tmp_path):
    out = run_example("fit_and_describe.py", tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert out.count("segment ") == 4 and (tmp_path / "tentacle4.toml").is_file()


def test_tune_gamma(monkeypatch, capsys):
    out = run_example("tune_gamma.py", 4, 2.0, 8, monkeypatch=monkeypatch, capsys=capsys)
    assert "held-out" in out


@pytest.mark.slow
def test_deploy_loopback(monkeypatch, capsys, tmp_path):
    out = run_example("deploy_loopback.py", 2.0, tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert out.count("RMS(x - x_d)") == 2 and "trace:" in out and "segments [0, 1]" in out


def test_identify_coupled(monkeypatch, capsys):
    out = run_example("identify_coupled.py", 2, 1.0, 25, 2, "knob", monkeypatch=monkeypatch, capsys=capsys)
    assert "fit of 2 tentacles x 2 segments from 1 s: model RMS" in out
    assert "nominal plan: tip RMS median" in out and "each on its own fit: tip RMS median" in out
