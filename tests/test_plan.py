"""Setpoint planning (tentacle._plan): sources, IK paths, and the coordinator's u_c."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import segment
from tentacle import (
    COORDINATOR_HZ,
    RAMP_S,
    circle,
    default_path,
    figure_eight,
    knob_angles,
    plan_setpoints,
    plan_tip_path,
    read_angles_csv,
    read_tentacle,
    resample,
    tip_path,
    waypoints,
)


def test_figure_eight_circle_and_waypoints_have_their_shape():
    t = np.linspace(0.0, 4.0, 401)
    eight = figure_eight(t, (0.0, 0.0, 0.6), 0.4, 0.2, 4.0)
    assert eight[:, 0].max() == pytest.approx(0.2, abs=1e-3) and eight[:, 1].max() == pytest.approx(0.1, abs=1e-3)
    np.testing.assert_allclose(eight[0], eight[-1], atol=1e-12)  # closed, one loop per period
    np.testing.assert_allclose(eight[:, 2], 0.6)
    ring = circle(t, (0.0, 0.0, 0.6), 0.1, 4.0)
    np.testing.assert_allclose(np.linalg.norm(ring[:, :2], axis=1), 0.1)
    path = waypoints(t, [0.0, 1.0, 3.0], [[0, 0, 0.7], [0.1, 0, 0.6], [0.1, 0.1, 0.6]])
    np.testing.assert_allclose(path[100], [0.1, 0, 0.6])  # at t = 1 s on the waypoint
    np.testing.assert_allclose(path[-1], [0.1, 0.1, 0.6])  # held after the last
    assert np.all(np.abs(np.diff(path, axis=0)) < 0.002)  # smooth, no jumps
    with pytest.raises(ValueError, match="waypoint times must increase"):
        waypoints(t, [0.0, 0.0], [[0, 0, 1], [0, 0, 1]])


def test_the_mirror_is_the_segments_own_reference_model():
    """The coordinator's mirrored x_m equals the x_m of segment.mrac run on the held u_c."""
    ctrl = segment.controller_params(gamma_paper=0.005, bm=np.array([100.0, 80.0]))
    t = np.arange(300) * 0.01
    x_d = np.stack([0.3 * np.sin(2 * np.pi * 0.5 * t), 0.2 * np.sin(2 * np.pi * 0.3 * t)], axis=1)
    u_c, x_m_mirror = plan_setpoints(ctrl.model, x_d, 10, 1e-3)
    controller = segment.mrac()
    reference = jnp.asarray(np.repeat(u_c, 10, axis=0), jnp.float32)

    def step(state, u):
        out, state = controller.step(ctrl, state, segment.SegmentObs(u, jnp.zeros(2)))
        return state, out.x_m

    _, x_m = jax.lax.scan(step, controller.init(ctrl), reference)
    np.testing.assert_allclose(np.asarray(x_m)[::10], x_m_mirror, atol=1e-6)
    # After the hold and the first periods, x_m follows x_d one update behind at most.
    lag = np.abs(x_m_mirror[30:] - x_d[29:-1]).max()
    assert lag < np.deg2rad(1.0), np.rad2deg(lag)


def test_a_figure_eight_plan_is_reachable_and_within_the_ranges():
    tentacle = read_tentacle()
    t = np.arange(int(8.0 * COORDINATOR_HZ) + 1) / COORDINATOR_HZ
    goals = default_path("figure-eight", t, tentacle.lengths_m, 8.0)
    plan = plan_tip_path(t, goals, tentacle.lengths_m, tentacle.twists_rad, tentacle.ranges_rad)
    assert plan.unreachable == 0 and plan.ik_residual_m.max() < 1e-3
    assert np.all(plan.x_d >= tentacle.ranges_rad[:, 0] - 1e-6) and np.all(plan.x_d <= tentacle.ranges_rad[:, 1] + 1e-6)
    np.testing.assert_allclose(plan.x_d[0], 0.0)  # starts at rest
    tips = tip_path(tentacle.lengths_m, tentacle.twists_rad, plan.x_d)
    after = t >= RAMP_S
    assert np.linalg.norm(tips[after] - goals[after], axis=1).max() < 1e-3  # the plan puts the tip on the goal
    assert np.abs(np.diff(np.rad2deg(plan.x_d), axis=0)).max() < 2.0  # no branch jumps between samples


def test_knob_angles_stay_within_each_range():
    ranges = np.deg2rad([[-30.0, 30.0], [-10.0, 40.0]])
    t = np.arange(1000) * 0.01
    angles = knob_angles(3, t, ranges)
    assert angles.shape == (1000, 2)
    assert np.all(angles >= ranges[:, 0]) and np.all(angles <= ranges[:, 1]) and angles.std(axis=0).min() > 0.02


@pytest.mark.parametrize("text, message", [
    ("x,a,b\n0,1,2\n1,2,3\n", "expected a header 't,"),
    ("t,a,b\n0,1,2\n", "expected a header 't,"),
    ("t,a,b\n0,1,2\n1,2\n", "line 3: 2 fields, the header has 3"),
    ("t,a,b\n0,1,2\n1,nan,3\n", "line 3: NaN or inf"),
    ("t,a,b\n0,1,2\n1,x,3\n", "line 3: not a number"),
    ("t,a,b\n0,1,2\n0,2,3\n", "the t column must increase"),
])
def test_bad_angle_csv_files_are_refused_with_the_line(tmp_path, text, message):
    path = tmp_path / "angles.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_angles_csv(path)


def test_an_angle_csv_is_read_in_degrees(tmp_path):
    path = tmp_path / "angles.csv"
    path.write_text("t,s0,s1\n0,0,0\n1,10,-20\n")
    t, angles = read_angles_csv(path)
    np.testing.assert_allclose(angles[1], np.deg2rad([10.0, -20.0]))
    np.testing.assert_allclose(resample(t, angles, [0.5])[0], np.deg2rad([5.0, -10.0]))
