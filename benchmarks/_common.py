"""Shared machinery of the workload benchmarks (``bench_*.py``); not a benchmark itself.

Every measurement runs in a fresh subprocess, so that each variant pays its own start-up and
its peak memory (``VmHWM``) is its own. The *baseline* is the pipeline as it was before the
performance work: the source tree of git revision ``BASELINE_REV`` exported with
``git archive`` into a temporary directory and put first on ``PYTHONPATH`` (same interpreter,
same packages, same machine, same run). Both sides are driven only through the public API
(``needleplan.scenario.load_scenario`` with overrides, ``needleplan.simulate``), so the scripts
keep working while the internals change.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
#: main before issue 8 (performance): SuperLU with MMD ordering, eager imports.
BASELINE_REV = "8d6c8be"
PAPER_SECONDS = 70 * 60.0
#: the paper's model, the only one the baseline revision has: nodal contact with node-to-tip
#: relocation and plain linear tets (the current default is the embedded needle on
#: nodal-volume tets); current rows of the "paper" model pin it, so that their ratio to the
#: baseline compares the same work
PAPER_MODEL = ['interaction.model="nodal"', 'material.element="linear_tet"']
MODELS = {
    "paper": ("paper's model (nodal contact, linear tets)", PAPER_MODEL),
    "default": ("default model (embedded needle, nodal-volume tets)", []),
}

_CHILD = r"""
import json, os, sys, time
spec = json.loads(sys.argv[1])
t_import = time.perf_counter()
import needleplan
from needleplan.fem import linsolve
from needleplan.scenario import load_scenario
t_import = time.perf_counter() - t_import
count = {"n": 0}
inner = spec["solver"]
from needleplan.fem import newton as _newton
if hasattr(_newton, "factorize_free"):
    # count where Newton factors, so the solver keeps its own path (the mixed form)
    _ff = _newton.factorize_free
    def _counted(*a, **k):
        count["n"] += 1
        return _ff(*a, **k)
    _newton.factorize_free = _counted
    solver_name = inner
else:  # older revisions: a registered counting solver
    def counting(matrix):
        count["n"] += 1
        return linsolve.factorize(inner, matrix)
    linsolve.register_linear_solver("bench-count", counting)
    solver_name = "bench-count"
# a revision without a preset has the uniform 13 mm phantom as its default: drop the override
from needleplan import scenario as _scenario
known = getattr(_scenario, "MESH_PRESETS", {})
overrides = [
    o for o in spec["overrides"]
    if not (o.startswith("mesh.preset=") and o.split("=", 1)[1].strip("'\"") not in known)
]
overrides += [f"simulation.linear_solver='{solver_name}'"]
sc = load_scenario(None, overrides)
steps_done = []
t_step = [time.perf_counter()]
def progress(rec):
    now = time.perf_counter()
    steps_done.append(now - t_step[0])
    t_step[0] = now
    if spec.get("report_steps"):
        print(json.dumps({"step": len(steps_done), "depth_mm": rec.depth_mm,
                          "s": steps_done[-1]}), file=sys.stderr, flush=True)
runs = []
for i in range(spec["warmup"] + spec["repeats"]):
    count["n"] = 0
    steps_done.clear()
    t0 = time.perf_counter()
    t_step[0] = t0
    res, problem = needleplan.simulate(sc, progress=progress)
    wall = time.perf_counter() - t0
    if i >= spec["warmup"]:
        runs.append({"wall_s": wall, "factorizations": count["n"],
                     "newton_iterations": int(res.newton_iterations),
                     "steps": len(res.steps)})
hwm = 0
with open("/proc/self/status") as fh:
    for line in fh:
        if line.startswith("VmHWM:"):
            hwm = int(line.split()[1])
mesh = problem.tissue.mesh
print(json.dumps({"runs": runs, "peak_rss_mib": hwm / 1024.0, "import_s": t_import,
                  "n_nodes": int(mesh.n_nodes), "n_elements": int(mesh.n_elements),
                  "error_mm": float(res.error_mm),
                  "targets_final": res.targets_final.tolist(),
                  "solver": repr(linsolve.get_linear_solver(inner))
                            if hasattr(linsolve, "get_linear_solver") else inner}))
"""


def run_json_child(code: str, spec: dict[str, Any], src: Path | None = None) -> dict[str, Any]:
    """Run ``python -c code json(spec)`` (``src`` first on the path, one thread) and return
    the JSON object its stdout ends with; RuntimeError with its stderr's tail if it fails."""
    proc = subprocess.run(
        [sys.executable, "-c", code, json.dumps(spec)],
        env=child_env(src),
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def power_law_fit(x: list[float], y: list[float]) -> tuple[float, float] | None:
    """Least-squares ``y = c x^p`` in log-log: (c, p), or None for fewer than two points."""
    import numpy as np

    if len(x) < 2:
        return None
    p, log_c = np.polyfit(np.log(x), np.log(y), 1)
    return float(np.exp(log_c)), float(p)


def log(msg: str) -> None:
    """Progress to stderr."""
    print(msg, file=sys.stderr, flush=True)


def export_revision(rev: str = BASELINE_REV) -> Path:
    """``src/`` of git revision ``rev`` in a temporary directory (kept for the process)."""
    out = Path(tempfile.mkdtemp(prefix=f"needleplan-{rev}-"))
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "src"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out / "src"


def child_env(
    src: Path | None, threads: int = 1, mkl_threads: int | None = None
) -> dict[str, str]:
    """Environment of a measured subprocess: ``src`` first on the path, ``threads`` threads
    (``mkl_threads`` for MKL, if given)."""
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src) + os.pathsep + env.get("PYTHONPATH", "")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    if mkl_threads is not None:
        env["MKL_NUM_THREADS"] = str(mkl_threads)
    return env


def run_insertions(
    src: Path | None,
    overrides: list[str],
    solver: str,
    repeats: int,
    warmup: int = 0,
    timeout_s: float | None = None,
    threads: int = 1,
    report_steps: bool = False,
    mkl_threads: int | None = None,
) -> dict[str, Any]:
    """Time ``repeats`` insertions of the default scenario with ``overrides`` in a subprocess.

    A ``mesh.preset=NAME`` override that the revision does not know is dropped: revisions
    before presets (or before ``uniform``) had the uniform 13 mm phantom as their default.

    Returns the child's report (``runs``, ``peak_rss_mib``, ...) or, on timeout, ``timeout``
    with the per-step times reached.
    """
    spec = {
        "overrides": overrides,
        "solver": solver,
        "repeats": repeats,
        "warmup": warmup,
        "report_steps": report_steps or timeout_s is not None,
    }
    cmd = [sys.executable, "-c", _CHILD, json.dumps(spec)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd,
        env=child_env(src, threads, mkl_threads),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        steps = [json.loads(line) for line in err.splitlines() if line.startswith('{"step"')]
        return {"timeout_s": timeout_s, "wall_s": time.perf_counter() - t0, "steps_done": steps}
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child failed ({proc.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def summarize(report: dict[str, Any]) -> dict[str, Any]:
    """Median / min / max wall time and the counts of the runs."""
    if "runs" not in report:
        return report
    walls = [r["wall_s"] for r in report["runs"]]
    first = report["runs"][0]
    return {
        **report,
        "median_s": statistics.median(walls),
        "min_s": min(walls),
        "max_s": max(walls),
        "newton_iterations": first["newton_iterations"],
        "factorizations": first["factorizations"],
    }


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    import numpy
    import scipy

    rev = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "diff", "--quiet", "HEAD", "--", "src"], capture_output=True
    ).returncode
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "revision": rev + ("+dirty" if dirty else ""),
        "baseline_revision": BASELINE_REV,
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "processor": platform.processor() or platform.machine(),
    }


def fmt(x: float | None, digits: int = 2) -> str:
    """A number for a table cell."""
    return "-" if x is None else f"{x:.{digits}f}"


def table(rows: list[dict[str, Any]], baseline_key: str = "baseline") -> list[str]:
    """Markdown table: median, min, max, ratio to the baseline, memory, Newton, factorizations.

    The ratio is given only for rows of the baseline's model (``model`` "paper", or rows
    without a model); other rows do other work.
    """
    base = next((r for r in rows if r["key"] == baseline_key), None)
    lines = [
        "| variant | nodes | median s | min s | max s | vs baseline | peak MiB | Newton its "
        "| factorizations | error mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "median_s" not in r:
            done = r.get("steps_done", [])
            lines.append(
                f"| {r['label']} | {r.get('n_nodes', '-')} | did not finish in "
                f"{r.get('timeout_s', 0):.0f} s ({len(done)} steps) | - | - | - | - | - | - | - |"
            )
            continue
        ratio = (
            f"{base['median_s'] / r['median_s']:.2f}x"
            if base is not None and "median_s" in base and r.get("model", "paper") == "paper"
            else "- (other model)"
            if r.get("model", "paper") != "paper"
            else "-"
        )
        lines.append(
            f"| {r['label']} | {r['n_nodes']} | {r['median_s']:.2f} | {r['min_s']:.2f} "
            f"| {r['max_s']:.2f} | {ratio} | {r['peak_rss_mib']:.0f} | {r['newton_iterations']} "
            f"| {r['factorizations']} | {r['error_mm']:.4f} |"
        )
    return lines


def write_results(name: str, payload: dict[str, Any], markdown: list[str]) -> None:
    """``results/<name>.json`` and ``results/<name>.md`` (atomically)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    for suffix, text in ((".json", json.dumps(payload, indent=2)), (".md", "\n".join(markdown))):
        path = RESULTS / f"{name}{suffix}"
        tmp = path.with_suffix(suffix + ".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, path)


def insertion_benchmark(
    name: str,
    title: str,
    overrides: list[str],
    argv: list[str] | None = None,
    repeats: int = 3,
    warmup: int = 1,
    baseline_repeats: int | None = None,
    timeout_s: float | None = None,
    baseline_timeout_s: float | None = None,
    models: str = "paper,default",
) -> dict[str, Any]:
    """One insertion workload: the baseline and the current pipeline's solvers, same run.

    Command-line options (``argv``): ``--repeats``, ``--warmup``, ``--baseline-repeats``,
    ``--timeout-s``, ``--baseline-timeout-s`` (0: skip the baseline), ``--no-baseline``,
    ``--variants auto,scipy`` (linear solvers), ``--models paper,default`` (:data:`MODELS`:
    the baseline's model, pinned, and the current default model), ``--threads N`` (BLAS/MKL
    threads of the current runs; the baseline keeps one: its SuperLU has none), ``--name``
    (results file stem).
    """
    import argparse

    parser = argparse.ArgumentParser(description=title)
    parser.add_argument("--repeats", type=int, default=repeats)
    parser.add_argument("--warmup", type=int, default=warmup)
    parser.add_argument("--baseline-repeats", type=int, default=baseline_repeats)
    parser.add_argument("--timeout-s", type=float, default=timeout_s)
    parser.add_argument("--baseline-timeout-s", type=float, default=baseline_timeout_s)
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--variants", default="auto,scipy")
    parser.add_argument("--models", default=models)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--name", default=name)
    parser.add_argument(
        "--max-memory-GB",
        type=float,
        help="raise the current runs' memory cap (limits.max_memory_GB): the estimate refuses "
        "work it expects not to fit; the run's measured peak is in the table",
    )
    args = parser.parse_args(argv)
    info = machine()
    # (key, label, source tree, solver, repeats, model, model overrides)
    variants: list[tuple[str, str, Path | None, str, int, str, list[str]]] = []
    if not args.no_baseline and args.baseline_timeout_s != 0:
        variants.append(
            (
                "baseline",
                f"baseline ({BASELINE_REV}: SuperLU MMD; the paper's model)",
                export_revision(),
                "scipy",
                args.baseline_repeats or args.repeats,
                "paper",
                [],
            )
        )
    labels = {
        "auto": "'auto' (Pardiso if installed)",
        "scipy": "'scipy' (SuperLU + METIS if pymetis)",
        "pardiso": "'pardiso'",
    }
    for model in [m for m in args.models.split(",") if m]:
        model_label, model_overrides = MODELS[model]
        if args.max_memory_GB is not None:
            model_overrides = [*model_overrides, f"limits.max_memory_GB={args.max_memory_GB}"]
        for v in args.variants.split(","):
            variants.append(
                (
                    f"{model}-{v}",
                    f"current, {model_label}, {labels.get(v, repr(v))}",
                    None,
                    v,
                    args.repeats,
                    model,
                    model_overrides,
                )
            )
    rows = []
    for key, label, src, solver, n, model, extra in variants:
        log(f"{name}: {label} x{n} ...")
        limit = args.baseline_timeout_s if key == "baseline" else args.timeout_s
        threads = 1 if key == "baseline" else max(1, args.threads)
        rep = summarize(
            run_insertions(src, overrides + extra, solver, n, args.warmup, limit, threads)
        )
        rep.update(threads=threads)
        rep.update(key=key, label=label, solver_name=solver, model=model)
        rows.append(rep)
        if "median_s" in rep:
            log(
                f"  median {rep['median_s']:.2f} s, {rep['newton_iterations']} Newton its, "
                f"{rep['factorizations']} factorizations, {rep['peak_rss_mib']:.0f} MiB"
            )
        else:
            log(f"  did not finish in {limit} s ({len(rep.get('steps_done', []))} steps)")
    base = next((r for r in rows if r["key"] == "baseline" and "targets_final" in r), None)
    for r in rows:
        if base is not None and "targets_final" in r and r["model"] == "paper":
            import numpy as np

            r["targets_differ_from_baseline_mm"] = float(
                np.abs(np.subtract(r["targets_final"], base["targets_final"])).max()
            )
    md = [
        f"# {title}",
        "",
        f"{info['date_utc']}, revision {info['revision']}, baseline {BASELINE_REV}, "
        f"{info['cpus']} CPUs (load {info['load_avg_1min']:.1f} at start), "
        f"{_threads_text(args.threads)}; "
        f"`python benchmarks/{name}.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
        "",
        f"Scenario: default with `{' '.join(overrides) or '(no overrides)'}`; the paper's "
        f"model adds `{' '.join(PAPER_MODEL)}` (the baseline revision has only that model). "
        "Wall time of `needleplan.simulate` per insertion (after "
        f"{args.warmup} untimed warm-up run(s) in the same process); peak = VmHWM of the "
        "process; vs baseline = baseline median / this median, for the same model only.",
        "",
        *table(rows),
        "",
    ]
    for r in rows:
        if "targets_differ_from_baseline_mm" in r:
            md.append(
                f"- {r['label']}: final targets differ from the baseline's by "
                f"{r['targets_differ_from_baseline_mm']:.1e} mm; solver {r.get('solver')}"
            )
    payload = {"machine": info, "overrides": overrides, "rows": rows}
    write_results(args.name, payload, md)
    print("\n".join(md))
    return payload


def _threads_text(threads: int) -> str:
    if threads <= 1:
        return "one thread per run"
    return f"{threads} BLAS/MKL threads per current run (the baseline one)"
