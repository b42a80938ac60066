"""The paper's optimizer: line fit, plane intersection, depth rule, convergence on known models."""

import numpy as np
import pytest

from needleplan.needle import NeedlePose
from needleplan.needle.pose import direction_from_angles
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


def test_damping_settles_a_map_with_a_jump_that_the_paper_iteration_cycles_on():
    targets = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])
    plain = optimize_insertion(_jump_model(targets), targets, FRONT, max_iterations=12)
    assert plain.stop_reason == "cycle"
    damped = optimize_insertion(
        _jump_model(targets), targets, FRONT, max_iterations=12, damping=True
    )
    assert damped.converged and len(damped.iterations) < 12
    # it settles next to the jump (z_s = 31 mm): the step halves on each reversal, 2 -> 1 -> 0.5
    z = [it.parameters[1] for it in damped.iterations]
    assert z == pytest.approx([30.0, 32.0, 30.0])
    assert damped.final.error_mm < max(it.error_mm for it in damped.iterations)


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
