"""When to refactor the GMRES preconditioner: the default insertion at several thresholds.

Newton-Krylov keeps a factorization as GMRES's preconditioner and refactors once a solve
needed more than ``simulation.krylov_refactor_after`` iterations. A factorization costs 25
(Pardiso) to 70 (SuperLU) solves on the band mesh, so the threshold trades the two. The
baseline is the previous default (15) of the same source in the same run; every variant must
give the same targets to solver tolerance.

``python benchmarks/bench_krylov_refactor.py [--repeats 2] [--thresholds 15,4,8,10]
[--solvers auto,scipy]`` -> results/bench_krylov_refactor.{json,md}
"""

import argparse

from _common import fmt, log, machine, run_insertions, summarize, table, write_results

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--thresholds", default="15,4,8,10")
    parser.add_argument("--solvers", default="auto,scipy")
    args = parser.parse_args()
    from needleplan.fem.linsolve import available_linear_solvers

    thresholds = [int(t) for t in args.thresholds.split(",")]
    rows = []
    for solver in [s for s in args.solvers.split(",") if s in available_linear_solvers()]:
        for k in thresholds:
            label = f"{solver}, refactor after {k} GMRES iterations"
            log(f"{label} ...")
            rep = summarize(
                run_insertions(
                    None,
                    [
                        "output.time_series=false",
                        "simulation.krylov_min_dofs=0",  # GMRES only on large systems
                        f"simulation.krylov_refactor_after={k}",
                    ],
                    solver,
                    args.repeats,
                )
            )
            base = k == thresholds[0]
            key = ("baseline" if base else str(k)) + ("" if solver == "auto" else f"-{solver}")
            label += " (baseline)" if base else ""
            rows.append({"key": key, "label": label, "solver": solver, **rep})
    md = [
        "# GMRES preconditioner refresh (the default insertion, set 5, band mesh)",
        "",
        f"Machine: {machine()}",
        "",
        f"`python benchmarks/bench_krylov_refactor.py --repeats {args.repeats} "
        f"--thresholds {args.thresholds} --solvers {args.solvers}`",
        "",
    ]
    for solver in sorted({r["solver"] for r in rows}):
        sub = [r for r in rows if r["solver"] == solver]
        for r in sub:
            r_key = r["key"]
            r["key"] = "baseline" if r_key.startswith("baseline") else r_key
        md += [f"## {solver}", "", *table(sub), ""]
    worst = max(
        abs(a - b)
        for r in rows[1:]
        for ta, tb in zip(rows[0]["targets_final"], r["targets_final"], strict=True)
        for a, b in zip(ta, tb, strict=True)
    ) if len(rows) > 1 else None
    md.append(f"Targets agree between all variants to {fmt(worst, 9)} mm.")
    write_results("bench_krylov_refactor", {"thresholds": thresholds, "rows": rows}, md)
