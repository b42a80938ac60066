"""Dose-volume histograms and the usual prostate-implant metrics.

Conventions ([choice], the usual voxel counting): a structure is the set of voxels whose centre
lies in it, each of volume v. With the n voxel doses sorted in decreasing order d_1 >= ... >=
d_n, the dose covering a volume V (D_V: the minimum dose of the hottest V) is d_k with
k = ceil(V / v); D_x% uses V = x % of the structure; V_x (percent of the structure receiving
at least a dose) counts voxels with dose >= that dose.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def dose_covering_fraction(doses: ArrayLike, fraction: float) -> float | None:
    """D_x (Gy): minimum dose of the hottest ``fraction`` (0..1] of the voxels; None if empty."""
    d = np.sort(np.asarray(doses, float).ravel())[::-1]
    if d.size == 0:
        return None
    k = min(d.size, max(1, math.ceil(fraction * d.size - 1e-9)))
    return float(d[k - 1])


def dose_covering_volume(doses: ArrayLike, volume_mm3: float, voxel_mm3: float) -> float | None:
    """D_V (Gy): minimum dose of the hottest ``volume_mm3``; None if the structure is smaller."""
    d = np.sort(np.asarray(doses, float).ravel())[::-1]
    k = max(1, math.ceil(volume_mm3 / voxel_mm3 - 1e-9))
    if d.size < k:
        return None
    return float(d[k - 1])


def volume_receiving_pct(doses: ArrayLike, dose_Gy: float) -> float | None:
    """V (percent of the voxels) receiving at least ``dose_Gy``; None if empty."""
    d = np.asarray(doses, float).ravel()
    if d.size == 0:
        return None
    return float(100.0 * np.count_nonzero(d >= dose_Gy) / d.size)


def cumulative_dvh(doses: ArrayLike, bins_Gy: ArrayLike) -> Array:
    """Cumulative DVH: percent of the voxels (len(bins),) receiving at least each bin dose."""
    d = np.sort(np.asarray(doses, float).ravel())
    b = np.asarray(bins_Gy, float)
    if d.size == 0:
        return np.full(b.shape, np.nan)
    return 100.0 * (d.size - np.searchsorted(d, b, side="left")) / d.size


def implant_metrics(
    dose: ArrayLike,
    prescription_Gy: float,
    voxel_mm3: float,
    prostate: ArrayLike,
    urethra: ArrayLike | None = None,
    rectum: ArrayLike | None = None,
) -> dict[str, float | None]:
    """Prostate D90, V100, V150, urethra D10 and rectum D2cc of a dose grid.

    Parameters
    ----------
    dose : (...) Gy
    prescription_Gy : prescribed dose, Gy
    voxel_mm3 : voxel volume, mm^3
    prostate, urethra, rectum : boolean masks of ``dose``'s shape (urethra, rectum optional)

    Returns
    -------
    dict with ``D90_Gy``, ``V100_pct``, ``V150_pct``, ``urethra_D10_Gy``, ``rectum_D2cc_Gy``
    (None where the structure is absent or, for D2cc, smaller than 2 cm^3)
    """
    d = np.asarray(dose, float)
    pd = d[np.asarray(prostate, bool)]
    out: dict[str, float | None] = {
        "D90_Gy": dose_covering_fraction(pd, 0.90),
        "V100_pct": volume_receiving_pct(pd, prescription_Gy),
        "V150_pct": volume_receiving_pct(pd, 1.5 * prescription_Gy),
        "urethra_D10_Gy": None,
        "rectum_D2cc_Gy": None,
    }
    if urethra is not None:
        out["urethra_D10_Gy"] = dose_covering_fraction(d[np.asarray(urethra, bool)], 0.10)
    if rectum is not None:
        out["rectum_D2cc_Gy"] = dose_covering_volume(d[np.asarray(rectum, bool)], 2000.0, voxel_mm3)
    return out
