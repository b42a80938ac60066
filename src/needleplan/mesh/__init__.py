"""Tetrahedral meshes: the data type, quality, the built-in phantom, file I/O, point location."""

from needleplan.mesh.io import from_meshio, orient_tets, read_mesh, to_meshio, write_mesh
from needleplan.mesh.locate import (
    PointLocator,
    PointOutsideMeshError,
    barycentric_coordinates,
    interpolate,
)
from needleplan.mesh.phantom import box_with_ellipsoid, element_size_for_nodes
from needleplan.mesh.quality import (
    QualityReport,
    dihedral_angles,
    min_dihedral_angle,
    radius_ratio,
)
from needleplan.mesh.tetmesh import TetMesh, signed_volumes

__all__ = [
    "PointLocator",
    "PointOutsideMeshError",
    "QualityReport",
    "TetMesh",
    "barycentric_coordinates",
    "box_with_ellipsoid",
    "dihedral_angles",
    "element_size_for_nodes",
    "from_meshio",
    "interpolate",
    "min_dihedral_angle",
    "orient_tets",
    "radius_ratio",
    "read_mesh",
    "signed_volumes",
    "to_meshio",
    "write_mesh",
]
