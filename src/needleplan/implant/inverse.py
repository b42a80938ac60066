"""A simple, documented inverse-planning step on the template lattice.

The candidate plans are regular seed lattices ([choice], modelled on the "modified uniform
loading" of permanent prostate implants):

- needles in every ``hole_pitch_mm``-th template hole whose (x, z) lies inside the prostate's
  widest cross-section shrunk by ``margin_mm``, and farther than ``urethra_clearance_mm`` from
  the urethra's axis (if there is a urethra);
- seeds every ``seed_pitch_mm`` along each needle, over the prostate's chord at that hole
  shrunk by ``margin_mm``, centred on the chord; neighbouring holes are staggered by half a
  pitch (a checkerboard in (i + j)) so that seeds do not line up across needles;
- one air-kerma strength for all seeds, fixed by linearity (dose is proportional to S_K) so
  that the prescription dose covers ``coverage`` (96 %) of the prostate: V100 >= 96 % and
  D90 >= the prescription by construction.

:func:`choose_lattice` evaluates candidate margins and lattice offsets and returns the one of
smallest V150 among those needing at most ``max_strength_U`` per seed; all dose on the rested
anatomy (planned seed positions) on the dose grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from needleplan.dosimetry.dvh import dose_covering_fraction, volume_receiving_pct
from needleplan.dosimetry.grid import DoseGrid
from needleplan.dosimetry.structures import CylinderY, Ellipsoid
from needleplan.dosimetry.tg43 import SeedModel, dose_rate, total_dose_Gy


@dataclass
class LatticePlan:
    """A candidate: needles (hole (x, z) mm, seed depths mm), strength U and its metrics."""

    margin_mm: float
    offset_xz_mm: tuple[float, float]
    needles: list[dict[str, Any]]
    strength_U: float
    D90_Gy: float
    V100_pct: float
    V150_pct: float

    @property
    def n_seeds(self) -> int:
        """Number of seeds."""
        return sum(len(n["seed_depths_mm"]) for n in self.needles)


def lattice_needles(
    prostate: Ellipsoid,
    front_y_mm: float,
    *,
    template_spacing_mm: float = 5.0,
    hole_pitch_mm: float = 10.0,
    seed_pitch_mm: float = 10.0,
    margin_mm: float = 4.0,
    urethra: CylinderY | None = None,
    urethra_clearance_mm: float = 6.0,
    offset_xz_mm: tuple[float, float] = (0.0, 0.0),
) -> list[dict[str, Any]]:
    """The needles of one lattice: ``[{"hole_mm": [x, z], "seed_depths_mm": [...]}, ...]``."""
    cx, cy, cz = prostate.centre_mm
    ax, ay, az = prostate.semi_axes_mm
    step = hole_pitch_mm / template_spacing_mm
    if abs(step - round(step)) > 1e-9:
        raise ValueError("hole_pitch_mm must be a multiple of the template spacing")
    kx, kz = np.ceil(ax / hole_pitch_mm) + 1, np.ceil(az / hole_pitch_mm) + 1
    xs = cx + offset_xz_mm[0] + hole_pitch_mm * np.arange(-kx, kx + 1)
    zs = cz + offset_xz_mm[1] + hole_pitch_mm * np.arange(-kz, kz + 1)
    needles = []
    for j, z in enumerate(zs):
        for i, x in enumerate(xs):
            q = ((x - cx) / (ax - margin_mm)) ** 2 + ((z - cz) / (az - margin_mm)) ** 2
            if q > 1.0:
                continue
            if (
                urethra is not None
                and np.hypot(x - urethra.centre_xz_mm[0], z - urethra.centre_xz_mm[1])
                < urethra_clearance_mm
            ):
                continue
            half = ay * np.sqrt(max(0.0, 1.0 - ((x - cx) / ax) ** 2 - ((z - cz) / az) ** 2))
            half -= margin_mm
            if half <= 0:
                continue
            offset = 0.5 * seed_pitch_mm * ((i + j + int(kx + kz)) % 2)
            n = int(np.floor((2 * half - offset) / seed_pitch_mm)) + 1
            if n < 2:
                continue
            ys = cy + half - offset - seed_pitch_mm * np.arange(n)
            ys += 0.5 * ((cy - half) - ys[-1])  # centre the column in the chord
            needles.append(
                {
                    "hole_mm": [float(x), float(z)],
                    "seed_depths_mm": [float(front_y_mm - y) for y in ys],
                }
            )
    return needles


def evaluate_lattice(
    needles: list[dict[str, Any]],
    front_y_mm: float,
    prostate_points: np.ndarray,
    prescription_Gy: float,
    coverage: float,
    model: SeedModel,
    formalism: str = "line",
) -> tuple[float, float, float, float]:
    """Strength (U) giving the prescription to ``coverage`` of the prostate; D90, V100, V150.

    Returns (strength U, D90 Gy, V100 %, V150 %) of the planned seeds at that strength.
    """
    seeds = np.array(
        [
            [n["hole_mm"][0], front_y_mm - d, n["hole_mm"][1]]
            for n in needles
            for d in n["seed_depths_mm"]
        ]
    )
    per_U = total_dose_Gy(dose_rate(prostate_points, seeds, 1.0, model, None, formalism), model)
    strength = prescription_Gy / dose_covering_fraction(per_U, coverage)
    dose = strength * per_U
    return (
        strength,
        dose_covering_fraction(dose, 0.90),
        volume_receiving_pct(dose, prescription_Gy),
        volume_receiving_pct(dose, 1.5 * prescription_Gy),
    )


def choose_lattice(
    prostate: Ellipsoid,
    front_y_mm: float,
    grid: DoseGrid,
    prescription_Gy: float,
    model: SeedModel,
    *,
    margins_mm: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0),
    offsets_xz_mm: tuple[tuple[float, float], ...] = (
        (0.0, 0.0),
        (5.0, 0.0),
        (0.0, 5.0),
        (5.0, 5.0),
    ),
    coverage: float = 0.96,
    max_strength_U: float = 1.0,
    urethra: CylinderY | None = None,
    **lattice: Any,
) -> LatticePlan:
    """Of all candidate lattices (margins x offsets), the one of smallest V150.

    Each candidate's strength gives the prescription dose to ``coverage`` of the prostate
    (so V100 >= coverage and D90 >= the prescription by construction); candidates needing more
    than ``max_strength_U`` per seed (too few seeds) are dropped.
    """
    pts = grid.points()
    pts = pts[prostate.contains(pts)]
    cands = []
    for off in offsets_xz_mm:
        for m in margins_mm:
            needles = lattice_needles(
                prostate, front_y_mm, margin_mm=m, urethra=urethra, offset_xz_mm=off, **lattice
            )
            if not needles:
                continue
            s, d90, v100, v150 = evaluate_lattice(
                needles, front_y_mm, pts, prescription_Gy, coverage, model
            )
            if s <= max_strength_U:
                cands.append(LatticePlan(m, tuple(off), needles, s, d90, v100, v150))
    if not cands:
        raise ValueError(f"no lattice needs at most {max_strength_U} U per seed")
    return min(cands, key=lambda c: (c.V150_pct, c.n_seeds))
