"""Memory of the factorization against mesh size: what the work limits should expect.

For uniform phantoms of about ``--nodes`` nodes (default element and material, bottom held):
the reduced tangent at rest, factored the way an insertion factors it (the nodal-volume tet's
mixed form, double and single precision) with each installed solver, each case in a fresh
process. Reports the process's peak resident memory (VmHWM) after assembling and after
factoring, the factor's own resident memory (VmRSS with the factor alive minus before it), and
fits ``factor = c unknowns^p`` over the larger sizes (3D nested dissection predicts fill
growing like unknowns^(4/3)).
``python benchmarks/bench_memory.py [--nodes 653,2600,5000,10000,20000]`` ->
results/bench_memory.{json,md}
"""

from __future__ import annotations

import argparse

from _common import log, machine, power_law_fit, run_json_child, write_results

_CHILD = r"""
import json, sys
import numpy as np
spec = json.loads(sys.argv[1])

def status_mib(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0

from needleplan.fem.condensed import condensed_parts, force_and_tangent
from needleplan.fem.linsolve import ScipySolver, factorize_free
from needleplan.fem.newton import _Increment, NewtonOptions
from needleplan.insertion import RunState
from needleplan.scenario import load_scenario
from needleplan.mesh.phantom import element_size_for_nodes

h = element_size_for_nodes(spec["nodes"])
sc = load_scenario(None, ["mesh.preset=uniform", f"mesh.element_size_mm={h}"])
problem = sc.build()
run = RunState(problem.tissue, problem.pose, problem.law, problem.targets, problem.settings)
inc = _Increment(run.asm, run.supports, NewtonOptions())
u = np.zeros(3 * run.n)
_, K = force_and_tangent(run.asm, u, summed=False)
parts = condensed_parts(K)
after_assembly = status_mib("VmHWM")
rss_assembled = status_mib("VmRSS")
if spec["solver"] == "pardiso":
    from needleplan.fem.pardiso import PardisoSolver
    solver = PardisoSolver()
else:
    solver = ScipySolver()
f = factorize_free(solver, K, inc.free, parts, spec["single"])
after_factor = status_mib("VmHWM")
factor_mib = status_mib("VmRSS") - rss_assembled  # the factor, alive
print(json.dumps({"nodes": int(run.n), "elements": int(run.tets.shape[0]),
                  "unknowns": int(inc.free.size + (parts.weights.size if parts else 0)),
                  "after_assembly_mib": after_assembly, "after_factor_mib": after_factor,
                  "factor_mib": factor_mib}))
"""


def main() -> None:
    """Every size and solver, each in a fresh process; the table and the fits."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", default="653,2600,5000,10000,20000")
    ap.add_argument("--solvers", default="scipy,pardiso")
    args = ap.parse_args()
    info = machine()
    rows = []
    for solver in args.solvers.split(","):
        if solver == "pardiso":
            from needleplan.fem.pardiso import pardiso_available

            if not pardiso_available():
                continue
        for single in (False, True):
            for n in (int(s) for s in args.nodes.split(",")):
                spec = {"nodes": n, "solver": solver, "single": single}
                log(f"{solver} single={single} ~{n} nodes ...")
                try:
                    rows.append({**spec, **run_json_child(_CHILD, spec)})
                except RuntimeError as exc:
                    log(str(exc)[-2000:])
    md = [
        "# Memory of the factorization against mesh size",
        "",
        f"{info['date_utc']}, revision {info['revision']}, one thread; "
        f"`python benchmarks/bench_memory.py --nodes {args.nodes}`. Default model "
        "(nodal-volume tets, mixed form), uniform phantom, tangent at rest; peak = VmHWM.",
        "",
        "| solver | precision | nodes | elements | unknowns | peak after assembly MiB "
        "| peak after factoring MiB | factor (resident) MiB |",
        "|---|---|---|---|---|---|---|---|",
    ]
    fits = {}
    for r in rows:
        md.append(
            f"| {r['solver']} | {'single' if r['single'] else 'double'} | {r['nodes']} | "
            f"{r['elements']} | {r['unknowns']} | {r['after_assembly_mib']:.0f} | "
            f"{r['after_factor_mib']:.0f} | {r['factor_mib']:.0f} |"
        )
    md += ["", "| solver | precision | factor MiB = c unknowns^p: c | p |", "|---|---|---|---|"]
    for solver in args.solvers.split(","):
        for single in (False, True):
            big = [
                r
                for r in rows
                if r["solver"] == solver and r["single"] == single and r["unknowns"] >= 5000
            ]
            f = power_law_fit(
                [r["unknowns"] for r in big], [max(r["factor_mib"], 1e-3) for r in big]
            )
            if f is not None:
                fits[f"{solver}-{'single' if single else 'double'}"] = f
                md.append(
                    f"| {solver} | {'single' if single else 'double'} | {f[0]:.3g} | "
                    f"{f[1]:.2f} |"
                )
    write_results("bench_memory", {"machine": info, "rows": rows, "fits": fits}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
