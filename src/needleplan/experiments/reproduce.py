"""``needleplan reproduce``: run the paper's experiment in parallel and write its report.

Files written (all in one output directory, staged so that a failed run writes nothing):

- ``reproduce.json``: ``sets`` (the paper's method on the neo-Hookean tissue, one entry per set
  with ``set``, ``targets``, ``iterations`` (number of simulations), ``first_error_mm``,
  ``last_error_mm`` (error of the plan: the last simulation when converged, else the best),
  ``insertion_point``, ``yaw_deg``, ``pitch_deg``, ``depth_mm`` (the plan), ``converged``,
  ``stop_reason`` (converged, stalled, cycle, iteration limit), ``residual_ratio`` and
  ``step_ratio`` (the plan's undamped residual and damped step over their tolerance),
  ``robustness`` (errors at depth +/- 0.5 mm, yaw and pitch +/- 0.5 deg, or null),
  ``mesh_nodes``, ``history`` (every simulation)),
  ``linear``, ``nelder_mead`` and ``paper_rule`` (the comparisons), ``paper_resolution``
  (``sets`` and ``paper_rule`` at the paper's resolution, empty when ``same_as_default``
  (then the top-level ones are those), ``scenario``; null when skipped), ``paper`` (the
  published values), ``wall_time_s``, ``scenario``;
- ``table2.md``, ``table3.md``: our Tables II (at both resolutions) and III beside the paper's;
- ``yaw_pitch.md``: which reading of the paper's yaw and pitch its Tables II and III support;
- ``comparison.md``: no compensation vs optimized, Nelder-Mead vs the paper's method, linear vs
  neo-Hookean tissue model, the paper's undamped update vs our adaptive damping;
- ``fig4_set5.png`` (iterations of set 5 in 3D), ``fig4_setN_views.png`` (side and top views of
  every set's iterations), ``fig5_target_grid.png``, ``error_history.png``.
"""

from __future__ import annotations

import os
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
from needleplan.planning.linefit import PAPER_STOP_RULE
from needleplan.scenario import Scenario

Progress = Callable[[dict[str, Any]], None]


def _init_worker(threads: int) -> None:
    """Worker start: ``threads`` BLAS / solver threads per process, so workers share the cores.

    Environment variables for the libraries loaded later (MKL when Pardiso is first used),
    threadpoolctl for those already loaded (numpy's BLAS).
    """
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads)


def _run_task_data(task: dict[str, Any]) -> dict[str, Any]:
    """One task from its JSON data (a runner task, picklable by reference)."""
    return run_task(Task(**task))


def build_tasks(
    scenario: Scenario,
    sets: Sequence[int],
    baseline_sets: Sequence[int],
    compare_linear: bool,
    max_evaluations: int,
    robustness: bool = False,
) -> list[Task]:
    """The task list, longest first (Nelder-Mead, then the paper's method, then linear).

    With ``robustness`` the plans of the scenario's own method (``linefit``) are re-simulated
    at depth +/- 0.5 mm and heading +/- 0.5 deg. The paper's rule (unless the scenario's own
    method is the paper's) runs in its set's ``linefit`` task, after it: the two start alike
    and part only where the stop rules or the damping do, so the paper's rule re-simulates
    none of the poses they share (:func:`task_results` lists it as its own result).
    """
    raw = scenario.model_dump(mode="json")
    tasks = [Task(s, "nelder-mead", raw, max_evaluations) for s in baseline_sets]
    companions = () if follows_paper_rule(scenario) else ("paper-rule",)
    tasks += [
        Task(s, "linefit", raw, robustness=robustness, companions=companions) for s in sets
    ]
    if compare_linear:
        tasks += [Task(s, "linear", raw) for s in sets]
    return tasks


def task_results(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One result per method and set: each task's, then its companions' (same task).

    The companions are the methods run in a task after its own (``Task.companions``).
    """
    out: list[dict[str, Any]] = []
    for r in results:
        r = dict(r)
        companions = r.pop("companions", [])
        out += [r, *companions]
    return out


def follows_paper_rule(scenario: Scenario) -> bool:
    """Whether the scenario's optimizer is the paper's: undamped, with the paper's stop rule."""
    opt = scenario.optimizer
    return not opt.adaptive_damping and opt.stop_rule == PAPER_STOP_RULE


def _resolution_key(scenario: Scenario) -> dict[str, Any]:
    """The scenario without the preset's name: equal keys mean the same simulations."""
    raw = scenario.model_dump(mode="json")
    raw["mesh"].pop("preset", None)
    return raw


def second_resolution_tasks(
    scenario: Scenario,
    second: Scenario | None,
    sets: Sequence[int],
    robustness: bool = False,
) -> list[Task]:
    """Table II tasks (our method and the paper's rule) of the second resolution.

    Empty when ``second`` is None or simulates exactly what ``scenario`` does (then its
    Table II is the first one).
    """
    if second is None or _resolution_key(second) == _resolution_key(scenario):
        return []
    return build_tasks(second, sets, (), False, 0, robustness)


def task_key(task: Task, prefix: str = "") -> str:
    """The runner's name of a task: ``set5-linefit`` (``prefix`` tells resolutions apart)."""
    return f"{prefix}set{task.set_id}-{task.method}"


def run_tasks(
    tasks: Sequence[Task],
    workers: int | None = None,
    progress: Progress | None = None,
    keys: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Run tasks on the generic runner (Dask, one BLAS thread each; ``workers=1``: serially).

    ``keys`` name the tasks (unique; default ``set5-linefit`` and so on); ``progress`` gets
    ``{"done": k, "total": n, "task": key}`` after every task, and serially also the
    optimizer's messages (``iteration`` or ``evaluation``).
    """
    from needleplan.batch import Task as RunnerTask
    from needleplan.batch import run_tasks as run_generic

    n = max(1, min(workers or default_workers(), len(tasks)))
    if n == 1:
        return [run_task(t, report=progress) for t in tasks]
    keys = keys or [task_key(t) for t in tasks]
    jobs = [RunnerTask(k, _run_task_data, asdict(t)) for k, t in zip(keys, tasks, strict=True)]

    def on_task(done: int, total: int, key: str | None) -> None:
        if progress is not None and key is not None:
            progress({"done": done, "total": total, "task": key})

    return run_generic(jobs, None, workers=n, progress=on_task)


def _table2_entries(results: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Results grouped by method and sorted by set; ``linefit`` entries in the sets format."""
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
                "residual_ratio",
                "step_ratio",
                "robustness",
                "mesh_nodes",
                "wall_time_s",
            )
        }
        entry["iterations"] = r["n_simulations"]
        entry["history"] = r["iterations"]
        sets_out.append(entry)
    return {"sets": sets_out, **{k: v for k, v in by.items() if k != "linefit"}}


def run_reproduction(
    scenario: Scenario | None = None,
    *,
    paper_scenario: Scenario | None = None,
    sets: Sequence[int] = tuple(range(1, 10)),
    baseline_sets: Sequence[int] = (1, 5, 9),
    compare_linear: bool = True,
    max_evaluations: int = 40,
    robustness: bool = True,
    workers: int | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run the experiment; returns the content of reproduce.json.

    ``scenario`` (default: the embedded default) runs everything; ``paper_scenario`` (for
    example the same with ``mesh.preset = "paper"``; None: skipped) runs Table II again (our
    method and the paper's rule) at its resolution. When it simulates exactly what
    ``scenario`` does, it is not run twice (``paper_resolution.same_as_default``).
    """
    sc = scenario or Scenario.default()
    unknown = sorted((set(sets) | set(baseline_sets)) - set(target_sets()))
    if unknown:
        raise ValueError(f"target sets must be in 1..9, got {unknown}")
    t0 = time.perf_counter()
    tasks = build_tasks(sc, sets, baseline_sets, compare_linear, max_evaluations, robustness)
    second = second_resolution_tasks(sc, paper_scenario, sets, robustness)
    keys = [task_key(t) for t in tasks] + [task_key(t, "paper-resolution-") for t in second]
    results = run_tasks(tasks + second, workers, progress, keys)
    main = _table2_entries(task_results(results[: len(tasks)]))
    paper_resolution: dict[str, Any] | None = None
    if paper_scenario is not None:
        # when it simulates the same as ``scenario``, its results are the top-level ones
        other = _table2_entries(task_results(results[len(tasks) :])) if second else None
        paper_resolution = {
            "same_as_default": other is None,
            "sets": other["sets"] if other else [],
            "paper_rule": other["paper-rule"] if other else [],
            "scenario": paper_scenario.model_dump(mode="json"),
        }
    return {
        "sets": main["sets"],
        "linear": main["linear"],
        "nelder_mead": main["nelder-mead"],
        "paper_rule": main["paper-rule"],
        "paper_resolution": paper_resolution,
        "paper": {
            "table2": {
                str(k): dict(zip(("iterations", "first_error_mm", "last_error_mm"), v, strict=True))
                for k, v in PAPER_TABLE_II.items()
            },
            "table3": PAPER_TABLE_III,
        },
        "wall_time_s": time.perf_counter() - t0,
        "workers": max(1, min(workers or default_workers(), len(tasks) + len(second))),
        "scenario": sc.model_dump(mode="json"),
    }


# ----------------------------------------------------------------------------------- report
def _ratio(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _robust(e: dict[str, Any]) -> str:
    rob = e.get("robustness")
    if not rob:
        return "-"
    errs = {(p["parameter"], p["delta"]): p["error_mm"] for p in rob["perturbations"]}

    def pair(name: str) -> str:
        vals = [errs.get((name, d)) for d in sorted({d for n, d in errs if n == name})]
        return " / ".join("failed" if v is None else f"{v:.2f}" for v in vals)

    return f"{pair('depth_mm')} | {pair('yaw_deg')} | {pair('pitch_deg')}"


def _last_error(e: dict[str, Any]) -> float:
    """Error of the last simulation of a run (``history`` or ``iterations`` records)."""
    hist = e.get("history", e.get("iterations"))
    return float(hist[-1]["error_mm"]) if isinstance(hist, list) and hist else float("nan")


def _table2_block(sets: list[dict[str, Any]], paper_rule: list[dict[str, Any]]) -> list[str]:
    """Markdown lines of Table II for one resolution (see :func:`table2_markdown`)."""
    undamped = paper_rule or [
        {**e, "n_simulations": e["iterations"]} for e in sets
    ]  # without damping our method is the paper's rule
    lines = [
        "The paper's rule (its undamped update; stop when it would change every parameter by "
        "less than the tolerance), the only one whose iteration counts compare with the "
        "paper's. Plan = the last simulation when converged, else the best one.",
        "",
        "| Set | Iterations (ours) | Iterations (paper) | stop | 1st iteration error mm (ours) "
        "| (paper) | last iteration error mm (ours) | plan error mm (ours) "
        "| Last iteration error mm (paper) | residual/tol |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in undamped:
        it, first, last = PAPER_TABLE_II[e["set"]]
        lines.append(
            f"| {e['set']} | {e['n_simulations']} | {it} | {e['stop_reason']} "
            f"| {e['first_error_mm']:.1f} | {first} | {_last_error(e):.2f} "
            f"| {e['last_error_mm']:.2f} | {last} | {_ratio(e.get('residual_ratio'))} |"
        )
    if paper_rule:
        lines += [
            "",
            "Our optimizer (the scenario's stop rule, by default 0.1 % with 0.01 mm / 0.01 deg "
            "floors, tighter than the paper's 1 %; adaptive damping if the scenario asks): "
            "converged only when the undamped residual passes the stop rule (residual/tol <= "
            "1); 'stalled' when only the damped step does (step/tol <= 1). Both ratios are "
            "those of the plan's iteration.",
            "",
            "| Set | simulations | stop | last iteration error mm | plan error mm "
            "| residual/tol | step/tol |",
            "|---|---|---|---|---|---|---|",
        ]
        for e in sets:
            lines.append(
                f"| {e['set']} | {e['iterations']} | {e['stop_reason']} "
                f"| {_last_error(e):.2f} | {e['last_error_mm']:.2f} "
                f"| {_ratio(e.get('residual_ratio'))} | {_ratio(e.get('step_ratio'))} |"
            )
    if any(e.get("robustness") for e in sets):
        lines += [
            "",
            "Robustness of the plans: error mm of the plan's insertion with depth -/+ 0.5 mm, "
            "yaw -/+ 0.5 deg, pitch -/+ 0.5 deg (same insertion point).",
            "",
            "| Set | plan error mm | depth -/+ 0.5 mm | yaw -/+ 0.5 deg | pitch -/+ 0.5 deg |",
            "|---|---|---|---|---|",
        ]
        for e in sets:
            lines.append(f"| {e['set']} | {e['last_error_mm']:.2f} | {_robust(e)} |")
    return lines


def _nodes(entries: list[dict[str, Any]]) -> str:
    n = sorted({e["mesh_nodes"] for e in entries if e.get("mesh_nodes")})
    return ", ".join(map(str, n)) or "?"


def table2_markdown(data: dict[str, Any]) -> str:
    """Table II, ours beside the paper's, at the default and (if run) the paper's resolution."""
    pr = data.get("paper_resolution")
    blocks: list[tuple[str, list[dict[str, Any]], list[dict[str, Any]]]] = []
    if pr is not None and not pr["same_as_default"]:
        blocks.append(
            (
                f"at the paper's resolution ({_nodes(pr['sets'])} nodes; paper: 570)",
                pr["sets"],
                pr["paper_rule"],
            )
        )
    label = "at the default resolution"
    if pr is not None and pr["same_as_default"]:
        label = "at the default resolution, which is the paper's resolution"
    blocks.append(
        (f"{label} ({_nodes(data['sets'])} nodes; paper: 570)", data["sets"], data["paper_rule"])
    )
    lines: list[str] = []
    for title, sets, paper_rule in blocks:
        if not sets:
            continue
        lines += [f"### Table II {title}", "", *_table2_block(sets, paper_rule), ""]
    return "\n".join(lines)


def table3_markdown(data: dict[str, Any]) -> str:
    """Table III (set 5), ours beside the paper's, rows in the paper's order."""
    from needleplan.experiments.yaw_pitch import PAPER_READING
    from needleplan.needle.pose import direction_from_angles

    e = next((s for s in data["sets"] if s["set"] == 5), None)
    if e is None:
        return "Set 5 was not run.\n"
    p = PAPER_TABLE_III
    ip = e["insertion_point"]
    ours_targets = [tuple(t) for t in e["targets"]]
    rows = []
    for i, t in enumerate(p["targets"]):  # the paper lists y = 15, 25, 35
        match = next((o for o in ours_targets if np.allclose(o, t)), None)
        shown = "-" if match is None else f"({match[0]:.0f}, {match[1]:.0f}, {match[2]:.0f})"
        rows.append(
            f"| {('1st', '2nd', '3rd')[i] if i < 3 else f'{i + 1}th'} target location (mm) "
            f"| {shown} | ({t[0]:.0f}, {t[1]:.0f}, {t[2]:.0f}) |\n"
        )
    v = direction_from_angles(e["yaw_deg"], e["pitch_deg"])
    yaw_p, pitch_p = PAPER_READING.angles(v)

    def pair(a: float, b: float) -> str:
        return f"({round(a, 2) + 0.0:.2f}, {round(b, 2) + 0.0:.2f})"

    return (
        "| Set 5 | ours | paper |\n|---|---|---|\n"
        + "".join(rows)
        + f"| optimized insertion point (mm) | ({ip[0]:.1f}, {ip[1]:.1f}, {ip[2]:.1f}) "
        f"| ({p['insertion_point'][0]}, {p['insertion_point'][1]:.0f}, "
        f"{p['insertion_point'][2]}) |\n"
        f"| optimized depth (mm) | {e['depth_mm']:.1f} | {p['depth_mm']} |\n"
        f"| optimized (yaw, pitch) (deg), our convention | {pair(e['yaw_deg'], e['pitch_deg'])} "
        f"| - |\n"
        f"| optimized (yaw, pitch) (deg), the reading consistent with the paper | "
        f"{pair(yaw_p, pitch_p)} | ({p['yaw_deg']}, {p['pitch_deg']}) |\n"
        "\nOur convention: yaw turns in the horizontal x-y plane toward +x, pitch toward +z. "
        "The paper does not say; its Table III heading agrees with its own set-5 first error "
        "(Table II) only read as yaw in the vertical y-z plane toward +z and pitch toward -x "
        "(`yaw_pitch.md`), so our plan's heading is also given in that reading.\n"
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
        "| Set | line fit (damped): simulations | error mm | Nelder-Mead: simulations "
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
            "| Set | undamped: simulations | stop | plan error mm | residual/tol "
            "| damped: simulations | stop | plan error mm | residual/tol |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for pr in data["paper_rule"]:
            e = lf.get(pr["set"])
            ours = (
                f"{e['iterations']} | {e['stop_reason']} | {e['last_error_mm']:.2f} "
                f"| {_ratio(e.get('residual_ratio'))}"
                if e
                else "- | - | - | -"
            )
            lines.append(
                f"| {pr['set']} | {pr['n_simulations']} | {pr['stop_reason']} "
                f"| {pr['last_error_mm']:.2f} | {_ratio(pr.get('residual_ratio'))} | {ours} |"
            )
    return "\n".join(lines) + "\n"


def write_report(data: dict[str, Any], directory: Path) -> list[Path]:
    """Write reproduce.json, the tables, the comparison and the figures into ``directory``."""
    from needleplan.experiments.yaw_pitch import markdown as yaw_pitch_markdown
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
        ("yaw_pitch.md", yaw_pitch_markdown(data)),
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
