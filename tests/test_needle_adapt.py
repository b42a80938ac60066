"""The paper's mesh adaptation: candidates near the tip, and a relocation onto it."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from needleplan.mesh import PointLocator, box_with_ellipsoid
from needleplan.needle.adapt import nearest_within, relocate_to_point


def test_the_nearest_nodes_within_a_radius_are_the_k_d_trees():
    """Nearest first, at most k, only within the radius: what a k-d tree query returns (its
    distances too), and ties go to the lower index."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(0.0, 10.0, (400, 3))
    tree = cKDTree(pts)
    for centre, radius, k in ((pts[7] + 0.1, 2.0, 16), (np.full(3, 5.0), 1.0, 4), (pts[0], 0.0, 3)):
        dist, idx = nearest_within(pts, centre, k, radius)
        d_t, i_t = tree.query(centre, k=k, distance_upper_bound=radius + 1e-12)
        found = np.isfinite(d_t)
        np.testing.assert_array_equal(idx, i_t[found])
        np.testing.assert_allclose(dist, d_t[found], rtol=1e-14)
    twins = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    _, idx = nearest_within(twins, np.zeros(3), 2, 5.0)
    np.testing.assert_array_equal(idx, [0, 1])


def test_a_relocation_puts_the_nearest_acceptable_node_on_the_point_and_a_seed_changes_nothing():
    """The chosen node is the nearest eligible one whose elements stay valid; its new
    reference position maps onto the point through the displacement; looking the point up by a
    walk from a seed element gives the same relocation as the search."""
    mesh = box_with_ellipsoid()
    u = 0.02 * np.sin(mesh.nodes[:, [1, 2, 0]] / 10.0)  # a smooth deformation
    x = mesh.nodes + u
    point = x[mesh.tets[100]].mean(axis=0) + 0.3
    eligible = np.ones(mesh.n_nodes, dtype=bool)
    incidence = mesh.element_neighbours_of_nodes()
    locator = PointLocator(mesh.nodes, mesh.tets)
    args = (mesh.nodes, u, mesh.tets, incidence, point, eligible, 20.0)
    plain = relocate_to_point(*args, locator=locator)
    seeded = relocate_to_point(*args, locator=locator, seed=100)
    assert plain is not None and seeded is not None
    assert plain.node == seeded.node
    np.testing.assert_allclose(plain.reference_position, seeded.reference_position, atol=1e-12)
    d = np.linalg.norm(x - point, axis=1)
    assert plain.node == int(np.argmin(d))  # the nearest node is acceptable here
    assert plain.distance_mm == pytest.approx(d.min(), rel=1e-14)
    # the new reference position is carried onto the point by the displacement field there
    elem, bary = locator.locate(plain.reference_position[None, :])
    moved = bary[0] @ x[mesh.tets[elem[0]]]
    np.testing.assert_allclose(moved, point, atol=1e-9)
