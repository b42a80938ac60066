"""Brachytherapy dosimetry: AAPM TG-43U1 seeds, dose grids, structures and DVH metrics."""

from needleplan.dosimetry.dvh import cumulative_dvh, implant_metrics
from needleplan.dosimetry.grid import DoseGrid, dose_on_grid
from needleplan.dosimetry.structures import CylinderY, Ellipsoid
from needleplan.dosimetry.tg43 import (
    MODEL_6711,
    SEED_MODELS,
    SeedModel,
    dose_rate,
    geometry_factor_line,
    seed_model,
    total_dose_Gy,
)

__all__ = [
    "MODEL_6711",
    "SEED_MODELS",
    "CylinderY",
    "DoseGrid",
    "Ellipsoid",
    "SeedModel",
    "cumulative_dvh",
    "dose_on_grid",
    "dose_rate",
    "geometry_factor_line",
    "implant_metrics",
    "seed_model",
    "total_dose_Gy",
]
