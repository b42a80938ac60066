"""The paper's optimizer: line fit, plane intersection, depth rule, convergence on known models."""

import numpy as np
import pytest

from needleplan.needle import NeedlePose
from needleplan.needle.pose import angles_from_direction, direction_from_angles
from needleplan.planning import (
    FrontPlane,
    depth_to_distal,
    fit_line,
    initial_pose,
    intersect_plane,
    optimize_insertion,
    pose_parameters,
)

FRONT = FrontPlane.y_plane(70.0)


def test_line_fit_recovers_a_known_line_from_noisy_points(rng):
    p0 = np.array([40.0, 30.0, 25.0])
    v = np.array([0.2, -1.0, 0.1])
    v /= np.linalg.norm(v)
    s = np.linspace(-20, 20, 41)
    pts = p0 + s[:, None] * v + 0.01 * rng.standard_normal((41, 3))
    c, d = fit_line(pts, into=[0, -1, 0])
    assert d @ v == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(c, p0, atol=0.01)
    c2, d2 = fit_line(pts, into=[0, 1, 0])
    np.testing.assert_allclose(d2, -d)


def test_line_fit_by_hand():
    # three points on x = z = 0 shifted symmetrically: centroid and axis are obvious
    pts = np.array([[1.0, 0.0, 0.0], [-1.0, 10.0, 0.0], [0.0, 20.0, 0.0]])
    c, d = fit_line(pts, into=[0, 1, 0])
    np.testing.assert_allclose(c, [0.0, 10.0, 0.0])
    # covariance [[2, -10, 0], [-10, 200, 0], [0, 0, 0]]: principal axis by hand
    w, vecs = np.linalg.eigh(np.array([[2.0, -10.0, 0.0], [-10.0, 200.0, 0.0], [0, 0, 0]]))
    expected = vecs[:, -1] * np.sign(vecs[1, -1])
    np.testing.assert_allclose(d, expected, atol=1e-12)
    with pytest.raises(ValueError):
        fit_line([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])


def test_plane_intersection_and_depth_rule_by_hand():
    # line through (50, 30, 20) with direction (3, -4, 0)/5 meets y = 70 at t = -50: (20, 70, 20)
    v = np.array([3.0, -4.0, 0.0]) / 5.0
    entry = intersect_plane([50.0, 30.0, 20.0], v, FRONT)
    np.testing.assert_allclose(entry, [20.0, 70.0, 20.0])
    # distal target 1 mm off the line at the point 55 mm in: depth is 55 (foot of perpendicular)
    normal = np.array([4.0, 3.0, 0.0]) / 5.0
    distal = entry + 55.0 * v + 1.0 * normal
    assert depth_to_distal(entry, v, distal) == pytest.approx(55.0)
    with pytest.raises(ValueError, match="parallel"):
        intersect_plane([0, 0, 0], [1.0, 0.0, 0.0], FRONT)


def test_initial_pose_is_the_target_line():
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    pose = initial_pose(targets, FRONT)
    np.testing.assert_allclose(pose.insertion_point, [45.0, 70.0, 30.0])
    np.testing.assert_allclose(pose.direction, [0.0, -1.0, 0.0], atol=1e-12)
    assert pose.depth_mm == pytest.approx(55.0)
    np.testing.assert_allclose(
        pose_parameters(pose, FRONT), [45.0, 30.0, 0.0, 0.0, 55.0], atol=1e-9
    )


def test_optimizer_on_a_pose_independent_affine_map_converges_to_the_fitted_line():
    A = np.array([[1.0, 0.05, 0.0], [0.0, 0.9, 0.0], [0.0, -0.08, 1.0]])
    b = np.array([-1.5, -3.0, 2.0])
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    displaced = targets @ A.T + b
    calls = []

    def simulate(pose):
        calls.append(pose)
        return displaced

    res = optimize_insertion(simulate, targets, FRONT)
    assert res.converged and len(calls) == 2
    # displaced targets lie exactly on a line: the plan passes through them with zero error
    assert res.final.error_mm == pytest.approx(0.0, abs=1e-9)
    d = displaced[2] - displaced[0]
    d /= np.linalg.norm(d)
    np.testing.assert_allclose(res.final.pose.direction, d, atol=1e-12)
    t = (70.0 - displaced[0, 1]) / d[1]
    np.testing.assert_allclose(res.final.pose.insertion_point, displaced[0] + t * d, atol=1e-9)
    assert res.final.pose.depth_mm == pytest.approx(
        np.linalg.norm(displaced[2] - res.final.pose.insertion_point)
    )


def test_optimizer_on_a_pose_dependent_model_reaches_the_known_fixed_point():
    """Targets shift by G (q - q0) with q the insertion point (x_s, z_s): a linear fixed point."""
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    base = targets + np.array([[0.5, -4.0, -1.0], [1.0, -5.0, -2.0], [1.5, -6.0, -3.0]])
    G = np.array([[0.2, 0.05], [0.0, 0.0], [-0.1, 0.3]])  # (3, 2): mm per mm of insertion point
    q0 = np.array([45.0, 30.0])

    def simulate(pose):
        q = pose.insertion_point[[0, 2]]
        return base + G @ (q - q0)

    res = optimize_insertion(
        simulate,
        targets,
        FRONT,
        tolerance_rel=1e-9,
        min_step_mm=1e-9,
        min_step_deg=1e-9,
        max_iterations=60,
    )
    assert res.converged
    # Fixed point: a rigid shift w of the targets moves the entry by w minus its component along
    # v to the plane, so q = q_b + P (G (q - q0)) with P the oblique projection.
    c, v = fit_line(base, into=[0, -1, 0])
    entry_b = intersect_plane(c, v, FRONT)
    P = np.eye(3) - np.outer(v, [0.0, 1.0, 0.0]) / v[1]
    M = P[[0, 2]] @ G
    q_star = np.linalg.solve(np.eye(2) - M, entry_b[[0, 2]] - M @ q0)
    np.testing.assert_allclose(res.final.pose.insertion_point[[0, 2]], q_star, atol=1e-6)
    np.testing.assert_allclose(res.final.pose.direction, v, atol=1e-9)
    errors = res.errors_mm
    assert errors[-1] < errors[0]
    # the undamped residual in (x_s, z_s) of the map q -> q_b + M (q - q0) is (I - M)(q* - q)
    for it in res.iterations:
        q = it.parameters[:2]
        np.testing.assert_allclose(it.change[:2], (np.eye(2) - M) @ (q_star - q), atol=1e-9)
        # every fit has the heading of the base line: the residual turns the needle onto it
        np.testing.assert_allclose(
            it.change[2:4], np.array(angles_from_direction(v)) - it.parameters[2:4], atol=1e-9
        )
        np.testing.assert_allclose(it.step, it.change)
    assert res.iterations[-1].residual_ratio <= 1.0 < res.iterations[0].residual_ratio


def test_optimizer_detects_a_two_cycle_and_plans_the_better_pose():
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 15.0, 30.0]])
    k = {"n": 0}

    def wobbling(pose):  # targets jump 3 mm left or right on alternate calls
        k["n"] += 1
        shift = 3.0 if k["n"] % 2 else -3.0
        return targets + np.array([shift, 0.0, 0.0]) + (1.0 if k["n"] == 2 else 0.0)

    res = optimize_insertion(wobbling, targets, FRONT, max_iterations=10)
    # the 1 mm offset of call 2 delays the confirmation: poses 42, 48, 42, 48 from call 3 on
    assert not res.converged and res.stop_reason == "cycle" and len(res.iterations) == 6
    assert res.final is res.best
    assert res.final.error_mm == min(it.error_mm for it in res.iterations)


def test_optimizer_stops_at_the_iteration_limit_and_reports_it():
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 15.0, 30.0]])
    k = {"n": 0}

    def drifting(pose):  # the targets keep moving further each time: no fixed point, no cycle
        k["n"] += 1
        return targets + np.array([2.0 * k["n"] ** 1.5, 0.0, 0.0])

    res = optimize_insertion(drifting, targets, FRONT, max_iterations=4)
    assert not res.converged and len(res.iterations) == 4 and res.stop_reason == "iteration limit"


def test_heading_of_a_plan_follows_the_yaw_pitch_convention():
    v = direction_from_angles(7.84, -2.97)
    pose = NeedlePose(np.array([43.1, 70.0, 25.9]), v, 59.0)
    np.testing.assert_allclose(pose_parameters(pose, FRONT), [43.1, 25.9, 7.84, -2.97, 59.0])


def test_stop_rule_does_not_depend_on_the_coordinate_origin():
    """The same physical problem translated by 500 mm along x takes the same iterations."""
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    G = np.array([[0.4, 0.1], [0.0, 0.0], [-0.2, 0.45]])

    def model(shift):
        base = targets + shift + np.array([[0.5, -4.0, -1.0], [1.0, -5.0, -2.0], [1.5, -6.0, -3.0]])

        def simulate(pose):
            q = pose.insertion_point[[0, 2]] - np.array([45.0 + shift[0], 30.0])
            return base + G @ q

        return simulate

    shift = np.array([500.0, 0.0, 0.0])
    a = optimize_insertion(model(np.zeros(3)), targets, FRONT)
    b = optimize_insertion(model(shift), targets + shift, FRONT)
    assert len(a.iterations) == len(b.iterations)
    assert a.final.error_mm == pytest.approx(b.final.error_mm, abs=1e-9)
    np.testing.assert_allclose(
        b.final.pose.insertion_point, a.final.pose.insertion_point + shift, atol=1e-9
    )


def test_angle_changes_wrap_around():
    from needleplan.planning.linefit import parameter_change

    d = parameter_change(
        np.array([0, 0, 179.5, -179.9, 50.0]), np.array([0, 0, -179.5, 179.9, 50.0])
    )
    np.testing.assert_allclose(d, [0, 0, 1.0, -0.2, 0.0], atol=1e-9)


def _jump_model(targets):
    """Targets pushed 2 mm up when the entry is below z = 31 mm, 2 mm down otherwise."""

    def simulate(pose):
        dz = 2.0 if pose.insertion_point[2] < 31.0 else -2.0
        return targets + np.array([0.0, -3.0, dz])

    return simulate


def test_damping_stops_at_a_jump_as_stalled_with_residual_and_step_by_hand():
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    plain = optimize_insertion(_jump_model(targets), targets, FRONT, max_iterations=12)
    assert plain.stop_reason == "cycle" and not plain.converged
    damped = optimize_insertion(
        _jump_model(targets), targets, FRONT, max_iterations=12, damping=True
    )
    # By hand. Targets at z = 30 +/- 2 and y - 3: the fitted line is parallel to y, so the
    # paper's update proposes (x_s, z_s, yaw, pitch, depth) = (45, 30 +/- 2, 0, 0, 58).
    # 1: from (45, 30, 0, 0, 55): residual (0, 2, 0, 0, 3), w = 1;
    # 2: from (45, 32, 0, 0, 58): residual (0, -4, 0, 0, 0), reversal: w = 1/2, step -2;
    # 3: from (45, 30, 0, 0, 58): residual (0, 2, 0, 0, 0), reversal: w = 1/4, step 0.5.
    residuals = [[0, 2, 0, 0, 3], [0, -4, 0, 0, 0], [0, 2, 0, 0, 0]]
    steps = [[0, 2, 0, 0, 3], [0, -2, 0, 0, 0], [0, 0.5, 0, 0, 0]]
    its = damped.iterations
    assert len(its) == 3
    np.testing.assert_allclose([it.change for it in its], residuals, atol=1e-9)
    np.testing.assert_allclose([it.step for it in its], steps, atol=1e-9)
    assert [it.damping_weight for it in its] == [1.0, 0.5, 0.25]
    # tolerance of lengths: 1 % of the 58 mm depth (above the 0.1 mm floor)
    tol = 0.58
    np.testing.assert_allclose(
        [it.residual_ratio for it in its], [3 / tol, 4 / tol, 2 / tol], rtol=1e-9
    )
    np.testing.assert_allclose([it.step_ratio for it in its], [3 / tol, 2 / tol, 0.5 / tol])
    # the damped step passes the stop rule, the paper's update would still move 2 mm: stalled
    assert its[-1].step_converged and not its[-1].residual_converged
    assert damped.stop_reason == "stalled" and not damped.converged
    # the plan is the best simulated pose: errors 2 + 2 + sqrt(2^2 + 3^2), 4 + 4 + 4, 2 + 2 + 2
    np.testing.assert_allclose(damped.errors_mm, [4 + np.sqrt(13), 12.0, 6.0], atol=1e-9)
    assert damped.final is its[2]
    d = its[-1].to_dict()
    assert d["residual"]["z_s_mm"] == pytest.approx(2.0) and d["step"]["z_s_mm"] == 0.5
    plan = damped.plan_dict()
    assert plan["iteration"] == 3 and plan["residual_ratio"] == pytest.approx(2 / tol)
    assert plan["step_converged"] and not plan["residual_converged"]


def test_undamped_residual_on_the_affine_map_by_hand():
    """Pose-independent displaced targets: the residual is the fitted pose minus the start."""
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    w = np.array([1.5, -3.0, -2.0])
    res = optimize_insertion(lambda pose: targets + w, targets, FRONT)
    first, second = res.iterations
    # start (45, 30, 0, 0, 55); the fitted line is x = 46.5, z = 28, tip at y = 12: depth 58
    np.testing.assert_allclose(first.change, [1.5, -2.0, 0.0, 0.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(first.step, first.change)
    assert first.residual_ratio == pytest.approx(3.0 / 0.58)
    np.testing.assert_allclose(second.change, 0.0, atol=1e-9)
    assert second.residual_ratio == pytest.approx(0.0, abs=1e-6)
    assert res.converged and res.stop_reason == "converged"
    assert res.plan_dict()["residual_converged"] is True


def test_damping_reaches_the_same_fixed_point_on_a_smooth_model():
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    base = targets + np.array([[0.5, -4.0, -1.0], [1.0, -5.0, -2.0], [1.5, -6.0, -3.0]])
    G = np.array([[0.2, 0.05], [0.0, 0.0], [-0.1, 0.3]])

    def simulate(pose):
        return base + G @ (pose.insertion_point[[0, 2]] - np.array([45.0, 30.0]))

    kw = dict(tolerance_rel=1e-9, min_step_mm=1e-9, min_step_deg=1e-9, max_iterations=80)
    a = optimize_insertion(simulate, targets, FRONT, **kw)
    b = optimize_insertion(simulate, targets, FRONT, damping=True, **kw)
    assert a.converged and b.converged
    np.testing.assert_allclose(
        b.final.pose.insertion_point, a.final.pose.insertion_point, atol=1e-6
    )


def test_robustness_of_a_plan_on_the_affine_map_matches_the_geometry():
    """Displaced targets fixed on a line parallel to y: errors of the perturbed needles by hand."""
    from needleplan.planning.robustness import plan_robustness

    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    displaced = targets + np.array([1.5, -3.0, -2.0])  # at y = 32, 22, 12: 38, 48, 58 mm in

    def simulate(pose):
        return displaced

    res = optimize_insertion(simulate, targets, FRONT)
    plan = res.final
    assert plan.pose.depth_mm == pytest.approx(58.0)
    rob = plan_robustness(simulate, plan.pose, plan.targets_final)
    assert rob.plan_error_mm == pytest.approx(0.0, abs=1e-9)
    # 0.5 mm short: the distal target lies 0.5 mm beyond the tip; 0.5 mm deeper: no error
    assert rob.error("depth_mm", -0.5) == pytest.approx(0.5, abs=1e-9)
    assert rob.error("depth_mm", 0.5) == pytest.approx(0.0, abs=1e-9)
    # turned by 0.5 deg about the entry: each target is s sin(0.5 deg) off the needle
    turned = (38.0 + 48.0 + 58.0) * np.sin(np.radians(0.5))
    for name in ("yaw_deg", "pitch_deg"):
        for d in (-0.5, 0.5):
            assert rob.error(name, d) == pytest.approx(turned, rel=1e-9)
    assert rob.max_error_mm == pytest.approx(turned, rel=1e-9)
    data = rob.to_dict()
    assert len(data["perturbations"]) == 6 and data["max_error_mm"] == pytest.approx(turned)


def test_robustness_on_a_depth_dependent_model_matches_the_closed_form():
    """Deeper insertions drag the targets: u = x + w - a (d - 55) e_y, fixed point d = 61 mm."""
    from needleplan.planning.robustness import plan_robustness

    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    a = 0.5
    w = np.array([0.0, -3.0, 0.0])

    def simulate(pose):
        return targets + w - a * (pose.depth_mm - 55.0) * np.array([0.0, 1.0, 0.0])

    res = optimize_insertion(
        simulate,
        targets,
        FRONT,
        tolerance_rel=1e-12,
        min_step_mm=1e-10,
        min_step_deg=1e-10,
        max_iterations=100,
    )
    assert res.converged
    # tip at y = 70 - d meets the distal target at y = 12 - a (d - 55): d = 61 mm
    assert res.final.pose.depth_mm == pytest.approx(61.0, abs=1e-8)
    rob = plan_robustness(simulate, res.final.pose, res.final.targets_final)
    # 0.5 mm shallower: the distal target moves back by a 0.5, the tip by 0.5: (1 - a) 0.5 short
    assert rob.error("depth_mm", -0.5) == pytest.approx((1 - a) * 0.5, abs=1e-7)
    assert rob.error("depth_mm", 0.5) == pytest.approx(0.0, abs=1e-7)
    # targets at y = 29, 19, 9: 41, 51, 61 mm along the needle
    turned = (41.0 + 51.0 + 61.0) * np.sin(np.radians(0.5))
    for name in ("yaw_deg", "pitch_deg"):
        for d in (-0.5, 0.5):
            assert rob.error(name, d) == pytest.approx(turned, rel=1e-6)


def test_robustness_records_a_failed_perturbed_insertion():
    from needleplan.errors import NeedleplanError
    from needleplan.planning.robustness import plan_robustness

    targets = np.array([[45.0, 35.0, 30.0], [45.0, 15.0, 30.0]])
    pose = initial_pose(targets, FRONT)

    def simulate(p):
        if p.depth_mm > 55.0:
            raise NeedleplanError("the tip left the mesh")
        return targets

    rob = plan_robustness(simulate, pose, targets)
    assert np.isnan(rob.error("depth_mm", 0.5)) and np.isnan(rob.max_error_mm)
    row = next(p for p in rob.to_dict()["perturbations"] if p["delta"] == 0.5)
    assert row["error_mm"] is None and "left the mesh" in row["failure"]
    assert rob.error("depth_mm", -0.5) == pytest.approx(0.5)


def test_depth_limit_clamps_every_simulated_pose():
    """A model that drags the distal target 20 mm deeper: its fixed point would leave a 50 mm
    block; with the limit the optimizer stops at 48 mm and every simulated pose respects it."""
    from needleplan.planning.linefit import FrontPlane, optimize_insertion

    plane = FrontPlane.y_plane(70.0)
    targets = np.array([[45.0, 45.0, 30.0], [45.0, 35.0, 30.0], [45.0, 25.0, 30.0]])
    seen = []

    def simulate(pose):
        seen.append(pose.depth_mm)
        return targets + np.array([0.0, -20.0, 0.0])

    res = optimize_insertion(simulate, targets, plane, depth_limit=lambda pose: 48.0)
    assert max(seen) <= 48.0 + 1e-12
    assert res.final.pose.depth_mm == pytest.approx(48.0)
