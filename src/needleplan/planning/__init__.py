"""Planning: choose insertion point, heading and depth from any ``simulate(pose) -> targets``."""

from needleplan.planning.linefit import (
    FrontPlane,
    PlanIteration,
    PlanResult,
    depth_to_distal,
    fit_line,
    initial_pose,
    intersect_plane,
    optimize_insertion,
    pose_parameters,
)
from needleplan.planning.robustness import Robustness, plan_robustness

__all__ = [
    "FrontPlane",
    "PlanIteration",
    "PlanResult",
    "Robustness",
    "depth_to_distal",
    "fit_line",
    "initial_pose",
    "intersect_plane",
    "optimize_insertion",
    "plan_robustness",
    "pose_parameters",
]
