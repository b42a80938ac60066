"""Shared fixtures: small structured tet meshes built independently of the phantom generator."""

from __future__ import annotations

import numpy as np
import pytest

from needleplan.mesh.tetmesh import TetMesh, signed_volumes

#: Overrides of a fast embedded-needle scenario (coarse uniform mesh, plain tets, 2 mm steps).
FAST_EMBEDDED = [
    "mesh.preset=uniform",
    "mesh.element_size_mm=15",
    "needle.depth_mm=40",
    "simulation.step_mm=2",
    'material.element="linear_tet"',
]

# Kuhn (Freudenthal) split of the unit cube into 6 tets along the main diagonal 0-7.
_CUBE_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]]
)
_KUHN = np.array(
    [[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]]
)


def box_mesh(shape=(2, 2, 2), size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)) -> TetMesh:
    """Structured box of nx*ny*nz cubes, each split into 6 tets; node sets on the 6 faces."""
    nx, ny, nz = shape
    xs = [np.linspace(o, o + s, k + 1) for o, s, k in zip(origin, size, shape, strict=True)]
    X, Y, Z = np.meshgrid(*xs, indexing="ij")
    nodes = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    ii, jj, kk = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    base = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    corners = base[:, None, :] + _CUBE_CORNERS[None, :, :]
    cid = nid(corners[..., 0], corners[..., 1], corners[..., 2])  # (cells, 8)
    tets = cid[:, _KUHN].reshape(-1, 4)
    vol = signed_volumes(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    lo = np.asarray(origin, dtype=float)
    hi = lo + np.asarray(size, dtype=float)
    tol = 1e-9 * max(size)
    sets = {
        "xmin": np.flatnonzero(np.abs(nodes[:, 0] - lo[0]) < tol),
        "xmax": np.flatnonzero(np.abs(nodes[:, 0] - hi[0]) < tol),
        "ymin": np.flatnonzero(np.abs(nodes[:, 1] - lo[1]) < tol),
        "ymax": np.flatnonzero(np.abs(nodes[:, 1] - hi[1]) < tol),
        "zmin": np.flatnonzero(np.abs(nodes[:, 2] - lo[2]) < tol),
        "zmax": np.flatnonzero(np.abs(nodes[:, 2] - hi[2]) < tol),
    }
    return TetMesh(nodes, tets, node_sets=sets)


@pytest.fixture
def cube():
    """A 3x3x3-cell unit cube."""
    return box_mesh((3, 3, 3))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
