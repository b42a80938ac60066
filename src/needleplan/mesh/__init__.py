"""Tetrahedral meshes: the data type, quality, the built-in phantom, file I/O, point location.

Names are imported on first use.
"""

from typing import TYPE_CHECKING

from needleplan._lazy import lazy_exports

if TYPE_CHECKING:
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

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "from_meshio": "needleplan.mesh.io",
        "orient_tets": "needleplan.mesh.io",
        "read_mesh": "needleplan.mesh.io",
        "to_meshio": "needleplan.mesh.io",
        "write_mesh": "needleplan.mesh.io",
        "PointLocator": "needleplan.mesh.locate",
        "PointOutsideMeshError": "needleplan.mesh.locate",
        "barycentric_coordinates": "needleplan.mesh.locate",
        "interpolate": "needleplan.mesh.locate",
        "box_with_ellipsoid": "needleplan.mesh.phantom",
        "element_size_for_nodes": "needleplan.mesh.phantom",
        "QualityReport": "needleplan.mesh.quality",
        "dihedral_angles": "needleplan.mesh.quality",
        "min_dihedral_angle": "needleplan.mesh.quality",
        "radius_ratio": "needleplan.mesh.quality",
        "TetMesh": "needleplan.mesh.tetmesh",
        "signed_volumes": "needleplan.mesh.tetmesh",
    },
)
