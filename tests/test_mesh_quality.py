"""Element quality measures against values known in closed form."""

import dataclasses

import numpy as np
import pytest

from needleplan.mesh import (
    QualityReport,
    TetMesh,
    dihedral_angles,
    min_dihedral_angle,
    radius_ratio,
)

REGULAR = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
CORNER = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
T = np.array([[0, 1, 2, 3]])


def test_regular_tet():
    np.testing.assert_allclose(
        dihedral_angles(REGULAR, T), np.degrees(np.arccos(1 / 3)), rtol=1e-13
    )
    assert np.degrees(np.arccos(1 / 3)) == pytest.approx(70.528779, abs=1e-6)
    np.testing.assert_allclose(radius_ratio(REGULAR, T), 1.0, rtol=1e-13)


def test_right_corner_tet_by_hand():
    # Edges 01, 02, 03 meet at the right corner: the coordinate planes are perpendicular (90 deg).
    # Edges 12, 13, 23 lie on the face x+y+z=1: angle between normals (1,1,1)/sqrt3 and an axis,
    # interior angle arccos(1/sqrt(3)) = 54.7356 deg.
    expected = [90, 90, 90] + [np.degrees(np.arccos(1 / np.sqrt(3)))] * 3
    np.testing.assert_allclose(dihedral_angles(CORNER, T)[0], expected, rtol=1e-13)
    # r = 3V/A = 0.5 / (1.5 + sqrt(3)/2), R = sqrt(3)/2 (half the cube diagonal): 3r/R = sqrt3 - 1.
    np.testing.assert_allclose(radius_ratio(CORNER, T), np.sqrt(3) - 1, rtol=1e-13)
    assert min_dihedral_angle(CORNER, T)[0] == pytest.approx(54.7356103, abs=1e-6)


def test_orientation_translation_and_scale_invariance():
    moved = 7.5 * CORNER + np.array([3.0, -2.0, 11.0])
    flipped = T[:, [0, 1, 3, 2]]
    for nodes, tets in ((moved, T), (CORNER, flipped), (moved, flipped)):
        np.testing.assert_allclose(radius_ratio(nodes, tets), np.sqrt(3) - 1, rtol=1e-12)
        np.testing.assert_allclose(
            np.sort(dihedral_angles(nodes, tets)[0]),
            np.sort(dihedral_angles(CORNER, T)[0]),
            rtol=1e-12,
        )


def test_sliver_dihedral_closed_form():
    # a, b = (+-1, 0, 0), c, d = (0, +-1, e): the dihedral at edge ab is the angle between the
    # directions (0, 1, e) and (0, -1, e), pi - 2 atan(e); likewise at edge cd.
    e = 0.05
    nodes = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, e], [0, -1, e]])
    ang = dihedral_angles(nodes, T)[0]
    big = np.degrees(np.pi - 2 * np.arctan(e))
    assert ang[0] == pytest.approx(big, abs=1e-10)  # edge 01
    assert ang[5] == pytest.approx(big, abs=1e-10)  # edge 23
    assert ang.min() < 5.0
    assert radius_ratio(nodes, T)[0] < 0.1


def test_degenerate_tet_scores_zero():
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    assert radius_ratio(flat, T)[0] == 0.0
    assert min_dihedral_angle(flat, T)[0] == 0.0


def test_quality_report():
    nodes = np.vstack([CORNER, [[1.0, 1.0, 1.0]]])
    mesh = TetMesh(nodes, [[0, 1, 2, 3], [1, 2, 3, 4]])
    q = QualityReport.from_mesh(mesh)
    assert q.n_elements == 2 and q.n_nodes == 5
    assert q.min_volume_mm3 == pytest.approx(1 / 6) and q.max_volume_mm3 == pytest.approx(1 / 3)
    # The second tet (1,0,0),(0,1,0),(0,0,1),(1,1,1) has all edges sqrt(2): it is regular.
    assert q.min_radius_ratio == pytest.approx(np.sqrt(3) - 1, rel=1e-12)
    assert q.mean_radius_ratio == pytest.approx(np.sqrt(3) / 2, rel=1e-12)
    assert q.min_dihedral_deg == pytest.approx(np.degrees(np.arccos(1 / np.sqrt(3))), rel=1e-12)
    expected_mean = (np.degrees(np.arccos(1 / np.sqrt(3))) + np.degrees(np.arccos(1 / 3))) / 2
    assert q.mean_min_dihedral_deg == pytest.approx(expected_mean, rel=1e-12)
    s = q.summary()
    assert "5 nodes, 2 tets" in s and f"{q.min_dihedral_deg:.2f}" in s
    with pytest.raises(dataclasses.FrozenInstanceError):
        q.n_elements = 3  # type: ignore[misc]
