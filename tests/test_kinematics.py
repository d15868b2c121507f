"""The tentacle description (tentacle._description) and PCC kinematics (tentacle._kinematics)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
from tentacle import (
    DEFAULT_DESCRIPTION,
    DescriptionError,
    backbone_points,
    read_tentacle,
    sample_workspace,
    segment_frames,
    tip_jacobian,
    tip_position,
)


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def test_a_straight_tentacle_is_a_line_along_z():
    lengths, twists = np.array([0.12, 0.1, 0.08]), np.radians([0.0, 90.0, 45.0])
    frames = np.asarray(segment_frames(np.zeros(3), lengths, twists))
    np.testing.assert_allclose(frames[:, :3, 3], [[0, 0, 0], [0, 0, 0.12], [0, 0, 0.22], [0, 0, 0.30]], atol=1e-15)
    np.testing.assert_allclose(frames[-1, :3, 2], [0, 0, 1], atol=1e-15)  # the tip still points along z


def test_one_segment_ends_at_its_arc_endpoint():
    length, q = 0.1, math.radians(50.0)
    r = length / q  # the arc's radius
    frames = np.asarray(segment_frames(np.array([q]), np.array([length]), np.zeros(1)))
    np.testing.assert_allclose(frames[1, :3, 3], [r * (1 - math.cos(q)), 0.0, r * math.sin(q)], rtol=1e-12)
    np.testing.assert_allclose(frames[1, :3, 2], [math.sin(q), 0.0, math.cos(q)], rtol=1e-12)  # tangent turned by q
    points = np.asarray(backbone_points(np.array([q]), np.array([length]), np.zeros(1), per_segment=8))[0]
    np.testing.assert_allclose(np.linalg.norm(points - [r, 0.0, 0.0], axis=1), r, rtol=1e-12)  # all on the circle


def test_a_90_degree_twist_bends_out_of_the_first_plane():
    lengths = np.array([0.1, 0.1])
    q = np.array([0.0, math.pi / 2])
    r = 0.1 / (math.pi / 2)
    flat = np.asarray(tip_position(q, lengths, np.zeros(2)))
    twisted = np.asarray(tip_position(q, lengths, np.array([0.0, math.pi / 2])))
    np.testing.assert_allclose(flat, [r, 0.0, 0.1 + r], rtol=1e-12)
    np.testing.assert_allclose(twisted, [0.0, r, 0.1 + r], atol=1e-15, rtol=1e-12)


def test_the_straight_limit_is_smooth():
    lengths, twists = np.array([0.1, 0.09]), np.array([0.0, 1.0])
    at_zero = np.asarray(tip_jacobian(np.zeros(2), lengths, twists))
    assert np.all(np.isfinite(at_zero))
    # The series below the threshold and the exact ratios above it agree across it.
    for q in (0.999e-3, 1.001e-3, -1.001e-3):
        jac = np.asarray(tip_jacobian(np.array([q, 0.3]), lengths, twists))
        ref = np.asarray(tip_jacobian(np.array([q * (1 + 1e-6), 0.3]), lengths, twists))
        np.testing.assert_allclose(jac, ref, rtol=1e-5, atol=1e-12)
    # d tip / d q0 at straight: the tip swings sideways by the lever arm below it, L0 / 2 + L1.
    np.testing.assert_allclose(at_zero[:, 0], [0.1 / 2 + 0.09, 0.0, 0.0], atol=1e-12)


def test_jacobian_matches_finite_differences():
    lengths, twists = np.array([0.12, 0.1, 0.08, 0.07]), np.radians([0.0, 90.0, 30.0, -60.0])
    q = np.radians([20.0, -35.0, 50.0, 10.0])
    jac = np.asarray(tip_jacobian(q, lengths, twists))
    h = 1e-6
    fd = np.stack([(np.asarray(tip_position(q + h * e, lengths, twists)) - np.asarray(tip_position(q - h * e, lengths,
                    twists))) / (2 * h) for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-9)


def test_workspace_lies_within_reach():
    t = read_tentacle()
    tips, q = sample_workspace(jax.random.key(0), 512, jnp.asarray(t.lengths_m), jnp.asarray(t.twists_rad),
                               t.ranges_rad[:, 0], t.ranges_rad[:, 1])
    tips, q = np.asarray(tips), np.asarray(q)
    assert tips.shape == (512, 3) and q.shape == (512, 8)
    assert np.all(np.linalg.norm(tips, axis=1) <= t.lengths_m.sum() + 1e-12)
    assert np.all((q >= t.ranges_rad[:, 0]) & (q <= t.ranges_rad[:, 1]))
    assert tips[:, 0].std() > 0.05 and tips[:, 1].std() > 0.05  # it reaches out in 3D


def test_the_shipped_tentacle_is_heterogeneous():
    t = read_tentacle(DEFAULT_DESCRIPTION)
    assert t.lengths_m.size == 8 and len(set(np.asarray(t.plants.a1).tolist())) == 8
    assert np.all(np.diff(t.lengths_m) <= 0) and np.all(t.masses_kg > 0)
    assert float(t.controllers.model.bm[0]) == segment.BM_STEP_PAPER


GOOD = """name = "two"
tip_payload_kg = 0.01

[[segment]]
length_m = 0.1
mass_kg = 0.03
range_deg = [-35, 35]

[[segment]]
length_m = 0.08
twist_deg = 90
mass_kg = 0.02
range_deg = [-35, 35]
controller = { bm = 90.0 }
"""


@pytest.mark.parametrize("old, new, message", [
    ("mass_kg = 0.02", "mass_kg = 0.02\ncolour = 1", r"line 13: segment 1: colour: unknown key"),
    ("length_m = 0.08\n", "", r"line 9: segment 1: length_m: missing"),
    ("length_m = 0.08", "length_m = -0.08", r"line 10: segment 1: length_m: must be > 0, got -0.08"),
    ("mass_kg = 0.03", 'mass_kg = "light"', r"line 6: segment 0: mass_kg: must be a number, got str"),
    ("bm = 90.0 }", "bm = 90.0, duty_max = 90.0 }", r"line 14: segment 1: controller.duty_max: must lie within"),
    ("range_deg = [-35, 35]\n\n[[segment]]", "range_deg = [-200, 60]\n\n[[segment]]",
     r"line 7: segment 0: range_deg: must satisfy -180 <= low < high <= 180"),
    ("range_deg = [-35, 35]\n\n[[segment]]", "range_deg = [-35, 60]\n\n[[segment]]",
     r"line 7: segment 0: range_deg: \[-35, 60\] deg goes beyond what the segment can hold: \[-4\d\.\d, 4\d\.\d\] deg"),
    ("mass_kg = 0.03", "mass_kg = 0.03\nstiffness_nm_per_rad = -1", r"line 7: segment 0: stiffness_nm_per_rad: must be > 0"),
    ('name = "two"', "name = [", "not valid TOML"),
    ("tip_payload_kg = 0.01", "tip_payload_kg = -1.0", r"tip_payload_kg: must be >= 0"),
    # finite in float64, NaN in the float32 geometry; unstable at the 1 ms tick (tests/test_description.py: the rest)
    ("twist_deg = 90", "twist_deg = 1e300", r"line 11: segment 1: twist_deg: must be at most 3600 deg"),
    ("bm = 90.0 }", "bm = 90.0, a1m = 4e6 }", r"line 14: segment 1: controller.a1m: .* the reference model is unstable"),
])
def test_bad_descriptions_name_the_key_and_the_line(tmp_path, old, new, message):
    assert old in GOOD
    path = tmp_path / "t.toml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(DescriptionError, match=message):
        read_tentacle(path)


def test_a_fitted_config_is_used_as_the_segments_plants(tmp_path):
    from segment.sysid import SegmentFit
    from tentacle import FitReport, write_segment_config

    std = {k: 1.0 for k in segment.sysid.PHYSICAL}
    fits = [SegmentFit(segment=4, model="step", asymmetric=False, a1=4500.0, a2=500.0, b=120.0, b_neg=120.0,
                       delay_s=0.05, tau1=0.1, tau2=0.002, dc_gain=120 / 4500, dc_gain_neg=120 / 4500, c0=0.8, c1=-0.8,
                       c2=0.0, std=std, rms=0.001, n_samples=3000, experiments=1, sample_dt=1e-3, iterations=5,
                       converged=True, warnings=())]
    write_segment_config(FitReport(fits, segment.recommend_reference_model(fits), []), tmp_path / "fit.toml")
    path = tmp_path / "t.toml"
    path.write_text(GOOD.replace("range_deg = [-35, 35]\n\n", 'range_deg = [-35, 35]\nplant = { fit_file = "fit.toml", '
                                                              'fit_segment = 4 }\n\n', 1))
    t = read_tentacle(path)
    assert float(t.plants.a1[0]) == 4500.0 and float(t.plants.delay_s[0]) == pytest.approx(0.05)
    path.write_text(GOOD.replace("range_deg = [-35, 35]\n\n", 'range_deg = [-35, 35]\nplant = { fit_file = "fit.toml", '
                                                              'fit_segment = 7 }\n\n', 1))
    with pytest.raises(DescriptionError, match=r"fit_segment: give one of the fitted segments \[4\]"):
        read_tentacle(path)


def test_a_list_whose_first_value_is_negative_is_a_value_not_an_option(cli):
    spaced = cli("kin", "--angles", "-10,20,0,0,0,0,0,-5", "--json")
    joined = cli("kin", "--angles=-10,20,0,0,0,0,0,-5", "--json")
    assert spaced.returncode == 0, spaced.stderr
    assert spaced.stdout == joined.stdout


def test_kin_command_prints_points_and_the_tip_pose(cli):
    proc = cli("kin", "--angles", "30,0,0,0,0,0,0,0", "--json")
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    assert len(payload["points"]) == 9 and len(payload["lengths_m"]) == 8 and len(payload["twists_rad"]) == 8
    r = 0.12 / math.radians(30.0)
    np.testing.assert_allclose(payload["points"][1], [r * (1 - math.cos(math.radians(30))), 0.0,
                                                     r * math.sin(math.radians(30))], rtol=1e-9)
    rotation = np.array(payload["tip_pose"]["rotation"])
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    for args, message in ((("kin", "--angles", "1,2"), "has 8 segments"),
                          (("kin", "--angles", "99,0,0,0,0,0,0,0"), "segment 0 at 99 deg is outside its range"),
                          (("kin", "--angles", "a,b"), "--angles must be comma-separated numbers"),
                          (("kin", "--angles", "0", "--config", "/nope.toml"), "cannot read the tentacle description")):
        proc = cli(*args)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr


def _tentacle_arrays():
    t = read_tentacle()
    return t, jnp.asarray(t.lengths_m), jnp.asarray(t.twists_rad), jnp.asarray(t.ranges_rad[:, 0]), \
        jnp.asarray(t.ranges_rad[:, 1])


def test_ik_round_trip_on_reachable_goals_within_a_millimetre():
    from tentacle import solve_ik

    _, lengths, twists, low, high = _tentacle_arrays()
    goals, _ = sample_workspace(jax.random.key(3), 24, lengths, twists, low, high)
    solve = jax.jit(jax.vmap(solve_ik, in_axes=(0, None, None, None, None)))
    result = solve(goals, lengths, twists, low, high)
    assert bool(jnp.all(result.reachable)), np.asarray(result.residual_m)
    tips = jax.vmap(tip_position, in_axes=(0, None, None))(result.angles, lengths, twists)
    assert float(jnp.max(jnp.linalg.norm(tips - goals, axis=1))) < 1e-3  # checked by forward kinematics
    assert bool(jnp.all((result.angles >= low - 1e-12) & (result.angles <= high + 1e-12)))
    at_limit = (result.angles <= low + 1e-6) | (result.angles >= high - 1e-6)
    assert bool(jnp.all(at_limit == (result.at_low | result.at_high)))


def test_ik_flags_unreachable_goals():
    from tentacle import solve_ik

    t, lengths, twists, low, high = _tentacle_arrays()
    reach = float(t.lengths_m.sum())
    solve = jax.jit(solve_ik)
    for goal in ([0.0, 0.0, 2.0], [0.0, 0.0, -0.8], [0.6, 0.0, 0.6]):  # all beyond the 0.75 m of arc
        result = solve(jnp.asarray(goal), lengths, twists, low, high)
        assert not bool(result.reachable) and float(result.residual_m) > 1e-3
        tip = np.asarray(tip_position(result.angles, lengths, twists))
        assert float(result.residual_m) == pytest.approx(np.linalg.norm(tip - goal), rel=1e-9)  # the real gap
    beyond = solve(jnp.asarray([0.0, 0.0, 2.0]), lengths, twists, low, high)
    assert float(beyond.residual_m) == pytest.approx(2.0 - reach, abs=1e-6)  # straight, as close as it gets


def test_ik_along_a_circle_is_warm_started_and_continuous():
    from tentacle import solve_ik_trajectory

    _, lengths, twists, low, high = _tentacle_arrays()
    phase = jnp.linspace(0.0, 2 * jnp.pi, 60)
    goals = jnp.stack([0.15 * jnp.cos(phase), 0.15 * jnp.sin(phase), jnp.full_like(phase, 0.64)], axis=1)
    result = jax.jit(solve_ik_trajectory)(goals, lengths, twists, low, high)
    assert bool(jnp.all(result.reachable))
    steps = np.abs(np.diff(np.degrees(np.asarray(result.angles)), axis=0))
    assert steps[1:].max() < 15.0  # no jumps between branches from one goal to the next (6 deg of arc apart)


def test_ik_command_reports_reachability(cli):
    proc = cli("ik", "--tip", "0.1,0.05,0.65", "--json")
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)
    assert payload["reachable"] and payload["residual_m"] < 1e-3 and len(payload["angles_deg"]) == 8
    angles = ",".join(f"{a:.12g}" for a in payload["angles_deg"])
    tip = json.loads(cli("kin", f"--angles={angles}", "--json").stdout)["tip_pose"]["position"]  # = : may start with -
    np.testing.assert_allclose(tip, [0.1, 0.05, 0.65], atol=1e-3)  # the same frame as `tentacle kin`
    far = json.loads(cli("ik", "--tip", "0,0,2", "--json").stdout)
    assert far["reachable"] is False and far["residual_m"] > 1.0
    bad = cli("ik", "--tip", "1,2")
    assert bad.returncode == 2 and "--tip takes X,Y,Z" in bad.stderr
