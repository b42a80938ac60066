"""Command-line interface: ``needleplan simulate | optimize | reproduce | implant | demo | ...``.

The only module that prints. Errors of the user's making (bad scenario, bad mesh, solver
failure) end with a one-paragraph message and exit code 2, never a traceback.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from needleplan.errors import NeedleplanError
from needleplan.output.staging import check_output_directory

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Needle insertion simulation and planning in non-linear soft tissue (mm, N, MPa).",
)
console = Console(stderr=True)
out = Console(soft_wrap=True)

ScenarioArg = Annotated[
    Path | None,
    typer.Argument(
        help="Scenario file (.toml, .yaml, .json); default: the embedded paper scenario."
    ),
]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output directory.")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a scenario field: dotted.field=value (repeatable)."),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")]


def _f(x: float, digits: int = 2) -> str:
    """Fixed-point text without a negative zero."""
    return f"{round(float(x), digits) + 0.0:.{digits}f}"


@contextmanager
def _user_errors(source: Path | None = None):
    """Turn the errors of the user's making into a message and exit code 2.

    Messages that do not already name the scenario are prefixed with it.
    """
    try:
        yield
    except (NeedleplanError, ValueError, OSError) as exc:
        text = str(exc)
        name = str(source) if source is not None else "default scenario"
        if name not in text and not text.startswith("--"):
            text = f"{name}: {text}"
        console.print("[bold red]error:[/] ", end="")
        console.print(text, highlight=False, markup=False)
        raise typer.Exit(2) from None


def _load(scenario: Path | None, overrides: list[str] | None):
    from needleplan.scenario import load_scenario

    return load_scenario(scenario, overrides or [])


def _progress(total_mm: float, step_mm: float, quiet: bool, label: str = "insertion"):
    if quiet:
        return None, None
    from needleplan.insertion import depth_schedule

    n_steps = len(depth_schedule(total_mm, step_mm))
    count = {"step": 0}
    prog = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    task = prog.add_task(label, total=total_mm, info="")

    def update(rec) -> None:
        count["step"] += 1
        prog.update(
            task,
            completed=rec.depth_mm,
            info=(
                f"step {count['step']:3d}/{n_steps}  "
                f"depth {rec.depth_mm:5.1f} mm  force {rec.axial_force_N:5.2f} N  "
                f"Newton {rec.newton_iterations:2d}  stuck {rec.n_stuck:2d}  "
                f"slipping {rec.n_slipping:2d}"
            ),
        )

    return prog, update


@app.command()
def simulate(
    scenario: ScenarioArg = None,
    out_dir: OutOpt = Path("needleplan-output"),
    overrides: SetOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Simulate one needle insertion; write result.json, a ParaView series and a force plot."""
    from needleplan.api import simulate as run_simulation
    from needleplan.output.insertion_report import write_insertion_outputs
    from needleplan.output.staging import staged_directory

    with _user_errors(scenario):
        sc = _load(scenario, overrides)
        check_output_directory(out_dir)
        base = scenario.parent if scenario else None
        prog, update = _progress(sc.needle.depth_mm, sc.simulation.step_mm, quiet)
        t0 = time.perf_counter()
        with prog or nullcontext():
            result, problem = run_simulation(
                sc, base_dir=base, keep_frames=sc.output.time_series, progress=update
            )
        wall = time.perf_counter() - t0
        with staged_directory(out_dir) as stage:
            write_insertion_outputs(
                result,
                stage,
                mesh=problem.tissue.mesh,
                needle=problem.needle,
                time_series=sc.output.time_series,
                force_plot=sc.output.force_plot,
                extra={"wall_time_s": wall, "scenario": sc.model_dump(mode="json")},
            )
    mesh = problem.tissue.mesh
    out.print(
        f"Inserted {sc.needle.depth_mm:.1f} mm in {len(result.steps)} steps "
        f"({mesh.n_nodes} nodes, {mesh.n_elements} tets) in {wall:.1f} s; "
        f"max force {result.max_force_N:.2f} N; error {result.error_mm:.2f} mm"
    )
    for i, (a, b, e) in enumerate(
        zip(result.targets_initial, result.targets_final, result.target_errors_mm, strict=True)
    ):
        out.print(
            f"  target {i + 1}: ({a[0]:.1f}, {a[1]:.1f}, {a[2]:.1f}) -> "
            f"({b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}) mm, {e:.2f} mm from the needle"
        )
    out.print(f"Outputs in {out_dir}/ (open insertion.pvd in ParaView)")


def _plan_dict(result) -> dict:
    final = result.final
    return {
        "converged": result.converged,
        "stop_reason": result.stop_reason,
        "targets_initial": result.targets_initial.tolist(),
        "iterations": [it.to_dict() for it in result.iterations],
        "plan": {**final.pose.to_dict(), "error_mm": final.error_mm},
        "first_error_mm": result.iterations[0].error_mm,
        "last_error_mm": final.error_mm,
    }


def _print_plan(data: dict) -> None:
    from rich.table import Table

    table = Table(title="Optimizer iterations")
    for col in ("iter", "x_s mm", "z_s mm", "yaw deg", "pitch deg", "depth mm", "error mm"):
        table.add_column(col, justify="right")
    for k, it in enumerate(data["iterations"], 1):
        p = it["insertion_point"]
        table.add_row(
            str(k),
            *(_f(v) for v in (p[0], p[2], it["yaw_deg"], it["pitch_deg"], it["depth_mm"])),
            _f(it["error_mm"]),
        )
    out.print(table)
    plan = data["plan"]
    p = plan["insertion_point"]
    status = {
        "converged": "Converged",
        "cycle": "Stopped on a 2-cycle (best pose kept)",
        "iteration limit": "NOT converged (iteration limit; best pose kept)",
    }[data["stop_reason"]]
    out.print(
        f"{status} after "
        f"{len(data['iterations'])} simulations: insert at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) "
        f"mm, yaw {_f(plan['yaw_deg'])} deg, pitch {_f(plan['pitch_deg'])} deg, depth "
        f"{plan['depth_mm']:.2f} mm; error {data['first_error_mm']:.2f} -> "
        f"{data['last_error_mm']:.2f} mm"
    )


@app.command()
def optimize(
    scenario: ScenarioArg = None,
    out_dir: OutOpt = Path("needleplan-plan"),
    overrides: SetOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Optimize insertion point, heading and depth (the paper's method); write plan.json."""
    from needleplan.api import plan as run_plan
    from needleplan.output.figures import (
        plot_error_history,
        plot_iterations_3d,
        plot_iterations_projections,
    )
    from needleplan.output.jsonio import write_json
    from needleplan.output.staging import staged_directory

    with _user_errors(scenario):
        sc = _load(scenario, overrides)
        check_output_directory(out_dir)
        t0 = time.perf_counter()
        status = console.status("optimizing", spinner="dots") if not quiet else None
        count = {"n": 0}

        def on_iteration(it) -> None:
            count["n"] += 1
            if not quiet:
                console.print(
                    f"  simulation {count['n']}: error {it.error_mm:.2f} mm "
                    f"(yaw {_f(it.pose.yaw_deg)} deg, pitch {_f(it.pose.pitch_deg)} deg, "
                    f"depth {_f(it.pose.depth_mm)} mm)",
                    highlight=False,
                )

        def on_step(rec) -> None:
            if status is not None:
                status.update(
                    f"simulation {count['n'] + 1}: depth {rec.depth_mm:5.1f} mm, "
                    f"force {rec.axial_force_N:5.2f} N"
                )

        with status or nullcontext():
            result, problem = run_plan(
                sc,
                base_dir=scenario.parent if scenario else None,
                callback=on_iteration,
                progress=on_step,
            )
        data = _plan_dict(result)
        data["wall_time_s"] = time.perf_counter() - t0
        data["scenario"] = sc.model_dump(mode="json")
        with staged_directory(out_dir) as stage:
            write_json(stage / "plan.json", data)
            plot_iterations_3d(
                data["iterations"],
                stage / "plan_iterations.png",
                targets_initial=result.targets_initial,
                equal_aspect=False,
                title="Targets, needle and fitted line per iteration",
            )
            plot_iterations_projections(
                data["iterations"],
                stage / "plan_projections.png",
                targets_initial=result.targets_initial,
                title="Side (y-z) and top (y-x) views per iteration",
            )
            plot_error_history(
                {"plan": [it["error_mm"] for it in data["iterations"]]},
                stage / "plan_error.png",
                log_y=True,
            )
    _print_plan(data)
    out.print(f"Wall time {data['wall_time_s']:.1f} s. Outputs in {out_dir}/")


@app.command()
def reproduce(
    out_dir: OutOpt = Path("needleplan-reproduce"),
    overrides: SetOpt = None,
    sets: Annotated[str, typer.Option(help="Target sets to run, e.g. 1,5,9.")] = "1-9",
    baseline_sets: Annotated[
        str, typer.Option(help="Sets for the Nelder-Mead comparison ('' for none).")
    ] = "1,5,9",
    max_evaluations: Annotated[int, typer.Option(help="Nelder-Mead simulation budget.")] = 40,
    linear: Annotated[bool, typer.Option(help="Compare with the linear tissue model.")] = True,
    workers: Annotated[
        int | None, typer.Option(help="Parallel processes (default: cores).")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Reproduce the paper's experiment: nine target sets, Tables II-III, figures, comparisons."""
    from needleplan.experiments.reproduce import (
        build_tasks,
        run_reproduction,
        table2_markdown,
        write_report,
    )
    from needleplan.output.staging import staged_directory

    def parse(text: str) -> list[int]:
        out_sets: list[int] = []
        for part in filter(None, (p.strip() for p in text.split(","))):
            if "-" in part:
                a, b = part.split("-", 1)
                out_sets += list(range(int(a), int(b) + 1))
            else:
                out_sets.append(int(part))
        return out_sets

    with _user_errors():
        sc = _load(None, overrides)
        check_output_directory(out_dir)
        try:
            set_list, base_list = parse(sets), parse(baseline_sets)
        except ValueError:
            raise ValueError(
                f"--sets/--baseline-sets: expected numbers like 1,5,9 or 1-9, "
                f"got {sets!r} / {baseline_sets!r}"
            ) from None
        n_tasks = len(build_tasks(sc, set_list, base_list, linear, max_evaluations))
        prog = (
            None
            if quiet
            else Progress(
                TextColumn("[bold]{task.description:<24}"),
                TextColumn("{task.fields[info]}"),
                console=console,
            )
        )
        rows: dict = {}

        def report(msg: dict) -> None:
            if prog is None:
                return
            if "task" in msg:  # a task finished on a worker
                if "all" not in rows:
                    rows["all"] = prog.add_task("tasks", total=msg["total"], info="")
                prog.update(rows["all"], completed=msg["done"], info=f"last: {msg['task']}")
                return
            key = (msg["set"], msg["method"])
            if key not in rows:
                rows[key] = prog.add_task(f"set {msg['set']} {msg['method']}", total=None, info="")
            if "iteration" in msg:
                info = f"iteration {msg['iteration']}: error {msg['error_mm']:.2f} mm"
            else:
                info = f"simulation {msg['evaluation']}: best error {msg['error_mm']:.2f} mm"
            prog.update(rows[key], info=info)

        console.print(f"Running {n_tasks} tasks on {workers or 'all'} cores ...")
        with prog or nullcontext():
            data = run_reproduction(
                sc,
                sets=set_list,
                baseline_sets=base_list,
                compare_linear=linear,
                max_evaluations=max_evaluations,
                workers=workers,
                progress=report if prog is not None else None,
            )
        with staged_directory(out_dir) as stage:
            write_report(data, stage)
    out.print("Table II (ours beside the paper's):")
    out.print(table2_markdown(data), markup=False, highlight=False)
    out.print(
        f"Wall time {data['wall_time_s']:.0f} s. Report in {out_dir}/ "
        "(reproduce.json, table2.md, table3.md, comparison.md, figures)"
    )


@app.command()
def demo(
    out_dir: OutOpt = Path("demo-output"),
    quiet: QuietOpt = False,
) -> None:
    """The main job on the embedded default scenario: plan set 5, then simulate the plan."""
    optimize(None, out_dir / "plan", None, quiet)
    plan = json.loads((out_dir / "plan" / "plan.json").read_text())["plan"]
    p = plan["insertion_point"]
    needle = [
        f"needle.insertion_point_mm=[{p[0]!r}, {p[1]!r}, {p[2]!r}]",
        f"needle.yaw_deg={plan['yaw_deg']!r}",
        f"needle.pitch_deg={plan['pitch_deg']!r}",
        f"needle.depth_mm={plan['depth_mm']!r}",
    ]
    out.print("Simulating the optimized insertion with full outputs:")
    simulate(None, out_dir / "insertion", needle, quiet)


@app.command()
def implant(
    plan_file: Annotated[Path, typer.Argument(help="Implant plan file (.toml, .yaml, .json).")],
    out_dir: OutOpt = Path("needleplan-implant"),
    overrides: SetOpt = None,
    scheduler: Annotated[
        str | None,
        typer.Option(help="Address of a running Dask scheduler (tcp://HOST:PORT)."),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(help="Workers of the embedded Dask cluster (default: cores; 0: serial)."),
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Simulate a whole implant plan: needles on Dask, seed landing, TG-43 dose, DVH, report.

    Finished needle tasks are kept in DIR/tasks: running the same command again resumes.
    """
    from needleplan.implant import load_plan, run_implant
    from needleplan.output.implant_report import write_implant_outputs

    with _user_errors(plan_file):
        plan = load_plan(plan_file, overrides or [])
        check_output_directory(out_dir)
        prog = (
            None
            if quiet
            else Progress(
                TextColumn("[bold]needle tasks"),
                BarColumn(),
                TextColumn("{task.completed:.0f}/{task.total:.0f} {task.fields[info]}"),
                TimeElapsedColumn(),
                console=console,
            )
        )
        bar: dict[str, int] = {}

        def progress(done: int, total: int, key: str | None) -> None:
            if prog is None:
                return
            if "id" not in bar:
                bar["id"] = prog.add_task("tasks", total=total, info="")
            info = f"(done before: {done})" if key is None else f"last: {key}"
            prog.update(bar["id"], completed=done, info=info)

        where = scheduler or f"{workers if workers is not None else 'all'} local workers"
        console.print(f"Implant of {len(plan.needles)} needles on {where} ...")
        t0 = time.perf_counter()
        with prog or nullcontext():
            data, dose = run_implant(
                plan, out_dir, scheduler=scheduler, workers=workers, progress=progress
            )
        write_implant_outputs(data, dose, out_dir)
    from needleplan.output.implant_report import report_markdown

    out.print(report_markdown(data), markup=False, highlight=False)
    out.print(
        f"Wall time {time.perf_counter() - t0:.1f} s. Outputs in {out_dir}/ (implant.json, "
        "dose.vti, dvh.png, template_errors.png, report.md; tasks/)"
    )


@app.command()
def validate(
    scenario: Annotated[Path, typer.Argument(help="Scenario file.")], overrides: SetOpt = None
) -> None:
    """Check a scenario file and print the validated scenario as JSON."""
    with _user_errors(scenario):
        sc = _load(scenario, overrides)
        sc.build(scenario.parent)  # meshes, supports, materials: the checks a run would make
    out.print_json(json.dumps(sc.model_dump(mode="json")))


@app.command()
def schema(
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Write to a file.")] = None,
    implant_plan: Annotated[
        bool, typer.Option("--implant", help="The schema of implant plan files instead.")
    ] = False,
) -> None:
    """Print (or write) the JSON schema of scenario files, for editors."""
    from needleplan.output.jsonio import write_json
    from needleplan.scenario import json_schema

    if implant_plan:
        from needleplan.implant import plan_json_schema as json_schema

    if output is None:
        out.print_json(json.dumps(json_schema()))
    else:
        write_json(output, json_schema())
        out.print(f"Wrote {output}")


@app.command()
def mesh(
    output: Annotated[
        Path, typer.Argument(help="Output mesh file (any meshio format: .vtu, .msh, .xdmf, ...).")
    ],
    scenario: Annotated[
        Path | None, typer.Option("--scenario", help="Take the mesh from this scenario.")
    ] = None,
    overrides: SetOpt = None,
) -> None:
    """Build (or read) the scenario's mesh, report its quality and write it."""
    from needleplan.mesh.io import write_mesh
    from needleplan.mesh.quality import QualityReport

    with _user_errors(scenario):
        sc = _load(scenario, overrides)
        m = sc.mesh.load(scenario.parent if scenario else None)
        write_mesh(output, m)
    out.print(QualityReport.from_mesh(m).summary())
    out.print(f"Wrote {output}")


def main() -> None:  # pragma: no cover - console entry point
    """Entry point with quiet library logging."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    app()
