"""Seed deposition: where seeds land in the rested anatomy, and the per-needle tasks.

Mode (a), the paper's assumption ("full insertion"): the seeds are material points (the targets
of the simulation); at full insertion each seed is deposited on the needle at the foot of the
perpendicular from its displaced position (the point of the needle nearest to it: the paper's
error is the distance between the two). When the needle is withdrawn the hyperelastic tissue
returns to rest and carries the deposited seed with it, so the seed lands at the rest (reference)
position of the material point that sat at the deposit point at full insertion: the deposit
point is located in the deformed mesh and mapped back with its barycentric coordinates. A needle
that passes exactly through the displaced seed positions therefore lands every seed where it was
planned. [choice] The seed keeps the needle's direction as its axis.

Mode (b) ("withdrawal"): the needle is withdrawn in quasi-static steps and each seed is released
at the retracting tip when the tip reaches the seed's depth along the needle
(:func:`needleplan.withdrawal.simulate_withdrawal`); the seed rests at the reference position of
the tissue that was at the tip then. Uncompensated: the needle along the planned line, seeds
released at their planned depths. Compensated: :func:`needleplan.planning.release.optimize_release`
moves the aim points by the landing error until the seeds land as planned.

Needles are independent: each is inserted and withdrawn with the hyperelastic tissue returning
to its rest state afterwards (history-free: no damage, plasticity or seed interaction is
modelled), so every needle starts from the same rested anatomy and can run as its own task.

Each task is a pure function of JSON data (``needle_task(spec) -> dict``), deterministic and
quiet, so that the runner can send it to any Dask worker.
"""

from __future__ import annotations

import json
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.insertion import InsertionResult, simulate_insertion
from needleplan.mesh.locate import PointLocator
from needleplan.needle.pose import NeedlePose
from needleplan.planning.linefit import FrontPlane, depth_to_distal, optimize_insertion
from needleplan.scenario import Problem, Scenario

Array = NDArray[np.float64]

FULL_INSERTION_MODES = ("uncompensated_full_insertion", "compensated_full_insertion")
WITHDRAWAL_MODES = ("uncompensated_withdrawal", "compensated_withdrawal")
NOT_COMPUTED = "not computed: withdrawal simulation unavailable"


def withdrawal_available() -> bool:
    """Whether the insertion module offers a withdrawal simulation (mode b)."""
    import needleplan.insertion as ins

    return callable(getattr(ins, "simulate_withdrawal", None))


def withdrawal_note() -> str:
    """Why mode (b) is not in the results (empty when it is)."""
    return "" if withdrawal_available() else NOT_COMPUTED


#: [choice] A compensating needle stops this far inside the tissue when its plan would push the
#: tip out of the block (the distal seed is then placed as deep as the tissue allows), mm.
EXIT_MARGIN_MM = 2.0


def within_tissue(problem: Problem, pose: NeedlePose) -> NeedlePose:
    """The pose with its depth clamped to :data:`EXIT_MARGIN_MM` before the needle would exit."""
    from needleplan.needle.validity import depth_inside

    limit = depth_inside(problem.tissue.mesh, pose, EXIT_MARGIN_MM)
    if pose.depth_mm <= limit:
        return pose
    return NeedlePose(pose.insertion_point, pose.direction, limit)


def withdrawal_task(spec: dict[str, Any]) -> dict[str, Any]:
    """One needle in mode (b): seeds released on withdrawal, uncompensated or compensated.

    ``spec`` as :func:`needle_task` with ``mode`` "uncompensated_withdrawal" or
    "compensated_withdrawal". Returns (JSON-ready) ``pose``, ``release_depths_mm``,
    ``seeds_released_mm``, ``seeds_landed_mm``, ``seed_errors_mm``, ``simulations`` and, when
    compensated, ``converged`` and ``errors_max_mm`` (per simulation).
    """
    from needleplan.planning.release import needle_through, optimize_release
    from needleplan.withdrawal import simulate_withdrawal

    problem = _problem(json.dumps(spec["scenario"], sort_keys=True), spec["seeds_mm"])
    seeds = np.asarray(spec["seeds_mm"], np.float64)
    runs: list[Any] = []

    def land(pose: NeedlePose, depths: Array) -> Array:
        pose = within_tissue(problem, pose)
        depths = np.minimum(depths, pose.depth_mm)
        runs.append(
            simulate_withdrawal(
                problem.tissue, pose, problem.law, depths, settings=problem.settings
            )
        )
        return runs[-1].seeds_landed_mm

    plane = FrontPlane.y_plane(float(spec["front_y_mm"]))
    straight = planned_line_pose(spec["hole_mm"], seeds)
    start = (straight, np.clip((seeds - straight.insertion_point) @ straight.direction, 1e-3, None))
    if spec["mode"] == "uncompensated_withdrawal":
        plan = optimize_release(land, seeds, plane, max_iterations=1, start=start)
    elif spec["mode"] == "compensated_withdrawal":
        plan = optimize_release(land, seeds, plane, start=needle_through(seeds, plane))
    else:
        raise ValueError(f"unknown mode {spec['mode']!r}")
    best = plan.best
    res = runs[plan.iterations.index(best)]
    return {
        "pose": best.pose.to_dict(),
        "release_depths_mm": best.release_depths_mm.tolist(),
        "seeds_released_mm": res.seeds_released_mm.tolist(),
        "seeds_landed_mm": best.landed.tolist(),
        "seed_errors_mm": best.errors_mm.tolist(),
        "simulations": len(plan.iterations),
        "converged": plan.converged,
        "errors_max_mm": [float(it.errors_mm.max()) for it in plan.iterations],
    }


def rest_positions(result: InsertionResult, tets: NDArray[np.int64], points: ArrayLike) -> Array:
    """Rest positions (p, 3) mm of the material points at ``points`` in the final deformed state.

    The points are located in the deformed mesh (reference nodes + displacement) and their
    barycentric coordinates interpolate the reference nodes. Points just outside the deformed
    mesh use the nearest element's coordinates (extrapolation).
    """
    deformed = result.reference_nodes + result.displacement
    loc = PointLocator(deformed, tets, lazy=True)
    elements, bary, _ = loc.locate_nearest(np.asarray(points, np.float64).reshape(-1, 3))
    return np.einsum("pa,pak->pk", bary, result.reference_nodes[tets[elements]])


def deposit_points(pose: NeedlePose, displaced: ArrayLike) -> Array:
    """Mode (a) deposit points (p, 3) mm: the needle's points nearest the displaced seeds."""
    x = np.asarray(displaced, np.float64).reshape(-1, 3)
    s = np.clip((x - pose.insertion_point) @ pose.direction, 0.0, pose.depth_mm)
    return pose.point_at(s)


def planned_line_pose(hole_point: ArrayLike, seeds: ArrayLike) -> NeedlePose:
    """The needle along the template hole's line (-y), to the distal seed's depth."""
    p = np.asarray(hole_point, np.float64)
    v = np.array([0.0, -1.0, 0.0])
    s = np.asarray(seeds, np.float64).reshape(-1, 3)
    distal = s[int(np.argmax((s - p) @ v))]
    return NeedlePose(p, v, depth_to_distal(p, v, distal))


def _problem(scenario_json: str, seeds: ArrayLike) -> Problem:
    """The built problem of a scenario for a needle's seeds (cached per worker process).

    Tasks share the mesh, unless the phantom has a band that follows the targets: then each
    needle gets the mesh banded along its own seeds.
    """
    sc = Scenario.model_validate(json.loads(scenario_json))
    band = getattr(sc.mesh, "band", None)
    if band is None or band.centre_xz_mm is not None:
        return _built(scenario_json, "")
    key = json.dumps(np.asarray(seeds, np.float64).reshape(-1, 3).round(9).tolist())
    return _built(scenario_json, key)


@lru_cache(maxsize=4)
def _built(scenario_json: str, targets_json: str) -> Problem:
    sc = Scenario.model_validate(json.loads(scenario_json))
    if targets_json:
        sc = sc.with_targets(json.loads(targets_json))
    return sc.build()


def landing(problem: Problem, result: InsertionResult, seeds: Array) -> dict[str, Any]:
    """Mode (a) landing of a simulated insertion: deposit points, rest positions, errors."""
    pose = result.pose
    dep = deposit_points(pose, result.targets_final)
    landed = rest_positions(result, problem.tissue.mesh.tets, dep)
    return {
        "pose": pose.to_dict(),
        "seeds_displaced_mm": result.targets_final.tolist(),
        "deposit_points_mm": dep.tolist(),
        "seeds_landed_mm": landed.tolist(),
        "seed_errors_mm": np.linalg.norm(landed - seeds, axis=1).tolist(),
        "target_errors_mm": result.target_errors_mm.tolist(),
        "error_mm": float(result.error_mm),
    }


def needle_task(spec: dict[str, Any]) -> dict[str, Any]:
    """One needle in one mode: simulate (and for ``compensated``, optimize) and land its seeds.

    Parameters
    ----------
    spec : dict with ``scenario`` (scenario dict), ``hole_mm`` (3,) entry point, ``seeds_mm``
        (s, 3) planned seeds, ``front_y_mm``, ``mode`` ("uncompensated" | "compensated")

    Returns
    -------
    dict (JSON-ready): ``pose``, ``seeds_displaced_mm``, ``deposit_points_mm``,
    ``seeds_landed_mm``, ``seed_errors_mm``, ``target_errors_mm``, ``error_mm``, and for the
    compensated mode ``simulations``, ``converged``, ``stop_reason``, ``errors_mm`` (per
    simulation)
    """
    sc_json = json.dumps(spec["scenario"], sort_keys=True)
    problem = _problem(sc_json, spec["seeds_mm"])
    opt = Scenario.model_validate(spec["scenario"]).optimizer
    seeds = np.asarray(spec["seeds_mm"], np.float64)

    def simulate(pose: NeedlePose) -> InsertionResult:
        pose = within_tissue(problem, pose)
        return simulate_insertion(problem.tissue, pose, problem.law, seeds, problem.settings)

    if spec["mode"] == "uncompensated":
        out = landing(problem, simulate(planned_line_pose(spec["hole_mm"], seeds)), seeds)
        out["simulations"] = 1
        return out
    if spec["mode"] != "compensated":
        raise ValueError(f"unknown mode {spec['mode']!r}")
    results: list[InsertionResult] = []

    def displaced(pose: NeedlePose) -> Array:
        results.append(simulate(pose))
        return results[-1].targets_final

    plan = optimize_insertion(
        displaced,
        seeds,
        FrontPlane.y_plane(float(spec["front_y_mm"])),
        tolerance_rel=opt.tolerance_rel,
        max_iterations=opt.max_iterations,
        min_step_mm=opt.min_step_mm,
        min_step_deg=opt.min_step_deg,
        damping=opt.adaptive_damping,
        depth_limit=lambda pose: within_tissue(problem, pose).depth_mm,
    )
    final = plan.iterations.index(plan.final)
    out = landing(problem, results[final], seeds)
    out.update(
        simulations=len(plan.iterations),
        converged=plan.converged,
        stop_reason=plan.stop_reason,
        errors_mm=plan.errors_mm,
    )
    return out
