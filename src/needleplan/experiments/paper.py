"""The paper's experiment: nine target sets (Fig. 5), Tables II and III, and comparisons.

Each task (one target set with one method) is a pure function of picklable inputs, run by the
generic runner (:mod:`needleplan.batch`, Dask) with one BLAS thread per worker. Methods:

- ``linefit``: the paper's optimizer on the neo-Hookean tissue (Tables II and III), with our
  adaptive damping when the scenario asks for it (the default);
- ``paper-rule``: the same with the paper's exact, undamped update and its 1 % stop rule
  (:data:`~needleplan.planning.linefit.PAPER_STOP_RULE`; ``linefit`` uses the scenario's);
- ``linear``: the same optimizer on the linear-elastic tissue model, whose plan is then
  evaluated in the neo-Hookean tissue (the paper's argument for the non-linear model);
- ``nelder-mead``: scipy's derivative-free Nelder-Mead on the same five parameters and the same
  objective (the error of a simulated insertion), started from the paper's step 1.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from needleplan.insertion import InsertionError, simulate_insertion
from needleplan.needle.pose import NeedlePose
from needleplan.needle.validity import check_needle_path, depth_inside
from needleplan.planning.linefit import (
    PAPER_STOP_RULE,
    FrontPlane,
    PlanIteration,
    initial_pose,
    optimize_insertion,
    pose_from_parameters,
    pose_parameters,
    target_error,
)
from needleplan.scenario import Scenario

log = logging.getLogger(__name__)

#: [paper] Table II: set -> (iterations, first-iteration error mm, last-iteration error mm).
PAPER_TABLE_II: dict[int, tuple[int, float, float]] = {
    1: (3, 15.5, 0.6),
    2: (7, 11.5, 0.9),
    3: (6, 13.0, 0.4),
    4: (3, 7.4, 0.7),
    5: (3, 7.5, 0.8),
    6: (6, 4.9, 0.7),
    7: (3, 7.8, 0.3),
    8: (4, 4.4, 0.7),
    9: (3, 2.4, 0.4),
}
#: [paper] Table III (set 5): optimized insertion point (mm), depth (mm), yaw and pitch (deg).
PAPER_TABLE_III = {
    "targets": [[45.0, 15.0, 30.0], [45.0, 25.0, 30.0], [45.0, 35.0, 30.0]],
    "insertion_point": [43.1, 70.0, 25.9],
    "depth_mm": 59.0,
    "yaw_deg": 7.84,
    "pitch_deg": -2.97,
}
#: [choice] the Fig. 5 grid: x in {35, 45, 55}, z in {40, 30, 20} mm, numbered row by row.
TARGET_DEPTHS_Y_MM = (35.0, 25.0, 15.0)  # [paper] targets at y = 15, 25, 35; proximal first


def target_sets() -> dict[int, tuple[float, float]]:
    """Set number -> (x, z) mm of its target line (parallel to y)."""
    grid = [(x, z) for z in (40.0, 30.0, 20.0) for x in (35.0, 45.0, 55.0)]
    return {k + 1: xz for k, xz in enumerate(grid)}


def set_targets(set_id: int) -> np.ndarray:
    """Targets (3, 3) mm of a set, proximal first (the last is the distal target)."""
    x, z = target_sets()[set_id]
    return np.array([[x, y, z] for y in TARGET_DEPTHS_Y_MM])


@dataclass(frozen=True)
class Task:
    """One unit of work: a target set, a method, and the scenario (as a dict)."""

    set_id: int
    method: str  # "linefit" | "paper-rule" | "linear" | "nelder-mead"
    scenario: dict[str, Any]
    max_evaluations: int = 40
    robustness: bool = False  # re-simulate the plan at depth +/- 0.5 mm, heading +/- 0.5 deg
    #: methods run in the same task after ``method`` (only "paper-rule" after "linefit"):
    #: they share its simulations of the same poses, their results come in "companions"
    companions: tuple[str, ...] = ()


def _front(sc: Scenario) -> FrontPlane:
    if sc.mesh.kind == "phantom":
        return FrontPlane.y_plane(sc.mesh.size_mm[1])
    raise ValueError("the paper's experiment needs the phantom mesh (front face y = y_max)")


def _simulator(
    sc: Scenario, targets: np.ndarray, model: str | None = None
) -> tuple[Callable[[NeedlePose], np.ndarray], int]:
    """``simulate(pose) -> displaced targets`` on the scenario's tissue, and its node count."""
    if model is not None:
        sc = sc.model_copy(update={"material": sc.material.model_copy(update={"model": model})})
    problem = sc.build(check_pose=False)  # the scenario's pose is not used

    def simulate(pose: NeedlePose):
        check_needle_path(problem.tissue.mesh, pose)  # a needle in air is infeasible
        return simulate_insertion(
            problem.tissue, pose, problem.law, targets, problem.settings
        ).targets_final

    return simulate, problem.tissue.mesh.n_nodes


class _Memo:
    """``simulate(pose)`` that remembers its results by pose, for the methods of one task.

    The same pose gives the same answer: a simulation is a pure function of its inputs.
    """

    def __init__(self, simulate: Callable[[NeedlePose], np.ndarray]) -> None:
        self.simulate = simulate
        self.done: dict[tuple[bytes, bytes, float], np.ndarray] = {}
        self.hits = 0

    def __call__(self, pose: NeedlePose) -> np.ndarray:
        key = (pose.insertion_point.tobytes(), pose.direction.tobytes(), float(pose.depth_mm))
        if key in self.done:
            self.hits += 1
        else:
            self.done[key] = self.simulate(pose)
        return self.done[key].copy()


def run_task(task: Task, report: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run one task; returns a JSON-ready dictionary. Pure, apart from ``report`` messages."""
    from threadpoolctl import threadpool_limits

    targets = set_targets(task.set_id)
    sc = Scenario.model_validate(task.scenario).with_targets(targets)
    plane = _front(sc)
    t0 = time.perf_counter()

    def say(**msg: Any) -> None:
        if report is not None:
            report({"set": task.set_id, "method": task.method, **msg})

    bad = [m for m in task.companions if (task.method, m) != ("linefit", "paper-rule")]
    if bad:
        raise ValueError(f"{task.method!r} tasks take no companion {bad[0]!r}")
    with threadpool_limits(limits=1):
        opt = sc.optimizer
        if task.method in ("linefit", "linear", "paper-rule"):
            model = "linear" if task.method == "linear" else None
            simulate, n_nodes = _simulator(sc, targets, model)
            if task.companions:
                simulate = _Memo(simulate)
            mesh = sc.load_mesh()

            def plan(method: str) -> tuple[dict[str, Any], PlanIteration]:
                """The method's plan: its result (JSON-ready) and its last iteration."""
                done: list[PlanIteration] = []

                def on_iteration(it: PlanIteration) -> None:
                    done.append(it)
                    say(iteration=len(done), error_mm=it.error_mm)

                stop = PAPER_STOP_RULE if method == "paper-rule" else opt.stop_rule
                res = optimize_insertion(
                    simulate,
                    targets,
                    plane,
                    tolerance_rel=stop[0],
                    max_iterations=opt.max_iterations,
                    min_step_mm=stop[1],
                    min_step_deg=stop[2],
                    callback=on_iteration,
                    damping=opt.adaptive_damping and method != "paper-rule",
                    depth_limit=lambda pose: depth_inside(mesh, pose),
                )
                final = res.final
                return {
                    "set": task.set_id,
                    "method": method,
                    "targets": targets.tolist(),
                    "converged": res.converged,
                    "stop_reason": res.stop_reason,
                    "iterations": [it.to_dict() for it in res.iterations],
                    "n_simulations": len(res.iterations),
                    "first_error_mm": res.iterations[0].error_mm,
                    "last_error_mm": final.error_mm,
                    "insertion_point": final.pose.insertion_point.tolist(),
                    "yaw_deg": final.pose.yaw_deg,
                    "pitch_deg": final.pose.pitch_deg,
                    "depth_mm": final.pose.depth_mm,
                    "plan": res.plan_dict(),
                    "residual_ratio": final.residual_ratio,
                    "step_ratio": final.step_ratio,
                    "mesh_nodes": n_nodes,
                    "robustness": None,
                }, final

            out, final = plan(task.method)
            if task.robustness:
                from needleplan.planning.robustness import plan_robustness

                say(robustness=True)
                rob = plan_robustness(simulate, final.pose, final.targets_final)
                out["robustness"] = rob.to_dict()
            if task.companions:
                assert isinstance(simulate, _Memo)
                out["wall_time_s"] = time.perf_counter() - t0
                companions = []
                for method in task.companions:
                    t1, hits = time.perf_counter(), simulate.hits
                    other, _ = plan(method)
                    # simulations this method shares with the ones before it in the task
                    other["shared_simulations"] = simulate.hits - hits
                    other["wall_time_s"] = time.perf_counter() - t1
                    companions.append(other)
                out["companions"] = companions
                return out
            if task.method == "linear":
                # the linear plan inserted into the (true) neo-Hookean tissue
                nh, _ = _simulator(sc, targets, "neo-hookean")
                displaced = nh(final.pose)
                out["error_in_neo_hookean_mm"] = target_error(final.pose, displaced)
        elif task.method == "nelder-mead":
            from scipy.optimize import minimize

            simulate, n_nodes = _simulator(sc, targets)
            start = pose_parameters(initial_pose(targets, plane), plane)
            evals: list[tuple[list[float], float]] = []

            def objective(p: np.ndarray) -> float:
                try:
                    pose = pose_from_parameters(p, plane)
                    err = target_error(pose, simulate(pose))
                except (InsertionError, ValueError) as exc:
                    log.debug("infeasible pose %s: %s", p, exc)
                    err = 1e3
                evals.append((list(map(float, p)), err))
                say(evaluation=len(evals), error_mm=min(e for _, e in evals))
                return err

            steps = np.array([2.0, 2.0, 2.0, 2.0, 2.0])
            simplex = np.vstack([start] + [start + np.diag(steps)[i] for i in range(5)])
            res_nm = minimize(
                objective,
                start,
                method="Nelder-Mead",
                options={
                    "maxfev": task.max_evaluations,
                    "initial_simplex": simplex,
                    "xatol": 0.05,
                    "fatol": 0.01,
                },
            )
            best_p, best_e = min(evals, key=lambda pe: pe[1])
            pose = pose_from_parameters(np.array(best_p), plane)
            out = {
                "set": task.set_id,
                "method": task.method,
                "targets": targets.tolist(),
                "n_simulations": len(evals),
                "first_error_mm": evals[0][1],
                "last_error_mm": best_e,
                "converged": bool(res_nm.success),
                "insertion_point": pose.insertion_point.tolist(),
                "yaw_deg": pose.yaw_deg,
                "pitch_deg": pose.pitch_deg,
                "depth_mm": pose.depth_mm,
                "history_mm": [e for _, e in evals],
                "mesh_nodes": n_nodes,
            }
        else:
            raise ValueError(f"unknown method {task.method!r}")
    out["wall_time_s"] = time.perf_counter() - t0
    return out
