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
    default_balance,
    default_path,
    figure_eight,
    knob_angles,
    plan_angles,
    plan_path,
    plan_setpoints,
    plan_tip_path,
    pose_demand,
    read_angles_csv,
    read_tentacle,
    read_waypoints_csv,
    rebalance_plan,
    resample,
    resize,
    solve_ik_trajectory,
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
    ("x,a,b\n0,1,2\n1,2,3\n", "no 't' column in the header .*expected a header 't,"),
    ("t,a,t\n0,1,2\n1,2,3\n", "line 1: the header names 't' more than once"),
    ("t\n0\n1\n", "no segment columns besides t"),
    ("", "empty; expected a header 't,"),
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


def test_angle_columns_are_read_by_their_names_with_a_byte_order_mark(tmp_path):
    """t may stand anywhere; numbered segment columns (0..S-1 or 1..S) are put in their order,
    other names keep the file's order; a UTF-8 byte-order mark and blank lines are accepted."""
    path = tmp_path / "angles.csv"
    cases = {"t,s0,s1\n0,0,0\n1,10,-20\n": [10.0, -20.0],
             "s1 , T,s0\n0,0,0\n\n-20,1,10\n\n": [10.0, -20.0],  # reordered, spaces, upper case
             "q2_deg,q1_deg,t\n0,0,0\n-20,10,1\n": [10.0, -20.0],  # numbered from 1
             "t,base,tip\n0,0,0\n1,10,-20\n": [10.0, -20.0],  # names without numbers: file order
             "t,s3,s0\n0,0,0\n1,10,-20\n": [10.0, -20.0]}  # numbers that are not 0..S-1: file order
    for text, want in cases.items():
        path.write_text(text, encoding="utf-8-sig")
        assert path.read_bytes().startswith(b"\xef\xbb\xbf")
        t, angles = read_angles_csv(path)
        np.testing.assert_array_equal(t, [0.0, 1.0])
        np.testing.assert_allclose(angles[1], np.deg2rad(want), err_msg=text)


@pytest.mark.parametrize("text, message", [
    ("t,x,y\n0,0,0\n1,1,1\n", "waypoints need the columns t,x,y,z .*; missing z"),
    ("t,x,y,z,w\n0,0,0,0,0\n1,1,1,1,1\n", "; unknown 'w'"),
    ("x,y,z\n0,0,0\n1,1,1\n", "no 't' column"),
    ("t,x,y,z\n0,0,0,0\n", "at least two rows"),
])
def test_bad_waypoint_files_name_the_missing_column(tmp_path, text, message):
    path = tmp_path / "w.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_waypoints_csv(path)


def test_waypoint_columns_are_read_by_their_names_with_a_byte_order_mark(tmp_path):
    path = tmp_path / "w.csv"
    path.write_text("z,t,y,x\n0.5,0,0.2,0.1\n0.6,2,0.0,-0.1\n", encoding="utf-8-sig")
    times, points = read_waypoints_csv(path)
    np.testing.assert_array_equal(times, [0.0, 2.0])
    np.testing.assert_array_equal(points, [[0.1, 0.2, 0.5], [-0.1, 0.0, 0.6]])


def test_a_tip_path_for_more_segments_than_ik_plans_is_refused_before_ik(tmp_path):
    from tentacle import MAX_IK_SEGMENTS

    big = resize(read_tentacle(), MAX_IK_SEGMENTS + 1)
    for trajectory in ("figure-eight", "circle"):
        with pytest.raises(ValueError, match=rf"{MAX_IK_SEGMENTS + 1} segments: inverse kinematics plans one for at "
                                             rf"most {MAX_IK_SEGMENTS}"):
            plan_path(big, trajectory, 4.0)
    plan, used, _ = plan_path(big, "knob", 4.0)  # angles need no IK
    assert used == "knob" and plan.x_d.shape[1] == MAX_IK_SEGMENTS + 1


def test_the_planner_balances_each_pose_off_the_ranges_and_the_duty_room():
    """Of the poses that put the tip on a goal, the plan takes the one that leans least on the
    ranges and on the duty the hold asks (static inverse dynamics, 30 units each side)."""
    tentacle = read_tentacle()
    t = np.arange(int(12.0 * COORDINATOR_HZ) + 1) / COORDINATOR_HZ
    goals = default_path("figure-eight", t, tentacle.lengths_m, 12.0)[::10]
    args = [jnp.asarray(a, jnp.float32) for a in (tentacle.lengths_m, tentacle.twists_rad, tentacle.ranges_rad[:, 0],
                                                  tentacle.ranges_rad[:, 1])]
    demand = pose_demand(tentacle)
    plain = jax.jit(lambda g: solve_ik_trajectory(g, *args, balance=False))(jnp.asarray(goals, jnp.float32))
    balanced = plan_tip_path(t[::10], goals, tentacle.lengths_m, tentacle.twists_rad, tentacle.ranges_rad, demand)
    assert bool(np.all(plain.reachable)) and balanced.unreachable == 0 and balanced.ik_residual_m.max() < 1e-3
    after = t[::10] >= RAMP_S
    tips = tip_path(tentacle.lengths_m, tentacle.twists_rad, balanced.x_d)
    assert np.linalg.norm(tips[after] - goals[after], axis=1).max() < 1e-3  # the tip stays on the goal

    def leans(q):
        q = jnp.asarray(q, jnp.float32)
        hold = np.abs(np.asarray(jax.vmap(demand.lean)(q)))
        return np.rad2deg(np.abs(np.asarray(q))).max(), hold.max(), hold.max(axis=1)

    (plain_deg, plain_hold, plain_rows), (deg, hold, rows) = leans(plain.angles[after]), leans(balanced.x_d[after])
    assert deg < plain_deg - 0.25 and plain_deg > 34.5  # unbalanced, segments sit at their 35 deg edge
    assert hold <= plain_hold and np.median(rows) < np.median(plain_rows) - 0.05  # the hold asks less duty
    # the lean is the model's own static duty: stiffness and gravity over b, at rest 0
    np.testing.assert_allclose(np.asarray(demand.lean(jnp.zeros(8, jnp.float32))), 0.0, atol=1e-6)
    assert np.abs(np.diff(np.rad2deg(balanced.x_d), axis=0)).max() < 10.0  # smooth at 10 Hz: no branch jumps


def test_the_plan_balances_as_its_feedforward_asks_and_names_a_bad_choice():
    """Balanced poses for the two-channel feedforward, IK's own for eq9-10 and the inverse
    (docs/compare.md measures why); ``balance`` overrides, a bad one is named."""
    assert [default_balance(f) for f in ("two-channel", "eq9-10", "inverse")] == ["duty", "none", "none"]
    shipped = read_tentacle()
    plain, _, _ = plan_path(shipped._replace(feedforward="eq9-10"), "figure-eight", 4.0)
    same, _, _ = plan_path(shipped._replace(feedforward="two-channel"), "figure-eight", 4.0, balance="none")
    balanced, _, _ = plan_path(shipped._replace(feedforward="two-channel"), "figure-eight", 4.0)
    np.testing.assert_array_equal(plain.x_d, same.x_d)
    assert np.abs(balanced.x_d - plain.x_d).max() > np.deg2rad(1.0)  # another pose, the same tip
    after = plain.t >= RAMP_S  # (the blend from rest mixes the poses with rest, so its tips differ)
    np.testing.assert_allclose(tip_path(shipped.lengths_m, shipped.twists_rad, balanced.x_d[after]),
                               tip_path(shipped.lengths_m, shipped.twists_rad, plain.x_d[after]), atol=2e-3)
    with pytest.raises(segment.ParameterError) as info:
        plan_path(shipped, "figure-eight", 4.0, balance="sideways")
    assert info.value.parameter == "balance"


def test_a_plan_rebalanced_on_a_weaker_segment_asks_it_for_less_duty_on_the_same_tip_path():
    """rebalance_plan keeps the goals and the blend from rest and moves each pose along the tip's
    null space to what *this* tentacle's segments can hold: with segment 0's b at 60 % (a weak
    fabricated actuator, as an identification finds it), the hold of the description's poses asks
    more than its duty room of it, and the rebalanced poses ask less of it and of every segment;
    an angle plan has no tip path and comes back as it is."""
    shipped = read_tentacle()
    plan, _, _ = plan_path(shipped, "figure-eight", 4.0)
    b = np.asarray(shipped.plants.b, float).copy()
    b[0] *= 0.6
    weak = shipped._replace(plants=shipped.plants._replace(b=b))
    own = rebalance_plan(plan, weak)
    np.testing.assert_array_equal(own.tip_goal, plan.tip_goal)
    np.testing.assert_array_equal(own.t, plan.t)
    assert own.unreachable == 0 and own.ik_residual_m.max() < 1e-3
    after = plan.t >= RAMP_S
    tips = tip_path(shipped.lengths_m, shipped.twists_rad, own.x_d[after])
    assert np.linalg.norm(tips - plan.tip_goal[after], axis=1).max() < 1e-3
    lean = jax.vmap(pose_demand(weak).lean)
    asked = [np.abs(np.asarray(lean(jnp.asarray(p.x_d[after], jnp.float32)))).max(axis=0) for p in (plan, own)]
    assert asked[0][0] > 1.0 > asked[1][0] + 0.05 and asked[1].max() < asked[0].max() - 0.1, asked
    angles = plan_angles(plan.t, plan.x_d)
    assert rebalance_plan(angles, weak) is angles
