"""Tetrahedral meshes: the data type, quality measures, the built-in phantom, file I/O, point location."""

from needleplan.mesh.tetmesh import TetMesh, signed_volumes

__all__ = ["TetMesh", "signed_volumes"]
