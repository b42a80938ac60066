"""Targets as material points: fixed reference coordinates, followed through the deformation."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.mesh.locate import PointLocator, PointOutsideMeshError

Array = NDArray[np.float64]


class MaterialPoints:
    """Points (k, 3) mm given in undeformed coordinates, located in the (changing) reference mesh.

    Call :meth:`locate` whenever the reference mesh changes (mesh adaptation); positions are
    interpolated linearly inside the host element.
    """

    def __init__(self, reference_points: ArrayLike) -> None:
        p = np.array(reference_points, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(p)):
            raise ValueError("target coordinates must be finite numbers (mm)")
        self.reference = p
        self.elements = np.zeros(len(p), dtype=np.int64)
        self.bary = np.zeros((len(p), 4))

    def __len__(self) -> int:
        return int(self.reference.shape[0])

    def locate(self, reference_nodes: Array, tets: NDArray[np.int64]) -> None:
        """Find host elements and barycentric coordinates in the reference mesh."""
        if len(self) == 0:
            return
        try:
            self.elements, self.bary = PointLocator(reference_nodes, tets).locate(
                self.reference, strict=True, tol=1e-9
            )
        except PointOutsideMeshError as exc:
            first = int(exc.indices[0])
            raise ValueError(
                f"target {first} at {self.reference[first].tolist()} mm lies outside the tissue"
            ) from exc

    def positions(self, current_nodes: Array, tets: NDArray[np.int64]) -> Array:
        """Current positions (k, 3) mm given current node positions (n, 3)."""
        if len(self) == 0:
            return np.zeros((0, 3))
        return np.einsum("ka,kai->ki", self.bary, current_nodes[tets[self.elements]])
