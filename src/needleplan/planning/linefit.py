"""The paper's iterative line-fit optimizer (section IV, steps 1-6).

It needs only a function ``simulate(pose) -> displaced targets (k, 3)``: any tissue model works
(neo-Hookean, linear, a user's own), as the paper stresses. The loop:

1. start on the line through the undeformed targets (SVD fit), entering at its intersection
   with the front surface, depth to the distal target;
2. simulate the insertion, get the displaced targets u_i;
3. fit a 3D line to them: centroid and first right singular vector of the centred matrix
   (eqs. 10-13), oriented into the tissue;
4. new insertion point = intersection of that line with the front surface plane;
5. new depth = distance from the insertion point to the foot of the perpendicular from the
   distal target (eq. 14);
6. stop when the parameters (x_s, z_s, yaw, pitch, depth) no longer change, or when the
   iteration settles into a 2-cycle (the proposal repeats the pose simulated two iterations
   before, and the last pose the one before that: the simulated map has
   a jump, from discrete mesh-adaptation events near the distal target, and has no fixed
   point; the better of the two poses is then the plan).

Stop rule ([choice], documented in docs/physics.md): every component changes by less than
``tolerance_rel`` of a scale, or by less than an absolute floor (``min_step_mm`` for lengths,
``min_step_deg`` for angles), whichever is larger: 1 %, 0.1 mm, 0.1 degree here by default (the
paper's rule, :data:`PAPER_STOP_RULE`), 0.1 %, 0.01 mm, 0.01 degree in the default scenario.
The scale of the lengths (x_s, z_s, depth) is the depth, so the rule does not depend on where
the coordinate origin is; that of each angle is its own magnitude. A single norm over mixed mm
and degrees would be dominated by depth and x_s and stop too early. The paper's relative norm
change is reported too.

Convergence is judged on the undamped fixed-point residual: the change that the paper's update
would still make (proposal - simulated parameters), per component, under the rule above. With
adaptive damping (beyond the paper) the step actually taken is a fraction of it; a small damped
step alone is not convergence. Each iteration records both (``change`` = the residual,
``step``), each as a ratio to its tolerance (``residual_ratio``, ``step_ratio``: <= 1 passes);
when the damped step passes but the residual does not, the optimizer stops with
``stop_reason = "stalled"`` (not converged, the best simulated pose is the plan).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import InputError
from needleplan.needle.pose import (
    NeedlePose,
    angles_from_direction,
    direction_from_angles,
    orthonormal_frame,
)

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

PARAMETER_NAMES = ("x_s_mm", "z_s_mm", "yaw_deg", "pitch_deg", "depth_mm")

#: The paper's stop rule as we read it: (tolerance_rel, min_step_mm, min_step_deg) = 1 % with
#: floors of 0.1 mm and 0.1 degree (the floors are ours: a relative change of a zero angle is
#: undefined). The functions here default to it; the scenario's default is tighter.
PAPER_STOP_RULE = (0.01, 0.1, 0.1)


@dataclass(frozen=True, eq=False)
class FrontPlane:
    """The insertion surface as a plane: a point (3,) mm and the outward unit normal (3,).

    The in-plane coordinates of an insertion point are its components along ``axes`` (2, 3);
    for the default front face y = 70 with normal +y these are x and z.
    """

    point: Array
    normal: Array

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=np.float64)
        if not np.linalg.norm(n) > 0:
            raise InputError("front plane normal must be non-zero")
        object.__setattr__(self, "normal", n / np.linalg.norm(n))
        object.__setattr__(self, "point", np.asarray(self.point, dtype=np.float64))

    @classmethod
    def y_plane(cls, y_mm: float) -> FrontPlane:
        """The plane y = y_mm with outward normal +y (the paper's front surface)."""
        return cls(np.array([0.0, y_mm, 0.0]), np.array([0.0, 1.0, 0.0]))

    @property
    def axes(self) -> Array:
        """Two in-plane unit axes (2, 3): x and z for a y-normal plane."""
        n = self.normal
        if abs(abs(n[1]) - 1.0) < 1e-12:
            return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        frame = orthonormal_frame(n)
        return frame[1:]

    def coordinates(self, point: ArrayLike) -> Array:
        """In-plane coordinates (2,) mm of a point (for the y-plane: its x and z)."""
        return self.axes @ np.asarray(point, dtype=np.float64)


def fit_line(points: ArrayLike, into: ArrayLike | None = None) -> tuple[Array, Array]:
    """Least-squares 3D line through points (k, 3): centroid (3,) and unit direction (3,).

    The direction is the right singular vector of the largest singular value of the centred
    point matrix (paper eqs. 11-13), oriented so that ``direction . into >= 0`` when ``into`` is
    given. Raises ValueError for fewer than two distinct points.
    """
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centroid = x.mean(axis=0)
    A = x - centroid
    if x.shape[0] < 2 or not np.linalg.norm(A) > 0:
        raise InputError("a line needs at least two distinct points")
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    v = vt[0]
    if into is not None and float(v @ np.asarray(into, dtype=np.float64)) < 0:
        v = -v
    return centroid, v


def intersect_plane(point: ArrayLike, direction: ArrayLike, plane: FrontPlane) -> Array:
    """Intersection (3,) of the line ``point + t direction`` with the plane."""
    p = np.asarray(point, dtype=np.float64)
    v = np.asarray(direction, dtype=np.float64)
    denom = float(v @ plane.normal)
    if abs(denom) < 1e-9:
        raise InputError("the line is parallel to the front surface: no insertion point")
    t = float((plane.point - p) @ plane.normal) / denom
    return p + t * v


def depth_to_distal(insertion_point: ArrayLike, direction: ArrayLike, distal: ArrayLike) -> float:
    """Eq. (14): depth (mm) from the insertion point to the distal target's foot on the line."""
    v = np.asarray(direction, dtype=np.float64)
    v = v / np.linalg.norm(v)
    return float((np.asarray(distal, float) - np.asarray(insertion_point, float)) @ v)


def pose_from_line(point: Array, direction: Array, targets: Array, plane: FrontPlane) -> NeedlePose:
    """Steps 4-5: the pose entering where the line meets the plane, depth from the distal target.

    The distal target is the one farthest along the line into the tissue.
    """
    entry = intersect_plane(point, direction, plane)
    along = (targets - entry) @ direction
    distal = targets[int(np.argmax(along))]
    depth = depth_to_distal(entry, direction, distal)
    if not depth > 0:
        raise InputError(f"the fitted line reaches the targets at depth {depth:.2f} mm <= 0")
    return NeedlePose(entry, direction, depth)


def initial_pose(targets: ArrayLike, plane: FrontPlane) -> NeedlePose:
    """Step 1: the needle along the line through the undeformed targets."""
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    point, direction = fit_line(t, into=-plane.normal)
    return pose_from_line(point, direction, t, plane)


def pose_from_parameters(params: ArrayLike, plane: FrontPlane) -> NeedlePose:
    """The pose of a parameter vector (x_s, z_s, yaw, pitch, depth): mm, mm, deg, deg, mm."""
    xs, zs, yaw, pitch, depth = (float(p) for p in np.asarray(params, dtype=np.float64))
    point = plane.point + xs * plane.axes[0] + zs * plane.axes[1]
    point = point - ((point - plane.point) @ plane.normal) * plane.normal
    return NeedlePose(point, direction_from_angles(yaw, pitch), max(depth, 1e-3))


def pose_parameters(pose: NeedlePose, plane: FrontPlane) -> Array:
    """The parameter vector (x_s, z_s, yaw, pitch, depth): mm, mm, deg, deg, mm."""
    xs, zs = plane.coordinates(pose.insertion_point)
    yaw, pitch = angles_from_direction(pose.direction)
    return np.array([xs, zs, yaw, pitch, pose.depth_mm])


def parameter_change(old: Array, new: Array) -> Array:
    """Parameter change ``new - old`` (5,), angle differences wrapped to [-180, 180) deg."""
    d = np.asarray(new, dtype=np.float64) - np.asarray(old, dtype=np.float64)
    d[2:4] = (d[2:4] + 180.0) % 360.0 - 180.0
    return d


def _tolerance_scale(
    new: Array, tolerance_rel: float, min_step_mm: float, min_step_deg: float
) -> Array:
    """Per-component tolerance (5,) of the stop rule at parameters ``new``."""
    depth = abs(float(new[4]))
    length_tol = max(tolerance_rel * depth, min_step_mm)
    angle_tol = np.maximum(tolerance_rel * np.abs(np.asarray(new[2:4], float)), min_step_deg)
    return np.array([length_tol, length_tol, angle_tol[0], angle_tol[1], length_tol])


def parameters_converged(
    old: Array, new: Array, tolerance_rel: float, min_step_mm: float, min_step_deg: float
) -> bool:
    """The component-wise stop rule (see the module docstring).

    Lengths (x_s, z_s, depth) are compared with ``tolerance_rel`` times the depth (the needle
    length in the tissue: independent of where the origin is), angles with ``tolerance_rel``
    times their own magnitude; ``min_step_mm`` and ``min_step_deg`` are floors.
    """
    return tolerance_ratio(old, new, tolerance_rel, min_step_mm, min_step_deg) <= 1.0


def tolerance_ratio(
    old: Array, new: Array, tolerance_rel: float, min_step_mm: float, min_step_deg: float
) -> float:
    """Largest component of ``|new - old|`` divided by its stop-rule tolerance at ``new``.

    The stop rule passes when the ratio is <= 1. A component with zero tolerance gives 0 when
    it does not change and infinity when it does.
    """
    scale = _tolerance_scale(new, tolerance_rel, min_step_mm, min_step_deg)
    d = np.abs(parameter_change(old, new))
    safe = np.where(scale > 0, scale, 1.0)
    ratio = np.where(scale > 0, d / safe, np.where(d > 0, np.inf, 0.0))
    return float(ratio.max())


@dataclass
class PlanIteration:
    """One simulation of the optimizer.

    Attributes
    ----------
    pose : the simulated pose
    parameters : (5,) x_s, z_s (mm), yaw, pitch (deg), depth (mm)
    targets_final : (k, 3) mm, displaced targets
    error_mm : sum of target distances to the inserted segment
    fitted_point, fitted_direction : (3,), the line fitted to the displaced targets
    next_parameters : (5,) parameters proposed from this simulation by the paper's update
    change : (5,) next_parameters - parameters: the undamped fixed-point residual
    relative_change : ||change|| / ||next_parameters|| (the paper's criterion)
    step : (5,) the step taken to the next pose (``change`` times ``damping_weight``)
    damping_weight : the damping factor w of this step (1: the paper's update)
    residual_ratio : max over components of |change| / tolerance (the stop rule: <= 1)
    step_ratio : the same for ``step``
    """

    pose: NeedlePose
    parameters: Array
    targets_final: Array
    error_mm: float
    fitted_point: Array
    fitted_direction: Array
    next_parameters: Array
    change: Array
    relative_change: float
    step: Array
    damping_weight: float
    residual_ratio: float
    step_ratio: float

    @property
    def residual_converged(self) -> bool:
        """The paper's update would change every parameter by less than its tolerance."""
        return self.residual_ratio <= 1.0

    @property
    def step_converged(self) -> bool:
        """The (damped) step taken is below the tolerance in every parameter."""
        return self.step_ratio <= 1.0

    def to_dict(self) -> dict[str, object]:
        """JSON-ready record: pose (mm, deg), error, targets, fitted line, parameter change."""
        return {
            "insertion_point": self.pose.insertion_point.tolist(),
            "direction": self.pose.direction.tolist(),
            "yaw_deg": self.pose.yaw_deg,
            "pitch_deg": self.pose.pitch_deg,
            "depth_mm": self.pose.depth_mm,
            "tip": self.pose.tip.tolist(),
            "error_mm": self.error_mm,
            "target_errors_mm": self.pose.distance_to_segment(self.targets_final).tolist(),
            "targets_final": self.targets_final.tolist(),
            "fitted_point": self.fitted_point.tolist(),
            "fitted_direction": self.fitted_direction.tolist(),
            "parameters": dict(zip(PARAMETER_NAMES, self.parameters.tolist(), strict=True)),
            "residual": dict(zip(PARAMETER_NAMES, self.change.tolist(), strict=True)),
            "residual_ratio": self.residual_ratio,
            "residual_converged": self.residual_converged,
            "step": dict(zip(PARAMETER_NAMES, self.step.tolist(), strict=True)),
            "step_ratio": self.step_ratio,
            "step_converged": self.step_converged,
            "damping_weight": self.damping_weight,
            "relative_change": self.relative_change,
        }


@dataclass
class PlanResult:
    """Outcome of the optimizer: the full history and the plan.

    ``stop_reason`` is ``"converged"`` (the undamped residual passes the stop rule: the
    paper's update would no longer change the parameters), ``"stalled"`` (damped only: the
    damped step passes the rule but the residual does not), ``"cycle"`` (the iteration
    alternates between two poses: the next pose repeats the pose simulated two iterations
    before, and the last pose the one before that) or ``"iteration limit"``. The plan is the
    last simulated pose when converged, otherwise the simulated pose with the smallest error.
    ``extra`` holds what callers add (for example ``"robustness"``).
    """

    converged: bool
    iterations: list[PlanIteration]
    targets_initial: Array
    stop_reason: str
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def final(self) -> PlanIteration:
        """The plan: the last iteration when converged, else the best simulated one."""
        return self.iterations[-1] if self.converged else self.best

    @property
    def last(self) -> PlanIteration:
        """The last simulated iteration."""
        return self.iterations[-1]

    @property
    def best(self) -> PlanIteration:
        """The simulated iteration with the smallest error."""
        return min(self.iterations, key=lambda it: it.error_mm)

    @property
    def errors_mm(self) -> list[float]:
        """Error of each simulation, mm."""
        return [it.error_mm for it in self.iterations]

    def plan_dict(self) -> dict[str, object]:
        """JSON-ready summary of the plan: pose, error, residual and step of its iteration."""
        f = self.final
        return {
            **f.pose.to_dict(),
            "error_mm": f.error_mm,
            "target_errors_mm": f.pose.distance_to_segment(f.targets_final).tolist(),
            "iteration": self.iterations.index(f) + 1,
            "residual": dict(zip(PARAMETER_NAMES, f.change.tolist(), strict=True)),
            "residual_ratio": f.residual_ratio,
            "residual_converged": f.residual_converged,
            "step": dict(zip(PARAMETER_NAMES, f.step.tolist(), strict=True)),
            "step_ratio": f.step_ratio,
            "step_converged": f.step_converged,
        }


def target_error(pose: NeedlePose, displaced: Array) -> float:
    """Sum over targets of the distance to the inserted needle segment, mm."""
    return float(pose.distance_to_segment(displaced).sum())


def optimize_insertion(
    simulate: Callable[[NeedlePose], ArrayLike],
    targets: ArrayLike,
    plane: FrontPlane,
    *,
    tolerance_rel: float = 0.01,
    max_iterations: int = 10,
    min_step_mm: float = 0.1,
    min_step_deg: float = 0.1,
    start: NeedlePose | None = None,
    callback: Callable[[PlanIteration], None] | None = None,
    damping: bool = False,
    depth_limit: Callable[[NeedlePose], float] | None = None,
) -> PlanResult:
    """Run the paper's optimizer.

    Parameters
    ----------
    simulate : callable
        ``simulate(pose) -> displaced targets (k, 3) mm`` (the tissue model).
    targets : (k, 3) mm
        Targets in undeformed coordinates.
    plane : FrontPlane
        The insertion surface.
    tolerance_rel, min_step_mm, min_step_deg : the stop rule (module docstring)
    max_iterations : simulations at most
    start : optional first pose (default: step 1 of the paper)
    callback : called with each PlanIteration
    damping : adaptive damping (beyond the paper): the next pose is p + w (proposal - p), with
        w = 1 halved (down to 1/16) whenever the step reverses its direction (scaled by the
        stop-rule tolerances). Off, the iteration is exactly the paper's. Either way the
        optimizer has converged only when the undamped residual (proposal - p) passes the stop
        rule; with damping it stops as ``"stalled"`` when only the damped step does.
    depth_limit : optional ``pose -> deepest admissible depth (mm)``; every pose is clamped to
        it before it is simulated (a needle may not leave the tissue)

    Returns
    -------
    PlanResult
    """
    t0 = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if t0.shape[0] < 2:
        raise InputError("the optimizer needs at least two targets to fit a line")
    tol = (tolerance_rel, min_step_mm, min_step_deg)
    pose = _limited(start or initial_pose(t0, plane), depth_limit)
    history: list[PlanIteration] = []
    converged = False
    reason = "iteration limit"
    weight = 1.0
    last_step: Array | None = None
    for k in range(max_iterations):  # noqa: B007
        displaced = np.asarray(simulate(pose), dtype=np.float64).reshape(t0.shape)
        params = pose_parameters(pose, plane)
        point, direction = fit_line(displaced, into=-plane.normal)
        proposal = _limited(pose_from_line(point, direction, displaced, plane), depth_limit)
        nxt = pose_parameters(proposal, plane)
        change = parameter_change(params, nxt)
        if damping:
            scale = _tolerance_scale(nxt, *tol)
            if last_step is not None and float((change / scale) @ (last_step / scale)) < 0:
                weight = max(weight / 2.0, 1.0 / 16.0)
            last_step = change
        step = weight * change if damping else change
        target = params + step
        it = PlanIteration(
            pose=pose,
            parameters=params,
            targets_final=displaced,
            error_mm=target_error(pose, displaced),
            fitted_point=point,
            fitted_direction=direction,
            next_parameters=nxt,
            change=change,
            relative_change=float(np.linalg.norm(change) / max(np.linalg.norm(nxt), 1e-300)),
            step=step,
            damping_weight=weight if damping else 1.0,
            residual_ratio=tolerance_ratio(params, nxt, *tol),
            step_ratio=tolerance_ratio(params, target, *tol),
        )
        history.append(it)
        log.debug(
            "iteration %d: error %.3f mm, residual/tol %.3g, step/tol %.3g",
            k + 1,
            it.error_mm,
            it.residual_ratio,
            it.step_ratio,
        )
        if callback is not None:
            callback(it)
        if it.residual_converged:
            converged = True
            reason = "converged"
            break
        if damping and it.step_converged:
            # damped only (undamped, step == residual): the damped iteration no longer moves
            # but the paper's update would; typically a jump of the simulated map.
            reason = "stalled"
            break
        if len(history) >= 3 and all(
            parameters_converged(a, b, *tol)
            for a, b in (
                (history[-2].parameters, target),
                (history[-3].parameters, history[-1].parameters),
            )
        ):
            # The next pose is the pose simulated two iterations ago, and the last pose the one
            # simulated two before it: the fixed-point map jumps
            # (a discrete mesh-adaptation event near the distal target) and the iteration
            # alternates between two poses. More iterations would only repeat them.
            reason = "cycle"
            break
        pose = _limited(pose_from_parameters(target, plane), depth_limit) if damping else proposal
    return PlanResult(converged, history, t0, reason)


def _limited(pose: NeedlePose, depth_limit: Callable[[NeedlePose], float] | None) -> NeedlePose:
    """The pose with its depth clamped to ``depth_limit(pose)`` (if given)."""
    if depth_limit is None:
        return pose
    limit = float(depth_limit(pose))
    if pose.depth_mm <= limit:
        return pose
    return NeedlePose(pose.insertion_point, pose.direction, limit)
