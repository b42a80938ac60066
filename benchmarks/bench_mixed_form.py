"""Benchmark: the nodal-volume tangent factored in its mixed (one-ring) form against condensed.

Same run, same insertion (set 5, un-optimized pose, the default scenario's nodal-volume tets),
each variant in a fresh subprocess, one thread:

- ``condensed`` (the baseline): the solver factors the two-ring tangent ``K = L + C^T W C``;
- ``mixed``: it factors ``[[L, C^T], [C, -W^-1]]`` (``needleplan.fem.condensed``).

for SuperLU (scipy's, with the ordering that ``"auto"`` resolves to: METIS when pymetis is
installed, else MMD) and, when installed, Pardiso; on the default uniform mesh and on the band
mesh of docs/convergence.md (``mesh.band={half_width_mm=10,element_size_mm=5}``, axial 6.5 mm).

Usage: ``python benchmarks/bench_mixed_form.py [--repeats 3] [--meshes default,band]
[--name bench_mixed_form]``. Writes ``results/<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np
from _common import log, machine, run_json_child, write_results

MESHES = {
    "default": [],
    "band": ["mesh.band={half_width_mm=10,element_size_mm=5}", "mesh.axial_element_size_mm=6.5"],
}

_CHILD = r"""
import json, resource, sys, time
spec = json.loads(sys.argv[1])
from needleplan.api import simulate
from needleplan.fem import linsolve, newton
from needleplan.fem.linsolve import ScipySolver, register_linear_solver
from needleplan.scenario import load_scenario
mixed = spec["form"] == "mixed"
if spec["solver"] == "pardiso":
    from needleplan.fem.pardiso import PardisoSolver
    solver = PardisoSolver(mixed_form=mixed)
else:
    solver = ScipySolver(mixed_form=mixed)
register_linear_solver("bench-mixed", solver)
count = {"factorizations": 0, "solves": 0}
inner = newton.factorize_free
def counting(*args, **kw):
    f = inner(*args, **kw)
    count["factorizations"] += 1
    def solve(b):
        count["solves"] += 1
        return f(b)
    return solve
newton.factorize_free = counting
sc = load_scenario(None, spec["overrides"] + ["simulation.linear_solver='bench-mixed'"])
runs = []
for _ in range(spec["repeats"]):
    for k in count:
        count[k] = 0
    t = time.perf_counter()
    res, _ = simulate(sc)
    runs.append({"wall_s": time.perf_counter() - t, **count,
                 "newton_iterations": sum(s.newton_iterations for s in res.steps)})
print(json.dumps({
    "runs": runs, "error_mm": res.error_mm, "targets": res.targets_final.tolist(),
    "n_nodes": int(res.reference_nodes.shape[0]) if hasattr(res, "reference_nodes") else None,
    "solver": repr(solver),
    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
}))
"""


def run(solver: str, form: str, overrides: list[str], repeats: int) -> dict:
    spec = {"solver": solver, "form": form, "overrides": overrides, "repeats": repeats}
    out = run_json_child(_CHILD, spec)
    walls = [r["wall_s"] for r in out["runs"]]
    return {
        **out,
        "median_s": statistics.median(walls),
        "min_s": min(walls),
        "max_s": max(walls),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--meshes", default="default,band")
    parser.add_argument("--name", default="bench_mixed_form", help="results file name")
    args = parser.parse_args(argv)
    from needleplan.fem.pardiso import pardiso_available

    solvers = ["scipy"] + (["pardiso"] if pardiso_available() else [])
    info = machine()
    rows = []
    for mesh in args.meshes.split(","):
        for solver in solvers:
            pair = {}
            for form in ("condensed", "mixed"):
                log(f"{mesh} {solver} {form}")
                pair[form] = run(solver, form, MESHES[mesh], args.repeats)
            a, b = pair["condensed"], pair["mixed"]
            diff = float(np.abs(np.subtract(a["targets"], b["targets"])).max())
            for form, r in pair.items():
                rows.append(
                    {
                        "mesh": mesh,
                        "form": form,
                        **r,
                        "vs_condensed": a["median_s"] / r["median_s"],
                        "target_diff_mm": diff,
                    }
                )
    lines = [
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs (load "
        f"{info['load_avg_1min']:.1f} at start), one thread per run; "
        f"`python benchmarks/bench_mixed_form.py --repeats {args.repeats} --meshes {args.meshes} "
        f"--name {args.name}` ({sys.executable})",
        "",
        "Set 5, un-optimized pose, nodal-volume tets, embedded needle. Wall time of "
        "`needleplan.simulate` per insertion; baseline = the condensed form, same solver, "
        "same run.",
        "",
        "| mesh | solver | form | median s | min s | max s | vs condensed | peak MiB | Newton its "
        "| factorizations | solves | error mm | targets vs condensed mm |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = r["runs"][0]
        lines.append(
            f"| {r['mesh']} | {r['solver']} | {r['form']} | {r['median_s']:.2f} | "
            f"{r['min_s']:.2f} | {r['max_s']:.2f} | {r['vs_condensed']:.2f}x | "
            f"{r['peak_rss_mib']:.0f} | {first['newton_iterations']} | "
            f"{first['factorizations']} | {first['solves']} | {r['error_mm']:.4f} | "
            f"{r['target_diff_mm']:.1e} |"
        )
    write_results(args.name, {"machine": info, "rows": rows}, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
