"""The yaw/pitch reading check: exact on a rigid-shift tissue, and the paper's numbers."""

import numpy as np
import pytest

from needleplan.experiments.yaw_pitch import (
    OURS,
    PAPER_READING,
    PAPER_SET5,
    READINGS,
    check_readings,
    implied_first_error,
    markdown,
    paper_first_pose,
)
from needleplan.needle.pose import direction_from_angles
from needleplan.planning import FrontPlane, optimize_insertion

TARGETS = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])


def test_our_reading_is_our_convention_and_all_readings_are_unit_vectors():
    for yaw, pitch in [(7.84, -2.97), (-20.0, 15.0), (0.0, 0.0)]:
        np.testing.assert_allclose(OURS.direction(yaw, pitch), direction_from_angles(yaw, pitch))
        dirs = [r.direction(yaw, pitch) for r in READINGS]
        np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert len({r.name for r in READINGS}) == 8
    for r in READINGS:  # angles() inverts direction()
        np.testing.assert_allclose(r.angles(r.direction(7.84, -2.97)), (7.84, -2.97))
    # yaw in the vertical plane toward +z raises the needle as it goes in
    v = next(r for r in READINGS if r.yaw_plane == "y-z" and r.yaw_sign == 1).direction(10, 0)
    np.testing.assert_allclose(v, [0.0, -np.cos(np.radians(10)), np.sin(np.radians(10))])


def test_implied_first_error_is_exact_when_the_tissue_shifts_the_targets_rigidly():
    """Pose-independent displacement w: the plan's line is the target line shifted by w."""
    w = np.array([1.2, -3.4, 2.5])  # mm, with an axial push of the distal target past the tip
    res = optimize_insertion(lambda pose: TARGETS + w, TARGETS, FrontPlane.y_plane(70.0))
    assert res.converged
    first = paper_first_pose(TARGETS)
    np.testing.assert_allclose(first.insertion_point, res.iterations[0].pose.insertion_point)
    assert first.depth_mm == pytest.approx(res.iterations[0].pose.depth_mm)
    plan = res.final.pose
    implied = implied_first_error(
        plan.insertion_point, plan.direction, plan.depth_mm, TARGETS, first
    )
    # by hand: |w_perp| for the two proximal targets, sqrt(|w_perp|^2 + 3.4^2) for the distal
    perp = np.hypot(w[0], w[2])
    assert implied == pytest.approx(2 * perp + np.hypot(perp, 3.4), rel=1e-9)
    assert implied == pytest.approx(res.iterations[0].error_mm, rel=1e-9)


def test_the_paper_is_consistent_only_with_yaw_in_the_vertical_plane():
    rows = check_readings()
    ours = next(r for r in rows if r["ours"])
    # read our way, Table III implies about 3x the paper's Table II first error
    assert 2.0 < ours["ratio"] < 4.0
    consistent = [r for r in rows if 0.8 < r["ratio"] < 1.5]
    assert len(consistent) == 1
    best = consistent[0]
    assert best["reading"].startswith("yaw in y-z toward +z")
    assert best["reading"] == PAPER_READING.name
    assert best["implied_first_error_mm"] == pytest.approx(PAPER_SET5["first_error_mm"], rel=0.15)
    # every other reading is off by at least 2x
    assert all(r["ratio"] > 2.0 for r in rows if r is not best)
    assert "(ours)" in markdown()
