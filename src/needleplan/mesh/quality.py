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

from needleplan.errors import InputError
from needleplan.mesh.tetmesh import TET_FACES, signed_volumes

if TYPE_CHECKING:
    from needleplan.mesh.tetmesh import TetMesh

# For each edge in TET_EDGES, the two local vertices NOT on it: the dihedral angle at the edge is
# the angle between the faces opposite those two vertices.
_OPPOSITE = ((2, 3), (1, 3), (1, 2), (0, 3), (0, 2), (0, 1))

# Computations use one contiguous (m,) array per vertex and coordinate ("structure of arrays"):
# several times faster than (m, 4, 3) fancy indexing and np.cross for large meshes.
_Vec = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


def _as_arrays(nodes: ArrayLike, tets: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    nodes_a = np.asarray(nodes, dtype=np.float64)
    tets_a = np.asarray(tets, dtype=np.int64)
    if nodes_a.ndim != 2 or nodes_a.shape[1] != 3:
        raise InputError(f"nodes must have shape (n, 3), got {nodes_a.shape}")
    if tets_a.ndim != 2 or tets_a.shape[1] != 4:
        raise InputError(f"tets must have shape (m, 4), got {tets_a.shape}")
    return nodes_a, tets_a


def _vertices(nodes: NDArray[np.float64], tets: NDArray[np.int64]) -> list[_Vec]:
    """Coordinates of the 4 vertices of every tet, as 4 triples of (m,) arrays."""
    coords = np.ascontiguousarray(nodes.T)
    cols = np.ascontiguousarray(tets.T)
    return [(coords[0][c], coords[1][c], coords[2][c]) for c in cols]


def _sub(a: _Vec, b: _Vec) -> _Vec:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a: _Vec, b: _Vec) -> _Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: _Vec, b: _Vec) -> NDArray[np.float64]:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a: _Vec) -> NDArray[np.float64]:
    return np.sqrt(_dot(a, a))


def _outward_face_normals(p: list[_Vec]) -> list[_Vec]:
    """Outward normals (length = twice the face area) of the faces opposite each vertex."""
    d1, d2, d3 = _sub(p[1], p[0]), _sub(p[2], p[0]), _sub(p[3], p[0])
    vol6 = _dot(d1, _cross(d2, d3))
    # TET_FACES point outward for positive tets; flip for negative ones (flat tets keep +1).
    sign = np.where(vol6 < 0.0, -1.0, 1.0)
    out = []
    for a, b, c in TET_FACES:
        n = _cross(_sub(p[b], p[a]), _sub(p[c], p[a]))
        out.append((n[0] * sign, n[1] * sign, n[2] * sign))
    return out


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
    normals = _outward_face_normals(_vertices(nodes_a, tets_a))
    out = np.empty((tets_a.shape[0], 6))
    for e, (k, j) in enumerate(_OPPOSITE):
        a, b = normals[k], normals[j]
        # Interior angle = pi - angle between outward normals (arctan2: accurate near 0 and pi).
        out[:, e] = np.pi - np.arctan2(_norm(_cross(a, b)), _dot(a, b))
    return np.degrees(out, out=out)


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
    p = _vertices(nodes_a, tets_a)
    d1, d2, d3 = _sub(p[1], p[0]), _sub(p[2], p[0]), _sub(p[3], p[0])
    c23, c31, c12 = _cross(d2, d3), _cross(d3, d1), _cross(d1, d2)
    vol = _dot(d1, c23) / 6.0
    s1, s2, s3 = _dot(d1, d1), _dot(d2, d2), _dot(d3, d3)
    num = tuple(s1 * c23[i] + s2 * c31[i] + s3 * c12[i] for i in range(3))
    area = 0.5 * sum(_norm(n) for n in _outward_face_normals(p))
    denom = area * _norm(num)  # type: ignore[arg-type]
    out = np.zeros(tets_a.shape[0])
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
