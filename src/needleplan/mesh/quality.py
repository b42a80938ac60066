"""Per-element quality measures of linear tetrahedra: dihedral angles and radius ratio.

All functions are vectorized over elements and accept either orientation of a tet; a degenerate
(flat) tet gets a minimum dihedral angle of 0 degrees and a radius ratio of 0.
Units: coordinates in mm, angles in degrees, volumes in mm^3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.mesh.tetmesh import TET_FACES, signed_volumes

if TYPE_CHECKING:
    from needleplan.mesh.tetmesh import TetMesh

# For each edge in TET_EDGES, the two local vertices NOT on it: the dihedral angle at the edge is
# the angle between the faces opposite those two vertices.
_OPPOSITE = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]], dtype=np.int64)


def _as_arrays(nodes: ArrayLike, tets: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    nodes_a = np.asarray(nodes, dtype=np.float64)
    tets_a = np.asarray(tets, dtype=np.int64)
    if nodes_a.ndim != 2 or nodes_a.shape[1] != 3:
        raise ValueError(f"nodes must have shape (n, 3), got {nodes_a.shape}")
    if tets_a.ndim != 2 or tets_a.shape[1] != 4:
        raise ValueError(f"tets must have shape (m, 4), got {tets_a.shape}")
    return nodes_a, tets_a


def _outward_face_normals(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Outward area-weighted normals (m, 4, 3) of the faces opposite each vertex of x (m, 4, 3)."""
    f = x[:, TET_FACES, :]  # (m, 4, 3 vertices, 3 coords)
    n = np.cross(f[:, :, 1] - f[:, :, 0], f[:, :, 2] - f[:, :, 0])
    d = x[:, 1:, :] - x[:, :1, :]
    vol6 = np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2]))
    # TET_FACES point outward for positive tets; flip for negative ones (flat tets keep +1).
    sign = np.where(vol6 < 0.0, -1.0, 1.0)
    return n * sign[:, None, None]


def dihedral_angles(nodes: ArrayLike, tets: ArrayLike) -> NDArray[np.float64]:
    """Compute the dihedral angles of every element at its six edges.

    Parameters
    ----------
    nodes : array_like, shape (n, 3)
        Node coordinates, mm.
    tets : array_like of int, shape (m, 4)
        Node indices of each tet (either orientation).

    Returns
    -------
    numpy.ndarray, shape (m, 6)
        Interior dihedral angle in degrees at each edge, in the order of
        :data:`needleplan.mesh.tetmesh.TET_EDGES` (01, 02, 03, 12, 13, 23).
        A regular tet has all six equal to arccos(1/3) = 70.5288 degrees.
    """
    nodes_a, tets_a = _as_arrays(nodes, tets)
    normals = _outward_face_normals(nodes_a[tets_a])
    a = normals[:, _OPPOSITE[:, 0], :]
    b = normals[:, _OPPOSITE[:, 1], :]
    cos_part = np.einsum("ijk,ijk->ij", a, b)
    sin_part = np.linalg.norm(np.cross(a, b), axis=2)
    # Interior angle = pi - angle between the outward normals (arctan2 is accurate near 0 and pi).
    return np.degrees(np.pi - np.arctan2(sin_part, cos_part))


def min_dihedral_angle(nodes: ArrayLike, tets: ArrayLike) -> NDArray[np.float64]:
    """Compute the smallest dihedral angle (m,) in degrees of every element.

    See :func:`dihedral_angles` for the arguments.
    """
    return dihedral_angles(nodes, tets).min(axis=1)


def radius_ratio(nodes: ArrayLike, tets: ArrayLike) -> NDArray[np.float64]:
    """Compute the normalized radius ratio 3 r / R of every element.

    Parameters
    ----------
    nodes : array_like, shape (n, 3)
        Node coordinates, mm.
    tets : array_like of int, shape (m, 4)
        Node indices of each tet (either orientation).

    Returns
    -------
    numpy.ndarray, shape (m,)
        3 * inradius / circumradius (dimensionless): 1 for the regular tet, 0 for a degenerate one.

    Notes
    -----
    With d_i = x_i - x_0, the circumcentre offset is ``c = N / (12 V)`` with
    ``N = |d1|^2 d2 x d3 + |d2|^2 d3 x d1 + |d3|^2 d1 x d2``, and the inradius is ``3 V / A``
    (A the total face area), so ``3 r / R = 108 V^2 / (A |N|)``: no division by the volume.
    """
    nodes_a, tets_a = _as_arrays(nodes, tets)
    x = nodes_a[tets_a]
    d = x[:, 1:, :] - x[:, :1, :]
    d1, d2, d3 = d[:, 0], d[:, 1], d[:, 2]
    c23, c31, c12 = np.cross(d2, d3), np.cross(d3, d1), np.cross(d1, d2)
    vol = np.einsum("ij,ij->i", d1, c23) / 6.0
    sq = (d**2).sum(axis=2)
    num = sq[:, 0:1] * c23 + sq[:, 1:2] * c31 + sq[:, 2:3] * c12
    area = 0.5 * np.linalg.norm(_outward_face_normals(x), axis=2).sum(axis=1)
    denom = area * np.linalg.norm(num, axis=1)
    out = np.zeros(x.shape[0])
    np.divide(108.0 * vol**2, denom, out=out, where=denom > 0.0)
    return np.minimum(out, 1.0)


@dataclass(frozen=True)
class QualityReport:
    """Summary of the element quality of a mesh.

    Attributes
    ----------
    n_nodes, n_elements : int
        Mesh size.
    min_dihedral_deg : float
        Smallest dihedral angle over all elements, degrees.
    mean_min_dihedral_deg : float
        Mean over elements of each element's smallest dihedral angle, degrees.
    min_radius_ratio, mean_radius_ratio : float
        Smallest and mean normalized radius ratio 3 r / R (1 = regular tet).
    min_volume_mm3, max_volume_mm3 : float
        Smallest and largest signed element volume, mm^3.
    """

    n_nodes: int
    n_elements: int
    min_dihedral_deg: float
    mean_min_dihedral_deg: float
    min_radius_ratio: float
    mean_radius_ratio: float
    min_volume_mm3: float
    max_volume_mm3: float

    @classmethod
    def from_mesh(cls, mesh: TetMesh) -> QualityReport:
        """Compute the report of a :class:`~needleplan.mesh.tetmesh.TetMesh`."""
        mda = min_dihedral_angle(mesh.nodes, mesh.tets)
        rr = radius_ratio(mesh.nodes, mesh.tets)
        vol = signed_volumes(mesh.nodes, mesh.tets)
        return cls(
            n_nodes=mesh.n_nodes,
            n_elements=mesh.n_elements,
            min_dihedral_deg=float(mda.min()),
            mean_min_dihedral_deg=float(mda.mean()),
            min_radius_ratio=float(rr.min()),
            mean_radius_ratio=float(rr.mean()),
            min_volume_mm3=float(vol.min()),
            max_volume_mm3=float(vol.max()),
        )

    def summary(self) -> str:
        """One-line human-readable summary."""
        return (
            f"{self.n_nodes} nodes, {self.n_elements} tets; min dihedral "
            f"{self.min_dihedral_deg:.2f} deg (mean of element minima "
            f"{self.mean_min_dihedral_deg:.2f}); radius ratio min {self.min_radius_ratio:.3f}, "
            f"mean {self.mean_radius_ratio:.3f}; volume {self.min_volume_mm3:.4g}.."
            f"{self.max_volume_mm3:.4g} mm^3"
        )
