"""Regular dose grids over the anatomy and the dose of a set of seeds on them.

A grid is the set of voxel centres ``origin + spacing * (i, j, k)``, mm; array values are stored
with index order (i, j, k) = (x, y, z). Every voxel has the volume ``spacing**3`` mm^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.dosimetry.tg43 import MODEL_6711, SeedModel, dose_rate, total_dose_Gy

Array = NDArray[np.float64]


@dataclass(frozen=True)
class DoseGrid:
    """Voxel centres of a box: origin (3,) mm of the first centre, spacing mm, shape (3,)."""

    origin_mm: tuple[float, float, float]
    spacing_mm: float
    shape: tuple[int, int, int]

    @classmethod
    def covering(cls, lo: ArrayLike, hi: ArrayLike, spacing_mm: float = 1.0) -> DoseGrid:
        """The grid of voxels of size ``spacing_mm`` that tile the box [lo, hi] (centres inside).

        The box is split into whole voxels (the count rounds to the nearest integer, at least
        one), centred in the box.
        """
        if not spacing_mm > 0:
            raise ValueError(f"grid spacing must be > 0 mm, got {spacing_mm!r}")
        lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
        n = np.maximum(1, np.round((hi_a - lo_a) / spacing_mm).astype(int))
        centre = 0.5 * (lo_a + hi_a)
        origin = centre - 0.5 * (n - 1) * spacing_mm
        return cls(tuple(map(float, origin)), float(spacing_mm), tuple(map(int, n)))

    @property
    def voxel_volume_mm3(self) -> float:
        """Volume of one voxel, mm^3."""
        return self.spacing_mm**3

    @property
    def n_voxels(self) -> int:
        """Number of voxels."""
        return int(np.prod(self.shape))

    def axes(self) -> list[Array]:
        """The three coordinate vectors of the voxel centres, mm."""
        return [self.origin_mm[a] + self.spacing_mm * np.arange(self.shape[a]) for a in range(3)]

    def points(self) -> Array:
        """Voxel centres (n_voxels, 3) mm in (i, j, k) C order."""
        X, Y, Z = np.meshgrid(*self.axes(), indexing="ij")
        return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


def dose_on_grid(
    grid: DoseGrid,
    seeds_mm: ArrayLike,
    strength_U: ArrayLike,
    model: SeedModel = MODEL_6711,
    axes: ArrayLike | None = None,
    formalism: str = "line",
    chunk_points: int = 65536,
) -> Array:
    """Total dose (Gy) of a permanent implant at every voxel centre, shape ``grid.shape``.

    Parameters
    ----------
    grid : DoseGrid
    seeds_mm : (s, 3) mm, seed centres
    strength_U : scalar or (s,), air-kerma strength, U
    model, axes, formalism : see :func:`needleplan.dosimetry.tg43.dose_rate`
    chunk_points : points per vectorized block (bounds memory at about 50 x chunk x s bytes)
    """
    pts = grid.points()
    s = np.asarray(seeds_mm, np.float64).reshape(-1, 3)
    rate = np.zeros(pts.shape[0])
    if s.shape[0]:
        for start in range(0, pts.shape[0], chunk_points):
            blk = slice(start, start + chunk_points)
            rate[blk] = dose_rate(pts[blk], s, strength_U, model, axes, formalism)
    return total_dose_Gy(rate, model).reshape(grid.shape)
