"""How much a plan's error grows when the needle is placed slightly off the plan.

A plan is a pose; a robot or a template places the needle to within some tolerance. This
module re-simulates the plan with one parameter perturbed at a time (depth by +/- 0.5 mm, yaw
and pitch by +/- 0.5 degree about the insertion point, by default) and reports the error of
each insertion. It needs only the planner's ``simulate(pose) -> displaced targets``: six extra
simulations per plan.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from needleplan.errors import NeedleplanError
from needleplan.needle.pose import NeedlePose, direction_from_angles

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Perturbation:
    """One perturbed insertion: ``parameter`` (depth_mm, yaw_deg, pitch_deg) moved by ``delta``.

    ``error_mm`` is the sum of target distances to the perturbed needle (NaN when the
    simulation failed, with the reason in ``failure``); ``target_errors_mm`` (k,) per target.
    """

    parameter: str
    delta: float
    pose: NeedlePose
    error_mm: float
    target_errors_mm: tuple[float, ...]
    failure: str | None = None

    def to_dict(self) -> dict[str, object]:
        """JSON-ready record (NaN errors become None)."""
        ok = self.failure is None
        return {
            "parameter": self.parameter,
            "delta": self.delta,
            "error_mm": self.error_mm if ok else None,
            "target_errors_mm": list(self.target_errors_mm) if ok else None,
            "yaw_deg": self.pose.yaw_deg,
            "pitch_deg": self.pose.pitch_deg,
            "depth_mm": self.pose.depth_mm,
            "failure": self.failure,
        }


@dataclass(frozen=True)
class Robustness:
    """The plan's error and the errors of its perturbed insertions."""

    plan_error_mm: float
    depth_delta_mm: float
    heading_delta_deg: float
    perturbations: tuple[Perturbation, ...]

    @property
    def max_error_mm(self) -> float:
        """Largest error over the perturbed insertions (NaN if one failed)."""
        errors = [p.error_mm for p in self.perturbations]
        return float(max(errors)) if not any(np.isnan(errors)) else float("nan")

    def error(self, parameter: str, delta: float) -> float:
        """Error (mm) of the insertion with ``parameter`` moved by ``delta``."""
        for p in self.perturbations:
            if p.parameter == parameter and p.delta == delta:
                return p.error_mm
        raise KeyError(f"no perturbation {parameter} {delta:+g}")

    def to_dict(self) -> dict[str, object]:
        """JSON-ready record: the deltas, each perturbed error and the largest."""
        m = self.max_error_mm
        return {
            "plan_error_mm": self.plan_error_mm,
            "depth_delta_mm": self.depth_delta_mm,
            "heading_delta_deg": self.heading_delta_deg,
            "max_error_mm": None if np.isnan(m) else m,
            "perturbations": [p.to_dict() for p in self.perturbations],
        }


def perturbed_poses(
    pose: NeedlePose, depth_delta_mm: float = 0.5, heading_delta_deg: float = 0.5
) -> list[tuple[str, float, NeedlePose]]:
    """The six perturbed poses: depth -/+, yaw -/+, pitch -/+ (same insertion point).

    Heading changes turn the needle about the insertion point in the yaw/pitch convention of
    :func:`needleplan.needle.pose.direction_from_angles`.
    """
    p, yaw, pitch, depth = pose.insertion_point, pose.yaw_deg, pose.pitch_deg, pose.depth_mm
    out: list[tuple[str, float, NeedlePose]] = []
    for sign in (-1.0, 1.0):
        d = sign * depth_delta_mm
        out.append(("depth_mm", d, NeedlePose(p, pose.direction, max(depth + d, 1e-3))))
    for name in ("yaw_deg", "pitch_deg"):
        for sign in (-1.0, 1.0):
            d = sign * heading_delta_deg
            y, q = (yaw + d, pitch) if name == "yaw_deg" else (yaw, pitch + d)
            out.append((name, d, NeedlePose(p, direction_from_angles(y, q), depth)))
    return out


def plan_robustness(
    simulate: Callable[[NeedlePose], ArrayLike],
    pose: NeedlePose,
    targets_final: ArrayLike,
    *,
    depth_delta_mm: float = 0.5,
    heading_delta_deg: float = 0.5,
) -> Robustness:
    """Errors of the plan's insertion with depth, yaw and pitch perturbed one at a time.

    Parameters
    ----------
    simulate : callable
        ``simulate(pose) -> displaced targets (k, 3) mm`` (the planner's tissue model).
    pose : NeedlePose
        The plan.
    targets_final : (k, 3) mm
        Displaced targets of the plan's own insertion (for its error; not re-simulated).
    depth_delta_mm, heading_delta_deg : the perturbations (+/- each)

    Returns
    -------
    Robustness
        A simulation that fails (a NeedleplanError or ValueError) is recorded with NaN error.
    """
    plan_error = float(pose.distance_to_segment(np.asarray(targets_final, float)).sum())
    results = []
    for name, delta, p in perturbed_poses(pose, depth_delta_mm, heading_delta_deg):
        try:
            displaced = np.asarray(simulate(p), dtype=np.float64).reshape(-1, 3)
        except (NeedleplanError, ValueError) as exc:
            log.warning("robustness: the insertion with %s %+g failed: %s", name, delta, exc)
            results.append(Perturbation(name, delta, p, float("nan"), (), str(exc)))
            continue
        e = p.distance_to_segment(displaced)
        results.append(Perturbation(name, delta, p, float(e.sum()), tuple(e.tolist())))
    return Robustness(plan_error, depth_delta_mm, heading_delta_deg, tuple(results))
