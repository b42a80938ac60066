"""Analytic structures of the phantom: prostate ellipsoid, urethra and rectum cylinders.

Each structure answers ``contains(points) -> bool mask``; all coordinates in mm, in the rested
(undeformed) anatomy. Cylinders run along y (the needle direction of the template) and may be
clipped to a y range and to the tissue box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Ellipsoid:
    """Axis-aligned ellipsoid: centre (3,) mm, semi-axes (3,) mm."""

    centre_mm: tuple[float, float, float]
    semi_axes_mm: tuple[float, float, float]

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Points (p, 3) mm inside (boundary included)."""
        p = np.asarray(points, float).reshape(-1, 3)
        q = (p - np.asarray(self.centre_mm)) / np.asarray(self.semi_axes_mm)
        return (q**2).sum(axis=1) <= 1.0

    @property
    def volume_mm3(self) -> float:
        """Exact volume, mm^3."""
        a, b, c = self.semi_axes_mm
        return 4.0 / 3.0 * np.pi * a * b * c


@dataclass(frozen=True)
class CylinderY:
    """Cylinder along y: axis through (x, z) = centre_xz_mm, radius mm, y in y_range_mm.

    ``box_lo``/``box_hi`` (mm), if given, clip it to the tissue block.
    """

    centre_xz_mm: tuple[float, float]
    radius_mm: float
    y_range_mm: tuple[float, float] = (-np.inf, np.inf)
    box_lo: tuple[float, float, float] | None = None
    box_hi: tuple[float, float, float] | None = None

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Points (p, 3) mm inside (boundary included)."""
        p = np.asarray(points, float).reshape(-1, 3)
        dx = p[:, 0] - self.centre_xz_mm[0]
        dz = p[:, 2] - self.centre_xz_mm[1]
        inside = (dx**2 + dz**2 <= self.radius_mm**2) & (p[:, 1] >= self.y_range_mm[0])
        inside &= p[:, 1] <= self.y_range_mm[1]
        if self.box_lo is not None:
            inside &= np.all(p >= np.asarray(self.box_lo), axis=1)
        if self.box_hi is not None:
            inside &= np.all(p <= np.asarray(self.box_hi), axis=1)
        return inside
