"""TetMesh constructor validation: every rejected input names what is wrong."""

import numpy as np
import pytest

from needleplan.errors import MeshError
from needleplan.mesh import TetMesh

CORNER = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
TWO = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
TWO_TETS = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])


def test_valid_mesh_volumes_and_boundary():
    m = TetMesh(TWO, TWO_TETS)
    np.testing.assert_allclose(m.volumes(), [1 / 6, 1 / 3], rtol=1e-14)
    assert m.n_nodes == 5 and m.n_elements == 2
    # Two tets glued along face (1, 2, 3): 6 boundary triangles.
    assert m.boundary_faces().shape == (6, 3)


def test_nan_coordinates_named():
    nodes = CORNER.copy()
    nodes[2, 1] = np.nan
    with pytest.raises(MeshError, match=r"NaN or infinite at nodes 2"):
        TetMesh(nodes, [[0, 1, 2, 3]])


def test_out_of_range_index_named():
    with pytest.raises(MeshError, match=r"outside 0\.\.4 in elements 1"):
        TetMesh(TWO, [[0, 1, 2, 3], [1, 2, 3, 5]])


def test_unreferenced_nodes_named():
    with pytest.raises(MeshError, match=r"1 nodes are not referenced by any tet: 4"):
        TetMesh(TWO, [[0, 1, 2, 3]])


def test_inverted_element_named():
    with pytest.raises(MeshError, match=r"1 inverted elements .*: 1\b.*orient_tets"):
        TetMesh(TWO, [[0, 1, 2, 3], [1, 3, 2, 4]])


def test_degenerate_element_named():
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    with pytest.raises(MeshError, match=r"1 degenerate \(zero-volume\) elements: 0"):
        TetMesh(flat, [[0, 1, 2, 3]])


def test_repeated_node_named():
    with pytest.raises(MeshError, match=r"repeat a node in elements 0"):
        TetMesh(CORNER, [[0, 1, 1, 3]])
