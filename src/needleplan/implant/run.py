"""Run an implant plan: one runner task per needle and mode, then dose and metrics.

``run_implant(plan, directory)`` sends the needle tasks (uncompensated and compensated, mode a)
to :func:`needleplan.batch.run_tasks` (results kept in ``directory/tasks``, so a re-run resumes),
and only once every task is complete computes the dose of the planned seeds, of the
uncompensated and of the compensated landings on the rested anatomy, with their DVH metrics.
The returned data are the content of ``implant.json``; they depend only on the plan (not on the
number of workers or where the tasks ran).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from needleplan.batch import Task, run_tasks
from needleplan.dosimetry.dvh import cumulative_dvh, implant_metrics
from needleplan.dosimetry.grid import DoseGrid, dose_on_grid
from needleplan.dosimetry.tg43 import seed_model
from needleplan.implant.deposition import (
    FULL_INSERTION_MODES,
    WITHDRAWAL_MODES,
    needle_task,
    withdrawal_available,
    withdrawal_note,
    withdrawal_task,
)
from needleplan.implant.plan import ImplantPlan

CASES = ("planned", *FULL_INSERTION_MODES, *WITHDRAWAL_MODES)
_TASK_MODE = {
    "uncompensated_full_insertion": "uncompensated",
    "compensated_full_insertion": "compensated",
}


def build_tasks(plan: ImplantPlan) -> list[Task]:
    """The runner tasks: every needle compensated (longer) and not, mode (a), then mode (b)."""
    sc = plan.scenario.model_dump(mode="json")
    modes = [("compensated", needle_task), ("uncompensated", needle_task)]
    if withdrawal_available():
        modes += [
            ("compensated_withdrawal", withdrawal_task),
            ("uncompensated_withdrawal", withdrawal_task),
        ]
    tasks = []
    for mode, fn in modes:
        for k in range(len(plan.needles)):
            spec = {
                "scenario": sc,
                "hole_mm": plan.hole_point(k).tolist(),
                "seeds_mm": plan.planned_seeds(k).tolist(),
                "front_y_mm": plan.front_y_mm,
                "mode": mode,
            }
            tasks.append(Task(f"needle{k:03d}-{mode}", fn, spec))
    return tasks


@dataclass
class DoseResult:
    """Dose grids (Gy) of every computed case on one grid, and the structure masks."""

    grid: DoseGrid
    doses: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]


def tissue_box(plan: ImplantPlan) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) mm of the rested tissue."""
    m = plan.scenario.mesh
    if m.kind == "phantom":
        return np.zeros(3), np.asarray(m.size_mm, float)
    return plan.scenario.load_mesh().bounding_box()


def _seed_arrays(
    plan: ImplantPlan, positions: list[np.ndarray], axes: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pos = np.vstack(positions)
    strength = np.concatenate(
        [np.full(len(p), plan.strength_U(k)) for k, p in enumerate(positions)]
    )
    ax = np.vstack([np.broadcast_to(a, p.shape) for a, p in zip(axes, positions, strict=True)])
    return pos, strength, ax


def compute_dose(plan: ImplantPlan, seeds: dict[str, tuple[list, list]]) -> DoseResult:
    """Dose grids for each case: ``seeds[case] = (positions per needle, axis per needle)``."""
    models = {plan.seed_model_name(k) for k in range(len(plan.needles))}
    if len(models) != 1:
        raise ValueError(f"one seed model per plan is supported, got {sorted(models)}")
    model = seed_model(models.pop())
    lo, hi = tissue_box(plan)
    grid = DoseGrid.covering(lo, hi, plan.dose.grid_mm)
    pts = grid.points()
    masks = {
        name: s.contains(pts).reshape(grid.shape)
        for name, s in plan.structures_built().items()
        if s is not None
    }
    doses = {}
    for case, (positions, axes) in seeds.items():
        pos, strength, ax = _seed_arrays(plan, positions, axes)
        doses[case] = dose_on_grid(grid, pos, strength, model, ax, plan.seeds.formalism)
    return DoseResult(grid, doses, masks)


def summarize(
    plan: ImplantPlan, results: list[dict[str, Any]]
) -> tuple[dict[str, Any], DoseResult]:
    """implant.json data and the dose grids, from the complete task results (build_tasks order)."""
    n = len(plan.needles)
    by_mode = {
        "compensated_full_insertion": results[:n],
        "uncompensated_full_insertion": results[n : 2 * n],
    }
    if len(results) >= 4 * n:
        by_mode["compensated_withdrawal"] = results[2 * n : 3 * n]
        by_mode["uncompensated_withdrawal"] = results[3 * n : 4 * n]
    note = withdrawal_note()
    done_modes = [m for m in (*FULL_INSERTION_MODES, *WITHDRAWAL_MODES) if m in by_mode]
    planned_axis = np.array([0.0, -1.0, 0.0])
    seeds: dict[str, tuple[list, list]] = {
        "planned": ([plan.planned_seeds(k) for k in range(n)], [planned_axis] * n)
    }
    for mode, res in by_mode.items():
        seeds[mode] = (
            [np.asarray(r["seeds_landed_mm"]) for r in res],
            [np.asarray(r["pose"]["direction"]) for r in res],
        )
    dose = compute_dose(plan, seeds)
    vox = dose.grid.voxel_volume_mm3
    metrics: dict[str, Any] = {}
    for case in CASES:
        if case not in dose.doses:
            metrics[case] = None
            continue
        m = implant_metrics(
            dose.doses[case],
            plan.prescription_Gy,
            vox,
            dose.masks["prostate"],
            dose.masks.get("urethra"),
            dose.masks.get("rectum"),
        )
        m["D90_pct_of_prescription"] = 100.0 * m["D90_Gy"] / plan.prescription_Gy
        metrics[case] = m
    needles = []
    for k in range(n):
        entry: dict[str, Any] = {
            "index": k,
            "hole_mm": list(plan.needles[k].hole_mm),
            "seeds_planned_mm": plan.planned_seeds(k).tolist(),
            "air_kerma_strength_U": plan.strength_U(k),
            "seed_model": plan.seed_model_name(k),
        }
        for mode in (*FULL_INSERTION_MODES, *WITHDRAWAL_MODES):
            entry[mode] = by_mode[mode][k] if mode in by_mode else None
        needles.append(entry)
    errors = {}
    for mode in done_modes:
        e = np.concatenate([r["seed_errors_mm"] for r in by_mode[mode]])
        errors[mode] = {
            "mean_mm": float(e.mean()),
            "max_mm": float(e.max()),
            "rms_mm": float(np.sqrt((e**2).mean())),
        }
    for mode in WITHDRAWAL_MODES:
        errors.setdefault(mode, None)
    model = seed_model(plan.seed_model_name(0))
    volumes = {k: float(v.sum() * vox / 1000.0) for k, v in dose.masks.items()}
    data = {
        "prescription_Gy": plan.prescription_Gy,
        "seed_model": {
            "name": model.name,
            "dose_rate_constant_cGy_per_h_U": model.dose_rate_constant,
            "half_life_days": model.half_life_days,
            "mean_life_h": model.mean_life_h,
            "formalism": plan.seeds.formalism,
            "reference": model.reference,
        },
        "n_needles": n,
        "n_seeds": int(sum(len(plan.planned_seeds(k)) for k in range(n))),
        "needles": needles,
        "dose": metrics,
        "seed_errors": errors,
        "not_computed": {mode: note for mode in WITHDRAWAL_MODES if mode not in by_mode},
        "structures_cc": {k: volumes.get(k) for k in ("prostate", "urethra", "rectum")},
        "grid": {
            "origin_mm": list(dose.grid.origin_mm),
            "spacing_mm": dose.grid.spacing_mm,
            "shape": list(dose.grid.shape),
        },
        "simulations": {
            mode: int(sum(r["simulations"] for r in by_mode[mode])) for mode in by_mode
        },
        "plan": plan.model_dump(mode="json"),
    }
    return data, dose


def dvh_curves(dose: DoseResult, max_Gy: float, n_bins: int = 400) -> dict[str, Any]:
    """Cumulative DVH of every structure and case on a common dose axis (0..max_Gy)."""
    bins = np.linspace(0.0, max_Gy, n_bins)
    return {
        "dose_Gy": bins,
        "curves": {
            (case, name): cumulative_dvh(d[m], bins)
            for case, d in dose.doses.items()
            for name, m in dose.masks.items()
        },
    }


def run_implant(
    plan: ImplantPlan,
    directory: str | os.PathLike[str],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Callable[[int, int, str | None], None] | None = None,
) -> tuple[dict[str, Any], DoseResult]:
    """Run (or resume) the needle tasks into ``directory/tasks`` and summarize them."""
    results = run_tasks(
        build_tasks(plan),
        Path(directory) / "tasks",
        scheduler=scheduler,
        workers=workers,
        progress=progress,
    )
    return summarize(plan, results)
