"""Compensation for seeds released on withdrawal: aim so that the released seeds land as planned.

The planner sees only a function ``land(pose, release_depths_mm) -> landed positions (s, 3)``
(for example :func:`needleplan.withdrawal.simulate_withdrawal`). A fixed-point iteration on the
landing error moves the aim points: start with the planned seeds as aims; the needle is the
paper's line fitted through the aims (SVD, entry where it meets the front surface, depth to the
distal aim, :func:`needleplan.planning.linefit.pose_from_line`) and each seed is released at its
aim's depth along it; then every aim moves by the landing error ``planned - landed``, until the
largest error is below ``tolerance_mm`` or the iteration limit. The plan is the iteration with
the smallest largest error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.needle.pose import NeedlePose
from needleplan.planning.linefit import FrontPlane, fit_line, pose_from_line

Array = NDArray[np.float64]


@dataclass
class ReleaseIteration:
    """One simulation: the pose, the release depths (s,) mm, where the seeds landed (s, 3) mm."""

    pose: NeedlePose
    release_depths_mm: Array
    landed: Array
    errors_mm: Array


@dataclass
class ReleasePlan:
    """Outcome: every iteration, whether the largest landing error met the tolerance."""

    iterations: list[ReleaseIteration] = field(default_factory=list)
    converged: bool = False

    @property
    def best(self) -> ReleaseIteration:
        """The iteration with the smallest largest landing error."""
        return min(self.iterations, key=lambda it: float(it.errors_mm.max(initial=0.0)))


def needle_through(aims: Array, plane: FrontPlane) -> tuple[NeedlePose, Array]:
    """The paper's needle through aim points (s, 3) and each aim's depth (s,) mm along it."""
    point, direction = fit_line(aims, into=-plane.normal)
    pose = pose_from_line(point, direction, aims, plane)
    depths = (aims - pose.insertion_point) @ pose.direction
    return pose, np.clip(depths, 1e-3, pose.depth_mm)


def optimize_release(
    land: Callable[[NeedlePose, Array], ArrayLike],
    planned: ArrayLike,
    plane: FrontPlane,
    *,
    tolerance_mm: float = 0.2,
    max_iterations: int = 6,
    start: tuple[NeedlePose, Array] | None = None,
) -> ReleasePlan:
    """Fixed-point iteration on the aim points until released seeds land on ``planned``.

    Parameters
    ----------
    land : pose, release depths (s,) mm -> landed seed positions (s, 3) mm
    planned : (s, 3) mm, where the seeds should rest (at least two distinct points)
    plane : the insertion surface
    tolerance_mm : stop when every seed lands within this distance, mm
    max_iterations : simulations at most
    start : first pose and release depths (default: the line through the planned seeds)
    """
    target = np.asarray(planned, dtype=np.float64).reshape(-1, 3)
    aims = target.copy()
    out = ReleasePlan()
    for k in range(max_iterations):
        pose, depths = start if (k == 0 and start is not None) else needle_through(aims, plane)
        landed = np.asarray(land(pose, depths), dtype=np.float64).reshape(-1, 3)
        err = target - landed
        out.iterations.append(ReleaseIteration(pose, depths, landed, np.linalg.norm(err, axis=1)))
        if float(out.iterations[-1].errors_mm.max(initial=0.0)) <= tolerance_mm:
            out.converged = True
            break
        aims = aims + err
    return out
