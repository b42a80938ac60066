"""High-level entry points that mirror the CLI: simulate a scenario (and, later, plan it)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from needleplan.errors import ScenarioError
from needleplan.insertion import InsertionResult, StepRecord, simulate_insertion
from needleplan.needle.pose import NeedlePose
from needleplan.needle.validity import check_needle_path
from needleplan.planning.linefit import FrontPlane, PlanIteration, PlanResult, optimize_insertion
from needleplan.planning.robustness import plan_robustness
from needleplan.scenario import Problem, Scenario


def simulate(
    scenario: Scenario | None = None,
    *,
    base_dir: str | Path | None = None,
    keep_frames: bool = False,
    progress: Callable[[StepRecord], None] | None = None,
) -> tuple[InsertionResult, Problem]:
    """Run the insertion a scenario describes (default: the embedded paper scenario).

    Returns the result and the built problem (mesh, tissue, pose, law, targets, settings).

    Raises
    ------
    WorkLimitError
        If the scenario implies more work than its ``limits`` allow (before anything is built).
    NeedlePathError
        If a target lies outside the tissue, or the needle does not enter through the surface
        heading inward, or would leave the tissue before its tip reaches the depth.
    ScenarioError, MeshError, InsertionError, SolverError
        Other invalid input, or a failed insertion.
    """
    sc = scenario or Scenario.default()
    problem = sc.build(Path(base_dir) if base_dir else None, keep_frames=keep_frames)
    result = simulate_insertion(
        problem.tissue, problem.pose, problem.law, problem.targets, problem.settings, progress
    )
    return result, problem


def front_plane(problem: Problem, scenario: Scenario) -> FrontPlane:
    """The insertion surface: y = ``optimizer.front_y_mm``, or the mesh's largest y."""
    y = scenario.optimizer.front_y_mm
    if y is None:
        y = float(problem.tissue.mesh.nodes[:, 1].max())
    return FrontPlane.y_plane(y)


def plan(
    scenario: Scenario | None = None,
    *,
    base_dir: str | Path | None = None,
    callback: Callable[[PlanIteration], None] | None = None,
    progress: Callable[[StepRecord], None] | None = None,
    robustness: bool = True,
) -> tuple[PlanResult, Problem]:
    """Optimize insertion point, heading and depth for the scenario's targets (paper, sec. IV).

    The scenario's needle pose is ignored: the optimizer starts on the undeformed target line,
    so at least two distinct targets are needed (else :class:`ScenarioError`).
    Every pose it proposes is checked like a scenario's (:func:`check_needle_path`): a pose
    whose needle would leave the tissue raises :class:`~needleplan.errors.NeedlePathError`.
    With ``robustness`` the plan is re-simulated with depth +/- 0.5 mm and yaw, pitch
    +/- 0.5 deg (six more insertions); the :class:`~needleplan.planning.robustness.Robustness`
    is in ``result.extra["robustness"]``.
    """
    sc = scenario or Scenario.default()
    distinct = np.unique(np.asarray(sc.targets.points_mm, dtype=np.float64), axis=0)
    if distinct.shape[0] < 2:
        raise ScenarioError(
            f"targets.points_mm: the optimizer fits a line through the targets and needs at "
            f"least two distinct ones, got {len(sc.targets.points_mm)} target(s) at "
            f"{distinct.shape[0]} point(s)"
        )
    problem = sc.build(Path(base_dir) if base_dir else None, check_pose=False)
    mesh = problem.tissue.mesh

    def simulate(pose: NeedlePose):
        check_needle_path(mesh, pose)  # every pose the planner proposes must enter the tissue
        return simulate_insertion(
            problem.tissue, pose, problem.law, problem.targets, problem.settings, progress
        ).targets_final

    opt = sc.optimizer
    result = optimize_insertion(
        simulate,
        problem.targets,
        front_plane(problem, sc),
        tolerance_rel=opt.tolerance_rel,
        max_iterations=opt.max_iterations,
        min_step_mm=opt.min_step_mm,
        min_step_deg=opt.min_step_deg,
        callback=callback,
        damping=opt.adaptive_damping,
    )
    if robustness:
        final = result.final
        result.extra["robustness"] = plan_robustness(simulate, final.pose, final.targets_final)
    return result, problem
