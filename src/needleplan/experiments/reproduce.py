"""``needleplan reproduce``: run the paper's experiment in parallel and write its report.

Files written (all in one output directory, staged so that a failed run writes nothing):

- ``reproduce.json``: ``sets`` (the paper's method on the neo-Hookean tissue, one entry per set
  with ``set``, ``targets``, ``iterations`` (number of simulations), ``first_error_mm``,
  ``last_error_mm`` (error of the plan: the last simulation when converged, else the best),
  ``insertion_point``, ``yaw_deg``, ``pitch_deg``, ``depth_mm`` (the plan), ``converged``,
  ``stop_reason`` (converged, cycle, iteration limit), ``history`` (every simulation)),
  ``linear``, ``nelder_mead`` and ``paper_rule`` (the comparisons), ``paper`` (the published
  values),
  ``wall_time_s``, ``scenario``;
- ``table2.md``, ``table3.md``: our Tables II and III beside the paper's;
- ``comparison.md``: no compensation vs optimized, Nelder-Mead vs the paper's method, linear vs
  neo-Hookean tissue model, the paper's undamped update vs our adaptive damping;
- ``fig4_set5.png`` (iterations of set 5 in 3D), ``fig4_setN_views.png`` (side and top views of
  every set's iterations), ``fig5_target_grid.png``, ``error_history.png``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from needleplan.batch import default_workers
from needleplan.experiments.paper import (
    PAPER_TABLE_II,
    PAPER_TABLE_III,
    Task,
    run_task,
    set_targets,
    target_sets,
)
from needleplan.scenario import Scenario

Progress = Callable[[dict[str, Any]], None]


def _run_task_data(task: dict[str, Any]) -> dict[str, Any]:
    """One task from its JSON data (a runner task, picklable by reference)."""
    return run_task(Task(**task))


def build_tasks(
    scenario: Scenario,
    sets: Sequence[int],
    baseline_sets: Sequence[int],
    compare_linear: bool,
    max_evaluations: int,
) -> list[Task]:
    """The task list, longest first (Nelder-Mead, then the paper's method, then linear)."""
    raw = scenario.model_dump(mode="json")
    tasks = [Task(s, "nelder-mead", raw, max_evaluations) for s in baseline_sets]
    tasks += [Task(s, "linefit", raw) for s in sets]
    if scenario.optimizer.adaptive_damping:
        tasks += [Task(s, "paper-rule", raw) for s in sets]
    if compare_linear:
        tasks += [Task(s, "linear", raw) for s in sets]
    return tasks


def run_tasks(
    tasks: Sequence[Task], workers: int | None = None, progress: Progress | None = None
) -> list[dict[str, Any]]:
    """Run tasks on the generic runner (Dask, one BLAS thread each; ``workers=1``: serially).

    ``progress`` gets ``{"done": k, "total": n, "task": key}`` after every task, and serially
    also the optimizer's messages (``iteration`` or ``evaluation``).
    """
    from needleplan.batch import Task as RunnerTask
    from needleplan.batch import run_tasks as run_generic

    n = max(1, min(workers or default_workers(), len(tasks)))
    if n == 1:
        return [run_task(t, report=progress) for t in tasks]
    jobs = [RunnerTask(f"set{t.set_id}-{t.method}", _run_task_data, asdict(t)) for t in tasks]

    def on_task(done: int, total: int, key: str | None) -> None:
        if progress is not None and key is not None:
            progress({"done": done, "total": total, "task": key})

    return run_generic(jobs, None, workers=n, progress=on_task)


def run_reproduction(
    scenario: Scenario | None = None,
    *,
    sets: Sequence[int] = tuple(range(1, 10)),
    baseline_sets: Sequence[int] = (1, 5, 9),
    compare_linear: bool = True,
    max_evaluations: int = 40,
    workers: int | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run the experiment; returns the content of reproduce.json."""
    sc = scenario or Scenario.default()
    unknown = sorted((set(sets) | set(baseline_sets)) - set(target_sets()))
    if unknown:
        raise ValueError(f"target sets must be in 1..9, got {unknown}")
    t0 = time.perf_counter()
    tasks = build_tasks(sc, sets, baseline_sets, compare_linear, max_evaluations)
    results = run_tasks(tasks, workers, progress)
    by = {
        m: sorted((r for r in results if r["method"] == m), key=lambda r: r["set"])
        for m in ("linefit", "linear", "nelder-mead", "paper-rule")
    }
    sets_out = []
    for r in by["linefit"]:
        entry = {
            k: r[k]
            for k in (
                "set",
                "targets",
                "first_error_mm",
                "last_error_mm",
                "insertion_point",
                "yaw_deg",
                "pitch_deg",
                "depth_mm",
                "converged",
                "stop_reason",
                "wall_time_s",
            )
        }
        entry["iterations"] = r["n_simulations"]
        entry["history"] = r["iterations"]
        sets_out.append(entry)
    return {
        "sets": sets_out,
        "linear": by["linear"],
        "nelder_mead": by["nelder-mead"],
        "paper_rule": by["paper-rule"],
        "paper": {
            "table2": {
                str(k): dict(zip(("iterations", "first_error_mm", "last_error_mm"), v, strict=True))
                for k, v in PAPER_TABLE_II.items()
            },
            "table3": PAPER_TABLE_III,
        },
        "wall_time_s": time.perf_counter() - t0,
        "workers": max(1, min(workers or default_workers(), len(tasks))),
        "scenario": sc.model_dump(mode="json"),
    }


# ----------------------------------------------------------------------------------- report
def table2_markdown(data: dict[str, Any]) -> str:
    """Table II, ours beside the paper's."""
    rows = [
        "| Set | Iterations (ours) | Iterations (paper) | 1st iteration error mm (ours) "
        "| (paper) | Last iteration error mm (ours) | (paper) | stop |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in data["sets"]:
        it, first, last = PAPER_TABLE_II[e["set"]]
        rows.append(
            f"| {e['set']} | {e['iterations']} | {it} | {e['first_error_mm']:.1f} | {first} "
            f"| {e['last_error_mm']:.2f} | {last} | {e['stop_reason']} |"
        )
    return "\n".join(rows) + "\n"


def table3_markdown(data: dict[str, Any]) -> str:
    """Table III (set 5), ours beside the paper's."""
    e = next((s for s in data["sets"] if s["set"] == 5), None)
    if e is None:
        return "Set 5 was not run.\n"
    p = PAPER_TABLE_III
    ip = e["insertion_point"]
    t = e["targets"]
    return (
        "| Set 5 | ours | paper |\n|---|---|---|\n"
        + "".join(
            f"| target {i + 1} (mm) | ({t[i][0]:.0f}, {t[i][1]:.0f}, {t[i][2]:.0f}) "
            f"| ({p['targets'][2 - i][0]:.0f}, {p['targets'][2 - i][1]:.0f}, "
            f"{p['targets'][2 - i][2]:.0f}) |\n"
            for i in range(3)
        )
        + f"| optimized insertion point (mm) | ({ip[0]:.1f}, {ip[1]:.1f}, {ip[2]:.1f}) "
        f"| (43.1, 70, 25.9) |\n"
        f"| optimized depth (mm) | {e['depth_mm']:.1f} | {p['depth_mm']} |\n"
        f"| optimized (yaw, pitch) (deg) | ({round(e['yaw_deg'], 2) + 0.0:.2f}, "
        f"{round(e['pitch_deg'], 2) + 0.0:.2f}) "
        f"| ({p['yaw_deg']}, {p['pitch_deg']}) |\n"
    )


def _angle_deg(a: Sequence[float], b: Sequence[float]) -> float:
    u, v = np.asarray(a, float), np.asarray(b, float)
    c = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def comparison_markdown(data: dict[str, Any]) -> str:
    """The three comparisons beyond the paper."""
    lines = ["# Comparisons beyond the paper", ""]
    lines += [
        "## (a) No compensation against the optimized plan",
        "",
        "No compensation = the needle along the undeformed target line (the optimizer's "
        "first simulation).",
        "",
        "| Set | no compensation error mm | optimized error mm | reduction |",
        "|---|---|---|---|",
    ]
    for e in data["sets"]:
        red = 1.0 - e["last_error_mm"] / max(e["first_error_mm"], 1e-12)
        lines.append(
            f"| {e['set']} | {e['first_error_mm']:.2f} | {e['last_error_mm']:.2f} "
            f"| {100 * red:.0f} % |"
        )
    lines += [
        "",
        "## (b) Nelder-Mead (scipy) on the same five parameters and objective",
        "",
        "| Set | paper's method: simulations | error mm | Nelder-Mead: simulations "
        "| best error mm |",
        "|---|---|---|---|---|",
    ]
    lf = {e["set"]: e for e in data["sets"]}
    for nm in data["nelder_mead"]:
        e = lf.get(nm["set"])
        ours = f"{e['iterations']} | {e['last_error_mm']:.2f}" if e else "- | -"
        lines.append(
            f"| {nm['set']} | {ours} | {nm['n_simulations']} | {nm['last_error_mm']:.2f} |"
        )
    lines += [
        "",
        "## (c) Linear-elastic against neo-Hookean tissue model",
        "",
        "The linear model's plan is also inserted into the neo-Hookean tissue (taken as the "
        "truth): its error there is what planning with the linear model costs.",
        "",
        "| Set | NH plan error mm | linear plan error (linear model) mm | linear plan "
        "error in NH tissue mm | entry point apart mm | heading apart deg | depth apart mm |",
        "|---|---|---|---|---|---|---|",
    ]
    for lin in data["linear"]:
        e = lf.get(lin["set"])
        if e is None:
            continue
        dist = float(np.linalg.norm(np.subtract(lin["insertion_point"], e["insertion_point"])))
        from needleplan.needle.pose import direction_from_angles

        ang = _angle_deg(
            direction_from_angles(lin["yaw_deg"], lin["pitch_deg"]),
            direction_from_angles(e["yaw_deg"], e["pitch_deg"]),
        )
        lines.append(
            f"| {lin['set']} | {e['last_error_mm']:.2f} | {lin['last_error_mm']:.2f} "
            f"| {lin['error_in_neo_hookean_mm']:.2f} | {dist:.2f} | {ang:.2f} "
            f"| {abs(lin['depth_mm'] - e['depth_mm']):.2f} |"
        )
    if data.get("paper_rule"):
        lines += [
            "",
            "## (d) The paper's exact update against our adaptive damping",
            "",
            "Damping halves the step whenever it reverses direction (docs/physics.md).",
            "",
            "| Set | undamped: simulations | stop | plan error mm | damped: simulations "
            "| stop | plan error mm |",
            "|---|---|---|---|---|---|---|",
        ]
        for pr in data["paper_rule"]:
            e = lf.get(pr["set"])
            ours = (
                f"{e['iterations']} | {e['stop_reason']} | {e['last_error_mm']:.2f}"
                if e
                else "- | - | -"
            )
            lines.append(
                f"| {pr['set']} | {pr['n_simulations']} | {pr['stop_reason']} "
                f"| {pr['last_error_mm']:.2f} | {ours} |"
            )
    return "\n".join(lines) + "\n"


def write_report(data: dict[str, Any], directory: Path) -> list[Path]:
    """Write reproduce.json, the tables, the comparison and the figures into ``directory``."""
    from needleplan.output.figures import (
        plot_error_history,
        plot_iterations_3d,
        plot_iterations_projections,
        plot_target_grid,
    )
    from needleplan.output.jsonio import write_json

    directory.mkdir(parents=True, exist_ok=True)
    paths = [write_json(directory / "reproduce.json", data)]
    for name, text in (
        ("table2.md", table2_markdown(data)),
        ("table3.md", table3_markdown(data)),
        ("comparison.md", comparison_markdown(data)),
    ):
        (directory / name).write_text(text, encoding="utf-8")
        paths.append(directory / name)
    sc = data["scenario"]["mesh"]
    centre, axes = sc.get("prostate_centre_mm"), sc.get("prostate_semi_axes_mm")
    ellipse = None
    if centre and axes:
        # the ellipsoid's cross-section at y = 25 mm
        f = 1.0 - ((25.0 - centre[1]) / axes[1]) ** 2
        if f > 0:
            ellipse = (centre[0], centre[2], axes[0] * np.sqrt(f), axes[2] * np.sqrt(f))
    grid = {k: (v[0], v[1]) for k, v in target_sets().items()}
    paths.append(
        plot_target_grid(
            grid,
            directory / "fig5_target_grid.png",
            ellipse=ellipse,
            title="Target sets, cross-section y = 25 mm",
        )
    )
    if data["sets"]:
        hist = {f"set {e['set']}": [h["error_mm"] for h in e["history"]] for e in data["sets"]}
        paper = {
            f"set {e['set']}": (*PAPER_TABLE_II[e["set"]][1:], PAPER_TABLE_II[e["set"]][0])
            for e in data["sets"]
        }
        paths.append(
            plot_error_history(
                hist,
                directory / "error_history.png",
                paper_values=paper,
                log_y=True,
                title="Error against iteration (squares: paper)",
            )
        )
        e5 = next((e for e in data["sets"] if e["set"] == 5), data["sets"][0])
        paths.append(
            plot_iterations_3d(
                e5["history"],
                directory / f"fig4_set{e5['set']}.png",
                targets_initial=set_targets(e5["set"]),
                title=f"Set {e5['set']}: targets, needle and fitted line per iteration",
                equal_aspect=False,
            )
        )
        for e in data["sets"]:
            paths.append(
                plot_iterations_projections(
                    e["history"],
                    directory / f"fig4_set{e['set']}_views.png",
                    targets_initial=set_targets(e["set"]),
                    title=f"Set {e['set']}: side (y-z) and top (y-x) views per iteration",
                )
            )
    return paths
