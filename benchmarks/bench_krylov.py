"""Newton-Krylov against modified Newton, same run: GMRES preconditioned by a kept factorization.

The baseline is the same source with ``simulation.krylov_iterations=0`` (plain modified Newton,
refactoring whenever the residual falls less than ``newton_reuse_ratio`` per iteration). Both
run the set-5 insertion to ``--depth`` mm on the given mesh, with each installed solver.

``python benchmarks/bench_krylov.py [--repeats 1] [--depth 20] [--mesh band|paper]``
-> results/bench_krylov_<mesh>.{json,md}
"""

import argparse

from _common import fmt, log, machine, run_insertions, summarize, table, write_results

MESHES = {
    # 3760 nodes: a 4 mm band (half width 8 mm) along the needle, 6.5 mm axially, 13 mm far away
    "band": [
        "mesh.band={half_width_mm=8.0,element_size_mm=5.0}",
        "mesh.axial_element_size_mm=6.5",
    ],
    "paper": ["mesh.preset=paper"],  # 653 nodes, uniform
}

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--depth", type=float, default=20.0)
    parser.add_argument("--mesh", choices=sorted(MESHES), default="band")
    parser.add_argument("--solvers", default="scipy,pardiso")
    args = parser.parse_args()
    from needleplan.fem.linsolve import available_linear_solvers

    common = MESHES[args.mesh] + [
        f"needle.depth_mm={args.depth}",
        "output.time_series=false",
        "simulation.krylov_min_dofs=0",
    ]
    rows = []
    for solver in [s for s in args.solvers.split(",") if s in available_linear_solvers()]:
        for key, k in (("baseline", 0), ("krylov", 40)):
            label = f"{solver}, " + ("modified Newton" if k == 0 else "GMRES + kept factor")
            log(f"{label} ...")
            rep = summarize(
                run_insertions(
                    None, common + [f"simulation.krylov_iterations={k}"], solver, args.repeats
                )
            )
            rows.append(
                {
                    "key": key if solver == "scipy" else f"{key}-{solver}",
                    "label": label,
                    "solver": solver,
                    **rep,
                }
            )
    md = [
        f"# Newton-Krylov ({args.mesh} mesh, set 5 to {args.depth:g} mm)",
        "",
        f"Machine: {machine()}",
        "",
        *table(rows),
        "",
        "Ratios are against scipy modified Newton (the baseline) of the same run. Targets agree "
        "between variants to: "
        + fmt(
            max(
                abs(a - b)
                for r in rows[1:]
                for ta, tb in zip(rows[0]["targets_final"], r["targets_final"], strict=True)
                for a, b in zip(ta, tb, strict=True)
            )
            if len(rows) > 1
            else None,
            5,
        )
        + " mm.",
    ]
    write_results(
        f"bench_krylov_{args.mesh}", {"mesh": args.mesh, "depth_mm": args.depth, "rows": rows}, md
    )
    print("\n".join(md))
