"""Command-line interface: ``needleplan simulate | optimize | reproduce | demo | mesh | schema``.

The only module that prints. Errors of the user's making (bad scenario, bad mesh, solver
failure) end with a one-paragraph message and exit code 2, never a traceback.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from needleplan.errors import NeedleplanError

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


@contextmanager
def _user_errors():
    try:
        yield
    except (NeedleplanError, ValueError, FileNotFoundError) as exc:
        console.print(f"[bold red]error:[/] {exc}", highlight=False, markup=True)
        raise typer.Exit(2) from None


def _load(scenario: Path | None, overrides: list[str] | None):
    from needleplan.scenario import load_scenario

    return load_scenario(scenario, overrides or [])


def _progress(total_mm: float, quiet: bool, label: str = "insertion"):
    if quiet:
        return None, None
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
        prog.update(
            task,
            completed=rec.depth_mm,
            info=(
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

    with _user_errors():
        sc = _load(scenario, overrides)
        base = scenario.parent if scenario else None
        prog, update = _progress(sc.needle.depth_mm, quiet)
        t0 = time.perf_counter()
        if prog is not None:
            with prog:
                result, problem = run_simulation(
                    sc, base_dir=base, keep_frames=sc.output.time_series, progress=update
                )
        else:
            result, problem = run_simulation(sc, base_dir=base, keep_frames=sc.output.time_series)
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


@app.command()
def demo(
    out_dir: OutOpt = Path("demo-output"),
    quiet: QuietOpt = False,
) -> None:
    """Run the main job on the embedded default scenario (the paper's set 5)."""
    simulate(None, out_dir, None, quiet)


@app.command()
def validate(
    scenario: Annotated[Path, typer.Argument(help="Scenario file.")], overrides: SetOpt = None
) -> None:
    """Check a scenario file and print the validated scenario as JSON."""
    with _user_errors():
        sc = _load(scenario, overrides)
    out.print_json(json.dumps(sc.model_dump(mode="json")))


@app.command()
def schema(
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Write to a file.")] = None,
) -> None:
    """Print (or write) the JSON schema of scenario files, for editors."""
    from needleplan.output.jsonio import write_json
    from needleplan.scenario import json_schema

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

    with _user_errors():
        sc = _load(scenario, overrides)
        m = sc.mesh.load(scenario.parent if scenario else None)
        write_mesh(output, m)
    out.print(QualityReport.from_mesh(m).summary())
    out.print(f"Wrote {output}")


def main() -> None:  # pragma: no cover - console entry point
    """Entry point with quiet library logging."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    app()
