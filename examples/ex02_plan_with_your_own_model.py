"""Example 2: the paper's planner with a tissue model of your own.

The optimizer needs only ``simulate(pose) -> displaced targets``. Here the "tissue" is a toy
model: every target is dragged along the needle by an amount that decays with its distance from
the needle axis, and the whole gland rotates a little about the x axis in proportion to the
insertion depth (as a prostate does about the pubic bone). The planner compensates for both.

Run: ``python examples/ex02_plan_with_your_own_model.py``.
"""

from __future__ import annotations

import numpy as np

from needleplan.needle import NeedlePose
from needleplan.planning import FrontPlane, optimize_insertion

TARGETS = np.array([[40.0, 35.0, 32.0], [40.0, 25.0, 32.0], [40.0, 15.0, 32.0]])  # mm
PIVOT = np.array([45.0, 20.0, 60.0])  # mm, rotation centre (a "pubic bone" above the gland)


def toy_tissue(pose: NeedlePose) -> np.ndarray:
    """Displaced targets (3, 3) mm for a needle pose."""
    rel = TARGETS - pose.insertion_point
    along = rel @ pose.direction
    radial = np.linalg.norm(rel - np.outer(along, pose.direction), axis=1)
    drag = 4.0 * np.exp(-radial / 5.0)  # mm along the needle, strongest near the axis
    angle = np.deg2rad(0.05 * pose.depth_mm)  # rotation about x, growing with depth
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    rotated = (TARGETS - PIVOT) @ R.T + PIVOT
    return rotated + drag[:, None] * pose.direction


def run() -> dict[str, float]:
    """Plan against the toy model; returns the errors and the plan."""
    res = optimize_insertion(toy_tissue, TARGETS, FrontPlane.y_plane(70.0))
    final = res.final.pose
    return {
        "converged": float(res.converged),
        "simulations": float(len(res.iterations)),
        "first_error_mm": res.iterations[0].error_mm,
        "final_error_mm": res.final.error_mm,
        "entry_x_mm": float(final.insertion_point[0]),
        "entry_z_mm": float(final.insertion_point[2]),
        "yaw_deg": final.yaw_deg,
        "pitch_deg": final.pitch_deg,
        "depth_mm": final.depth_mm,
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key:>16s}: {value: .4f}")
