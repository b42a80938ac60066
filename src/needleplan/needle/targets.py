"""Targets as material points, followed through the deformation and through mesh adaptation.

A target is a point of an element, given by barycentric coordinates: its reference position is
the barycentric combination of the element's reference nodes, its current position that of the
current nodes. Mesh adaptation moves one node in the reference mesh; the targets then keep their
*current* positions (the deformed configuration is what the adaptation preserves) and get new
host elements and reference coordinates (:meth:`MaterialPoints.follow`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import InsertionError, NeedlePathError
from needleplan.mesh.locate import PointLocator, PointOutsideMeshError

Array = NDArray[np.float64]


class MaterialPoints:
    """Points (k, 3) mm given in undeformed coordinates, tracked as material points.

    :meth:`locate` finds them in the reference mesh at the start; after mesh adaptation
    :meth:`follow` keeps their current positions. Positions are interpolated linearly inside
    the host element.
    """

    def __init__(self, reference_points: ArrayLike) -> None:
        p = np.array(reference_points, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(p)):
            raise NeedlePathError("target coordinates must be finite numbers (mm)", field="targets")
        self.reference = p
        self.elements = np.zeros(len(p), dtype=np.int64)
        self.bary = np.zeros((len(p), 4))

    def __len__(self) -> int:
        return int(self.reference.shape[0])

    def locate(
        self,
        reference_nodes: Array,
        tets: NDArray[np.int64],
        locator: PointLocator | None = None,
    ) -> None:
        """Find host elements and barycentric coordinates in the reference mesh.

        ``locator``: one of this reference mesh (default: built here).
        """
        if len(self) == 0:
            return
        loc = PointLocator(reference_nodes, tets) if locator is None else locator
        try:
            self.elements, self.bary = loc.locate(self.reference, strict=True, tol=1e-9)
        except PointOutsideMeshError as exc:
            bad = [int(i) + 1 for i in exc.indices]  # numbered from 1, as in the outputs
            shown = ", ".join(map(str, bad[:5])) + (
                f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            )
            first = bad[0] - 1
            raise NeedlePathError(
                f"target(s) {shown} of {len(self)} lie outside the tissue (target {first + 1} at "
                f"{self.reference[first].tolist()} mm)",
                field="targets",
            ) from exc

    def follow(
        self,
        current_positions: Array,
        reference_nodes: Array,
        current_nodes: Array,
        tets: NDArray[np.int64],
    ) -> None:
        """Re-locate the targets at ``current_positions`` (k, 3) mm in the current mesh.

        Used after mesh adaptation: positions stay continuous, reference coordinates update.
        """
        if len(self) == 0:
            return
        elements, bary, inside = PointLocator(current_nodes, tets, lazy=True).locate_nearest(
            current_positions, tol=1e-9
        )
        if not inside.all():
            first = int(np.flatnonzero(~inside)[0])
            raise InsertionError(
                f"target {first + 1} at {current_positions[first].tolist()} mm left the tissue"
            )
        self.elements, self.bary = elements, bary
        self.reference = np.einsum("ka,kai->ki", bary, reference_nodes[tets[elements]])

    def positions(self, current_nodes: Array, tets: NDArray[np.int64]) -> Array:
        """Current positions (k, 3) mm given current node positions (n, 3)."""
        if len(self) == 0:
            return np.zeros((0, 3))
        return np.einsum("ka,kai->ki", self.bary, current_nodes[tets[self.elements]])
