"""Command-line interface: ``needleplan simulate | optimize | reproduce | implant | demo | ...``.

The only module that prints. Errors of the user's making (bad scenario, bad mesh, pose, output
location, work limits, solver failure) end with a one-paragraph message and exit code 2, never a
traceback; an interruption (Ctrl-C, SIGTERM) exits with 130 / 143 leaving no partial output; an
unexpected failure (a bug) exits with 3 and a one-line message. ``needleplan --debug ...`` shows
the traceback of any failure.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack, contextmanager, nullcontext
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from needleplan.errors import MeshError, NeedleplanError, OutputError, OverrideError
from needleplan.output.staging import check_output_directory

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Needle insertion simulation and planning in non-linear soft tissue (mm, N, MPa).",
)
console = Console(stderr=True, soft_wrap=True)  # messages are not hard-wrapped
out = Console(soft_wrap=True)
#: Printed rows of per-target and per-iteration tables (the files hold all of them).
MAX_PRINTED_ROWS = 20
_options = {"debug": False}


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: the run stops and leaves no partial output."""


def _on_sigterm(signum, frame) -> None:  # pragma: no cover - exercised in a subprocess test
    raise Terminated()


def install_signal_handlers() -> None:
    """Handle SIGTERM (sent by ``timeout``, schedulers, ``docker stop``) like SIGINT."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)


@app.callback()
def _main_options(
    debug: Annotated[
        bool, typer.Option("--debug", help="Show the traceback of any failure.")
    ] = False,
) -> None:
    _options["debug"] = debug


ScenarioArg = Annotated[
    Path | None,
    typer.Argument(
        help="Scenario file (.toml, .yaml, .json); default: the embedded paper scenario."
    ),
]
OutOpt = Annotated[
    str,
    typer.Option(
        "--out",
        "-o",
        help="Output folder: created, or replaced if empty or written by needleplan before.",
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a scenario field: dotted.field=value (repeatable)."),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")]
RobustnessOpt = Annotated[
    bool,
    typer.Option(
        help="Re-simulate each plan with depth +/- 0.5 mm, yaw and pitch +/- 0.5 deg "
        "(six more insertions per plan)."
    ),
]


def _f(x: float, digits: int = 2) -> str:
    """Fixed-point text without a negative zero."""
    return f"{round(float(x), digits) + 0.0:.{digits}f}"


def _why(path: Path, exc: Exception) -> str:
    """Why a file could not be written: a file in the way, or the system's reason."""
    for parent in Path(path).absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                return f"{parent} is a file, not a folder"
            break
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc)


def _error(text: str, code: int) -> typer.Exit:
    console.print("[bold red]error:[/] ", end="")
    console.print(text, highlight=False, markup=False)
    return typer.Exit(code)


@contextmanager
def _user_errors(source: Path | None = None, out_dir: str | None = None):
    """Turn failures into a message and an exit code (tracebacks only with ``--debug``).

    Errors of the user's making (every :class:`NeedleplanError`, and the system's OSError) give
    exit code 2; messages that do not already name the scenario are prefixed with it, output
    errors with ``--out``, override errors with ``--set``. Ctrl-C gives 130, SIGTERM 143.
    """
    try:
        yield
    except typer.Exit:
        raise
    except KeyboardInterrupt as exc:
        signame = "SIGTERM" if isinstance(exc, Terminated) else "interrupt"
        raise _error(
            f"stopped by {signame}; no output was written", 143 if signame == "SIGTERM" else 130
        ) from None
    except Exception as exc:
        if _options["debug"]:
            raise
        text = str(exc) or type(exc).__name__
        name = str(source) if source is not None else "default scenario"
        if isinstance(exc, OutputError):
            if out_dir is not None:
                text = text.removeprefix(f"{os.path.abspath(out_dir or '.')}: ")
                text = f"--out {out_dir!r}: {text}"
        elif isinstance(exc, OverrideError):
            text = f"--set {text}"
        elif isinstance(exc, MemoryError):
            raise _error(
                f"{name}: ran out of memory; the work limits (section limits, see the README) "
                f"estimate too little for this machine: lower limits.max_memory_GB or use a "
                f"coarser mesh",
                2,
            ) from None
        elif isinstance(exc, NeedleplanError | OSError):
            if name not in text and not text.startswith("--"):
                text = f"{name}: {text}"
        else:
            raise _error(
                f"internal error (please report it): {type(exc).__name__}: {text} "
                f"(run with --debug for the traceback)",
                3,
            ) from None
        raise _error(text, 2) from None


def _load(scenario: Path | None, overrides: list[str] | None):
    from needleplan.scenario import load_scenario

    return load_scenario(scenario, overrides or [])


def _inputs(sc, scenario: Path | None) -> list[Path]:
    """The user's input files, which an output folder must not contain."""
    files = [scenario] if scenario is not None else []
    resolve = getattr(sc.mesh, "resolve", None)
    if resolve is not None:
        files.append(resolve(scenario.parent if scenario else None))
    return files


@contextmanager
def _stopping(prog):
    """Stop a progress display (started lazily) on leaving the block."""
    try:
        yield
    finally:
        if prog is not None:
            prog.stop()


def _progress(total_mm: float, step_mm: float, quiet: bool, label: str = "insertion"):
    if quiet:
        return None, None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from needleplan.workload import step_count

    n_steps = int(step_count(total_mm, step_mm))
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
        if count["step"] == 0:
            prog.start()  # started by the first step: a refusal before it draws no bar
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

    with _user_errors(scenario, out_dir):
        sc = _load(scenario, overrides)
        base = scenario.parent if scenario else None
        sc.check_work(base_dir=base)
        with staged_directory(out_dir, protect=_inputs(sc, scenario)) as stage:
            prog, update = _progress(sc.needle.depth_mm, sc.simulation.step_mm, quiet)
            t0 = time.perf_counter()
            with _stopping(prog):
                result, problem = run_simulation(
                    sc, base_dir=base, keep_frames=sc.output.time_series, progress=update
                )
            wall = time.perf_counter() - t0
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
    rows = zip(result.targets_initial, result.targets_final, result.target_errors_mm, strict=True)
    for i, (a, b, e) in enumerate(rows):
        if i == MAX_PRINTED_ROWS:
            rest = len(result.target_errors_mm) - MAX_PRINTED_ROWS
            out.print(f"  ... and {rest} more targets (all in result.json)")
            break
        out.print(
            f"  target {i + 1}: ({a[0]:.1f}, {a[1]:.1f}, {a[2]:.1f}) -> "
            f"({b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}) mm, {e:.2f} mm from the needle"
        )
    out.print(f"Outputs in {out_dir}/ (open insertion.pvd in ParaView)")


def _plan_dict(result) -> dict:
    final = result.final
    rob = result.extra.get("robustness")
    return {
        "converged": result.converged,
        "stop_reason": result.stop_reason,
        "targets_initial": result.targets_initial.tolist(),
        "iterations": [it.to_dict() for it in result.iterations],
        "plan": result.plan_dict(),
        "first_error_mm": result.iterations[0].error_mm,
        "last_error_mm": final.error_mm,
        "robustness": rob.to_dict() if rob is not None else None,
    }


def _print_plan(data: dict) -> None:
    from rich.table import Table

    table = Table(title="Optimizer iterations")
    cols = ("iter", "x_s mm", "z_s mm", "yaw deg", "pitch deg", "depth mm", "error mm")
    for col in (*cols, "residual/tol", "step/tol"):
        table.add_column(col, justify="right")
    for k, it in enumerate(data["iterations"], 1):
        p = it["insertion_point"]
        table.add_row(
            str(k),
            *(_f(v) for v in (p[0], p[2], it["yaw_deg"], it["pitch_deg"], it["depth_mm"])),
            _f(it["error_mm"]),
            _f(it["residual_ratio"]),
            _f(it["step_ratio"]),
        )
    out.print(table)
    plan = data["plan"]
    p = plan["insertion_point"]
    status = {
        "converged": "Converged",
        "stalled": "NOT converged (the damped step stalled; best pose kept)",
        "cycle": "Stopped on a 2-cycle (best pose kept)",
        "iteration limit": "NOT converged (iteration limit; best pose kept)",
    }[data["stop_reason"]]
    out.print(
        f"{status} after "
        f"{len(data['iterations'])} simulations: insert at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) "
        f"mm, yaw {_f(plan['yaw_deg'])} deg, pitch {_f(plan['pitch_deg'])} deg, depth "
        f"{plan['depth_mm']:.2f} mm; error {data['first_error_mm']:.2f} -> "
        f"{data['last_error_mm']:.2f} mm; undamped residual {_f(plan['residual_ratio'])} x "
        "the tolerance"
    )
    rob = data.get("robustness")
    if rob is not None:
        parts = [
            f"{r['parameter'].rsplit('_', 1)[0]} {r['delta']:+g}: "
            + ("failed" if r["error_mm"] is None else f"{r['error_mm']:.2f}")
            for r in rob["perturbations"]
        ]
        out.print("Robustness, error mm with " + ", ".join(parts))


@app.command()
def optimize(
    scenario: ScenarioArg = None,
    out_dir: OutOpt = Path("needleplan-plan"),
    overrides: SetOpt = None,
    quiet: QuietOpt = False,
    robustness: RobustnessOpt = True,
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

    with _user_errors(scenario, out_dir), ExitStack() as stack:
        sc = _load(scenario, overrides)
        sc.check_work(base_dir=scenario.parent if scenario else None)
        stage = stack.enter_context(staged_directory(out_dir, protect=_inputs(sc, scenario)))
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
                robustness=robustness,
            )
        data = _plan_dict(result)
        data["wall_time_s"] = time.perf_counter() - t0
        data["scenario"] = sc.model_dump(mode="json")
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
    paper_resolution: Annotated[
        bool,
        typer.Option(
            help="Also run Table II at the paper's resolution (mesh.preset=paper); "
            "--no-paper-resolution for quick runs."
        ),
    ] = True,
    robustness: RobustnessOpt = True,
    quiet: QuietOpt = False,
) -> None:
    """Reproduce the paper's experiment: nine target sets, Tables II-III, figures, comparisons."""
    from needleplan.experiments.reproduce import (
        build_tasks,
        run_reproduction,
        second_resolution_tasks,
        table2_markdown,
        write_report,
    )
    from needleplan.output.staging import staged_directory

    def parse(text: str, option: str, allow_empty: bool) -> list[int]:
        out_sets: list[int] = []
        try:
            for part in filter(None, (p.strip() for p in text.split(","))):
                if "-" in part:
                    a, b = part.split("-", 1)
                    if int(b) < int(a):
                        raise ValueError
                    out_sets += list(range(int(a), int(b) + 1))
                else:
                    out_sets.append(int(part))
        except ValueError:
            raise typer.BadParameter(
                f"expected set numbers like 1,5,9 or 1-9, got {text!r}", param_hint=option
            ) from None
        bad = sorted({k for k in out_sets if not 1 <= k <= 9})
        if bad:
            raise typer.BadParameter(
                f"the paper has target sets 1 to 9, got {bad}", param_hint=option
            )
        if not out_sets and not allow_empty:
            raise typer.BadParameter("no target set given (e.g. 1,5,9 or 1-9)", param_hint=option)
        return sorted(set(out_sets))

    set_list = parse(sets, "--sets", allow_empty=False)
    base_list = parse(baseline_sets, "--baseline-sets", allow_empty=True)
    with _user_errors(None, out_dir), ExitStack() as stack:
        sc = _load(None, overrides)
        sc.check_work()
        paper_sc = (
            _load(None, [*(overrides or []), "mesh.preset=paper"]) if paper_resolution else None
        )
        stage = stack.enter_context(staged_directory(out_dir))
        n_tasks = len(build_tasks(sc, set_list, base_list, linear, max_evaluations))
        n_tasks += len(second_resolution_tasks(sc, paper_sc, set_list))
        from rich.progress import Progress, TextColumn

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
            elif "robustness" in msg:
                info = "robustness: 6 perturbed insertions"
            else:
                info = f"simulation {msg['evaluation']}: best error {msg['error_mm']:.2f} mm"
            prog.update(rows[key], info=info)

        console.print(f"Running {n_tasks} tasks on {workers or 'all'} cores ...")
        with prog or nullcontext():
            data = run_reproduction(
                sc,
                paper_scenario=paper_sc,
                sets=set_list,
                baseline_sets=base_list,
                compare_linear=linear,
                max_evaluations=max_evaluations,
                robustness=robustness,
                workers=workers,
                progress=report if prog is not None else None,
            )
        write_report(data, stage)
    out.print("Table II (ours beside the paper's):")
    out.print(table2_markdown(data), markup=False, highlight=False)
    out.print(
        f"Wall time {data['wall_time_s']:.0f} s. Report in {out_dir}/ "
        "(reproduce.json, table2.md, table3.md, comparison.md, yaw_pitch.md, figures)"
    )


@app.command()
def convergence(
    out_dir: OutOpt = Path("needleplan-convergence"),
    overrides: SetOpt = None,
    sets: Annotated[str, typer.Option(help="Target sets, e.g. 1,5,9.")] = "1,5,9",
    refinements: Annotated[
        str, typer.Option(help="mesh.refinement levels (relative to the scenario's), from 1.")
    ] = "1,1.25,1.5,2",
    reoptimize_up_to: Annotated[
        float, typer.Option(help="Re-optimize plans at refinements up to this level.")
    ] = 1.5,
    workers: Annotated[int, typer.Option(help="Parallel processes.")] = 2,
    quiet: QuietOpt = False,
) -> None:
    """Mesh-convergence study: answers against element size, extrapolated, plans across meshes."""
    from needleplan.experiments.convergence import convergence_markdown, run_convergence
    from needleplan.output.convergence_figures import convergence_figure
    from needleplan.output.jsonio import write_json
    from needleplan.output.staging import staged_directory

    with _user_errors():
        sc = _load(None, overrides)
        check_output_directory(out_dir)
        try:
            set_list = [int(x) for x in sets.split(",") if x.strip()]
            ref_list = [float(x) for x in refinements.split(",") if x.strip()]
        except ValueError:
            raise ValueError(
                f"--sets/--refinements: expected lists like 1,5,9 and 1,1.5,2, got {sets!r} / "
                f"{refinements!r}"
            ) from None
        if not set_list or any(s < 1 or s > 9 for s in set_list):
            raise ValueError(f"--sets: expected target sets 1-9, got {sets!r}")

        def report(msg: dict) -> None:
            if not quiet:
                console.print(
                    f"set {msg['set']} r={msg['refinement']:g} {msg['kind']}: "
                    f"{msg['nodes']} nodes, error {msg['error_mm']:.3f} mm "
                    f"({msg['wall_time_s']:.0f} s)",
                    markup=False,
                    highlight=False,
                )

        data = run_convergence(
            sc.model_dump(mode="json"),
            sets=set_list,
            refinements=ref_list,
            reoptimize_up_to=reoptimize_up_to,
            workers=workers,
            report=report,
        )
        with staged_directory(out_dir) as stage:
            write_json(stage / "convergence.json", data)
            (stage / "convergence.md").write_text(convergence_markdown(data), encoding="utf-8")
            convergence_figure(data, stage / "convergence.png")
    out.print(convergence_markdown(data), markup=False, highlight=False)
    out.print(f"Wall time {data['wall_time_s']:.0f} s. Outputs in {out_dir}/")


@app.command()
def demo(
    out_dir: OutOpt = Path("demo-output"),
    quiet: QuietOpt = False,
) -> None:
    """The main job on the embedded default scenario: plan set 5, then simulate the plan."""
    base = Path(out_dir)
    with _user_errors(None, out_dir):
        for sub in ("plan", "insertion"):  # both locations are checked before the first run
            check_output_directory(base / sub)
    optimize(None, str(base / "plan"), None, quiet, True)
    plan = json.loads((base / "plan" / "plan.json").read_text())["plan"]
    p = plan["insertion_point"]
    needle = [
        f"needle.insertion_point_mm=[{p[0]!r}, {p[1]!r}, {p[2]!r}]",
        f"needle.yaw_deg={plan['yaw_deg']!r}",
        f"needle.pitch_deg={plan['pitch_deg']!r}",
        f"needle.depth_mm={plan['depth_mm']!r}",
    ]
    out.print("Simulating the optimized insertion with full outputs:")
    simulate(None, str(base / "insertion"), needle, quiet)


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
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from needleplan.implant import load_plan, run_implant
    from needleplan.output.implant_report import write_implant_outputs
    from needleplan.output.staging import _MARKER_TEXT, MARKER_NAME

    with _user_errors(plan_file, out_dir):
        plan = load_plan(plan_file, overrides or [])
        check_output_directory(out_dir)
        # a resumable output folder (tasks/ survive): marked as needleplan's before any work
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / MARKER_NAME).write_text(_MARKER_TEXT, encoding="utf-8")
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
                plan, Path(out_dir), scheduler=scheduler, workers=workers, progress=progress
            )
        write_implant_outputs(data, dose, Path(out_dir))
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
        # work limits, mesh, supports, materials, targets, needle path: the checks a run makes
        sc.build(scenario.parent)
    sys.stdout.write(json.dumps(sc.model_dump(mode="json"), indent=2) + "\n")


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
        return
    try:
        write_json(output, json_schema())
    except (OSError, NeedleplanError) as exc:
        if _options["debug"]:
            raise
        why = _why(output, exc)
        raise _error(f"--output {output}: cannot write the schema ({why})", 2) from None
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
        base = scenario.parent if scenario else None
        sc.check_work(base_dir=base, solve=False)
        m = sc.load_mesh(base)
        sc.check_work(m, solve=False)
        try:
            write_mesh(output, m)
        except (OSError, MeshError) as exc:
            if _options["debug"]:
                raise
            why = _why(output, exc)
            if why == str(exc) and isinstance(exc, MeshError):
                raise _error(str(exc), 2) from None  # the writer's message names the file
            raise _error(f"{output}: cannot write the mesh ({why})", 2) from None
    out.print(QualityReport.from_mesh(m).summary())
    out.print(f"Wrote {output}")


def main() -> None:  # pragma: no cover - console entry point
    """Entry point with quiet library logging."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    install_signal_handlers()
    app()
