"""Mesh-convergence study: whether an answer belongs to the tissue or to the mesh.

For target sets of the paper's Fig. 5 and a sequence of mesh refinements (``mesh.refinement``
divides every element size of the built-in phantom), this runs

* the un-optimized insertion (the paper's step 1) at every refinement: its error, the target
  displacements and the final needle force;
* the plan optimized on the base mesh (refinement 1), inserted into every finer mesh: how far
  the base-mesh plan misses when the tissue is resolved better;
* the plan re-optimized at every refinement up to ``reoptimize_up_to``;

and extrapolates each quantity to zero element size (three finest levels, generalized
Richardson: ``q(h) = q0 + C h^p``, with ``p`` found from the three values; no extrapolation when
they do not converge monotonically, in which case the finest value and the spread are reported).
Every task is a pure function of picklable inputs, run in a spawned process pool with one BLAS
thread per worker.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import numpy as np

from needleplan.experiments.paper import set_targets
from needleplan.insertion import simulate_insertion
from needleplan.needle.validity import depth_inside
from needleplan.planning.linefit import (
    FrontPlane,
    initial_pose,
    optimize_insertion,
    pose_from_parameters,
    pose_parameters,
)
from needleplan.scenario import Scenario

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StudyTask:
    """One simulation job: a target set at a refinement, one of three kinds.

    ``kind`` is ``"unoptimized"`` (the paper's step 1), ``"plan"`` (optimize at this
    refinement) or ``"coarse_plan"`` (insert ``parameters``, the base mesh's plan).
    """

    set_id: int
    refinement: float
    kind: str
    scenario: dict[str, Any]
    parameters: tuple[float, ...] | None = None


def refined(scenario: dict[str, Any], refinement: float) -> Scenario:
    """The scenario with its phantom refined by ``refinement`` (relative to its own)."""
    sc = Scenario.model_validate(scenario)
    if sc.mesh.kind != "phantom":
        raise ValueError("the convergence study needs the built-in phantom (mesh.kind = phantom)")
    mesh = sc.mesh.model_copy(update={"refinement": sc.mesh.refinement * refinement})
    return sc.model_copy(update={"mesh": mesh})


def front(sc: Scenario) -> FrontPlane:
    """The insertion face y = y_max of the phantom."""
    return FrontPlane.y_plane(sc.mesh.size_mm[1])


def run_study_task(task: StudyTask) -> dict[str, Any]:
    """Run one task; returns a JSON-ready dictionary."""
    from threadpoolctl import threadpool_limits

    targets = set_targets(task.set_id)
    sc = refined(task.scenario, task.refinement).with_targets(targets)
    plane = front(sc)
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        problem = sc.build()
        mesh = problem.tissue.mesh

        def simulate(pose):
            return simulate_insertion(problem.tissue, pose, problem.law, targets, problem.settings)

        out: dict[str, Any] = {
            "set": task.set_id,
            "refinement": task.refinement,
            "kind": task.kind,
            "nodes": mesh.n_nodes,
            "elements": mesh.n_elements,
            "element_size_mm": float(np.median(mesh.edge_lengths())),
        }
        if task.kind == "plan":
            opt = sc.optimizer
            res = optimize_insertion(
                lambda pose: simulate(pose).targets_final,
                targets,
                plane,
                tolerance_rel=opt.tolerance_rel,
                max_iterations=opt.max_iterations,
                min_step_mm=opt.min_step_mm,
                min_step_deg=opt.min_step_deg,
                damping=opt.adaptive_damping,
                # a depth update beyond the block stops the tip 2 mm inside it (as reproduce)
                depth_limit=lambda pose: depth_inside(mesh, pose),
            )
            final = res.final
            out.update(
                parameters=final.parameters.tolist(),
                error_mm=final.error_mm,
                simulations=len(res.iterations),
                stop_reason=res.stop_reason,
            )
        else:
            if task.kind == "unoptimized":
                pose = initial_pose(targets, plane)
            elif task.kind == "coarse_plan" and task.parameters is not None:
                pose = pose_from_parameters(np.asarray(task.parameters), plane)
            else:
                raise ValueError(f"unknown study task kind {task.kind!r}")
            r = simulate(pose)
            d = r.targets_final - r.targets_initial
            out.update(
                parameters=pose_parameters(pose, plane).tolist(),
                error_mm=r.error_mm,
                displacement_mm=d.tolist(),
                displacement_norm_mm=np.linalg.norm(d, axis=1).tolist(),
                force_N=r.steps[-1].axial_force_N,
                max_force_N=r.max_force_N,
                newton_iterations=r.newton_iterations,
            )
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _run_all(
    tasks: list[StudyTask], workers: int, report: Callable[[dict[str, Any]], None] | None
) -> list[dict[str, Any]]:
    if workers <= 1:
        out = []
        for t in tasks:
            out.append(run_study_task(t))
            if report is not None:
                report(out[-1])
        return out
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(run_study_task, t) for t in tasks]
        for f in as_completed(futures):
            results.append(f.result())
            if report is not None:
                report(results[-1])
    return results


def extrapolate(h: Sequence[float], q: Sequence[float]) -> dict[str, Any]:
    """Extrapolate ``q(h)`` to h = 0 from the three smallest h (generalized Richardson).

    Returns ``value`` (the extrapolated q0, or the finest value when the three are not
    monotone), ``order`` p (None when not extrapolated), ``monotone`` and ``spread`` (the
    largest relative difference between the three finest values).
    """
    order_idx = np.argsort(np.asarray(h, dtype=float))[::-1]
    hh = np.asarray(h, dtype=float)[order_idx]
    qq = np.asarray(q, dtype=float)[order_idx]
    finest = float(qq[-1])
    spread = float(np.ptp(qq[-3:]) / max(abs(finest), 1e-12)) if qq.size >= 2 else 0.0
    if qq.size < 3:
        return {"value": finest, "order": None, "monotone": False, "spread": spread}
    h1, h2, h3 = hh[-3:]
    q1, q2, q3 = qq[-3:]
    d12, d23 = q1 - q2, q2 - q3
    if abs(d23) <= 1e-12 * max(abs(finest), 1.0):
        return {"value": finest, "order": None, "monotone": True, "spread": spread}
    ratio = d12 / d23
    if ratio <= 0:  # oscillating
        return {"value": finest, "order": None, "monotone": False, "spread": spread}

    def g(p: float) -> float:
        return (h1**p - h2**p) / (h2**p - h3**p) - ratio

    lo, hi = 0.2, 6.0
    if g(lo) * g(hi) > 0:
        return {"value": finest, "order": None, "monotone": True, "spread": spread}
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if g(lo) * g(mid) <= 0:
            hi = mid
        else:
            lo = mid
    p = 0.5 * (lo + hi)
    C = d23 / (h2**p - h3**p)
    q0 = q3 - C * h3**p
    return {"value": float(q0), "order": float(p), "monotone": True, "spread": spread}


def run_convergence(
    scenario: dict[str, Any],
    sets: Sequence[int] = (1, 5, 9),
    refinements: Sequence[float] = (1.0, 1.25, 1.5, 2.0),
    reoptimize_up_to: float = 1.5,
    workers: int = 2,
    report: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the study; returns a JSON-ready dictionary (``tasks`` and ``summary`` per set)."""
    refinements = sorted(float(r) for r in refinements)
    if len(refinements) < 2 or refinements[0] != 1.0:
        raise ValueError("refinements must start at 1 and have at least two levels")
    t0 = time.perf_counter()
    first = [StudyTask(s, 1.0, "plan", scenario) for s in sets]
    rest = [StudyTask(s, r, "unoptimized", scenario) for s in sets for r in refinements]
    rest += [
        StudyTask(s, r, "plan", scenario)
        for s in sets
        for r in refinements
        if 1.0 < r <= reoptimize_up_to
    ]
    results = _run_all(first + rest, workers, report)
    base_plans = {d["set"]: d for d in results if d["kind"] == "plan" and d["refinement"] == 1.0}
    todo = [
        StudyTask(s, r, "coarse_plan", scenario, tuple(base_plans[s]["parameters"]))
        for s in sets
        for r in refinements
    ]
    results += _run_all(todo, workers, report)
    results.sort(key=lambda d: (d["set"], d["kind"], d["refinement"]))
    summary = {s: summarize(results, s) for s in sets}
    return {
        "scenario": scenario,
        "sets": list(sets),
        "refinements": refinements,
        "tasks": results,
        "summary": summary,
        "wall_time_s": time.perf_counter() - t0,
    }


def summarize(results: list[dict[str, Any]], set_id: int) -> dict[str, Any]:
    """Per-quantity values against h, extrapolations and relative deviations, for one set."""
    un = sorted(
        (d for d in results if d["set"] == set_id and d["kind"] == "unoptimized"),
        key=lambda d: d["refinement"],
    )
    h = [d["element_size_mm"] for d in un]
    quantities: dict[str, list[float]] = {
        "unoptimized_error_mm": [d["error_mm"] for d in un],
        "force_N": [d["force_N"] for d in un],
    }
    k = len(un[0]["displacement_norm_mm"]) if un else 0
    for j in range(k):
        quantities[f"target{j + 1}_displacement_mm"] = [d["displacement_norm_mm"][j] for d in un]
    out: dict[str, Any] = {"h_mm": h, "nodes": [d["nodes"] for d in un], "quantities": {}}
    for name, values in quantities.items():
        ex = extrapolate(h, values)
        ref = ex["value"]
        out["quantities"][name] = {
            "values": values,
            "extrapolated": ex,
            "relative_deviation": [abs(v - ref) / max(abs(ref), 1e-12) for v in values],
        }
    cp = sorted(
        (d for d in results if d["set"] == set_id and d["kind"] == "coarse_plan"),
        key=lambda d: d["refinement"],
    )
    out["coarse_plan_error_mm"] = {str(d["refinement"]): d["error_mm"] for d in cp}
    plans = sorted(
        (d for d in results if d["set"] == set_id and d["kind"] == "plan"),
        key=lambda d: d["refinement"],
    )
    out["plans"] = {
        str(d["refinement"]): {
            "parameters": d["parameters"],
            "error_mm": d["error_mm"],
            "simulations": d["simulations"],
            "stop_reason": d["stop_reason"],
        }
        for d in plans
    }
    return out


def convergence_markdown(data: dict[str, Any]) -> str:
    """Tables of the study (one per set) in Markdown."""
    lines = ["# Mesh-convergence study", ""]
    refs = data["refinements"]
    for s in data["sets"]:
        sm = data["summary"][s] if s in data["summary"] else data["summary"][str(s)]
        lines += [f"## Set {s}", ""]
        head = "| quantity | " + " | ".join(
            f"r={r:g} (h={h:.1f} mm, {n} nodes)"
            for r, h, n in zip(refs, sm["h_mm"], sm["nodes"], strict=False)
        )
        lines += [head + " | extrapolated | order |", "|" + "---|" * (len(refs) + 3)]
        for name, q in sm["quantities"].items():
            ex = q["extrapolated"]
            cells = [
                f"{v:.3f} ({100 * dv:.1f} %)"
                for v, dv in zip(q["values"], q["relative_deviation"], strict=True)
            ]
            order = f"{ex['order']:.2f}" if ex["order"] is not None else "n/a"
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {ex['value']:.3f} | {order} |")
        cp = sm["coarse_plan_error_mm"]
        lines.append(
            "| base-mesh plan inserted here: error mm | "
            + " | ".join(f"{cp.get(str(float(r)), float('nan')):.3f}" for r in refs)
            + " | | |"
        )
        plans = sm["plans"]
        cells = []
        for r in refs:
            p = plans.get(str(float(r)))
            cells.append(
                "-"
                if p is None
                else "x_s {:.2f}, z_s {:.2f}, yaw {:.2f}, pitch {:.2f}, d {:.2f}: {:.2f} mm".format(
                    *p["parameters"], p["error_mm"]
                )
            )
        lines.append(
            "| re-optimized plan (x_s, z_s mm, yaw, pitch deg, depth mm): error | "
            + " | ".join(cells)
            + " | | |"
        )
        lines.append("")
    lines.append(
        "Values with their deviation from the extrapolated value in brackets. Extrapolation: "
        "three finest levels, q(h) = q0 + C h^p (n/a: not monotone; the finest value is shown)."
    )
    return "\n".join(lines) + "\n"
