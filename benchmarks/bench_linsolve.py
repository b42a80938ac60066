"""Benchmark: factorization of the phantom's reduced tangent with each ordering and solver.

The matrix: the default phantom at the requested size (``box_with_ellipsoid`` via
``bench_fem.build_case``), Table I material, bottom face fixed, the nodes along the needle line
displaced, tangent at the smooth needle-drag state of ``bench_fem.smooth_state``, restricted to
the free dofs (as ``needleplan.fem.newton`` factors it). Every variant factors the same matrix
``--repeats`` times (one thread) and solves once; the first row is the baseline (SuperLU as
the package used it before: symmetric mode, ``MMD_AT_PLUS_A``, chosen anew every time).

Usage: ``python benchmarks/bench_linsolve.py [--sizes paper,5k] [--repeats 3]``; writes
``results/linsolve.json`` and ``results/linsolve.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).parent))
from bench_fem import build_case, parse_sizes, smooth_state  # noqa: E402

from needleplan.fem import Assembler  # noqa: E402
from needleplan.fem.linsolve import ScipySolver  # noqa: E402
from needleplan.fem.ordering import fill_reducing_permutation, have_metis  # noqa: E402
from needleplan.fem.pardiso import PardisoSolver, pardiso_available  # noqa: E402


def reduced_tangent(target: int | None) -> sp.csr_matrix:
    case = build_case(target)
    mesh = case["mesh"]
    asm = Assembler(mesh.nodes, mesh.tets, case["material"])
    _, K = asm.force_and_tangent(smooth_state(mesh.nodes))
    free = case["free"]
    return K[free][:, free].tocsr()


def raw_superlu(spec: str, symmetric: bool):
    def run(A: sp.csr_matrix):
        opts = {"SymmetricMode": True} if symmetric else {}
        lu = spla.splu(
            sp.csc_matrix(A),
            permc_spec=spec,
            diag_pivot_thresh=0.0 if symmetric else 1.0,
            options=opts,
        )
        return lu.solve, lu.L.nnz + lu.U.nnz

    return run


def prepermuted_superlu(method: str):
    def run(A: sp.csr_matrix):
        p = fill_reducing_permutation(A, method)
        lu = spla.splu(
            sp.csc_matrix(A[p][:, p]),
            permc_spec="NATURAL",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        inv = np.empty_like(p)
        inv[p] = np.arange(p.size)
        return (lambda b: lu.solve(b[p])[inv]), lu.L.nnz + lu.U.nnz

    return run


def solver_object(solver):
    def run(A: sp.csr_matrix):
        return solver.factorize(A), None

    return run


def variants(big: bool) -> dict[str, object]:
    v: dict[str, object] = {
        "SuperLU symmetric, MMD_AT_PLUS_A (before: baseline)": raw_superlu("MMD_AT_PLUS_A", True),
        "SuperLU symmetric, COLAMD": raw_superlu("COLAMD", True),
        "SuperLU symmetric, MMD_ATA": raw_superlu("MMD_ATA", True),
        "SuperLU general LU, COLAMD (partial pivoting)": raw_superlu("COLAMD", False),
        "SuperLU symmetric, reverse Cuthill-McKee (ordering each time)": prepermuted_superlu("rcm"),
    }
    if not big:
        v["SuperLU symmetric, NATURAL (no ordering)"] = raw_superlu("NATURAL", True)
    if have_metis():
        v["SuperLU symmetric, METIS (ordering each time)"] = prepermuted_superlu("metis")
        v["ScipySolver('metis'), ordering once per pattern"] = "scipy-metis"
    if pardiso_available():
        v["Pardiso mtype=-2, analysis each time"] = "pardiso-fresh"
        v["Pardiso mtype=-2, analysis once per pattern"] = "pardiso"
    return v


def time_variant(fn, A: sp.csr_matrix, repeats: int) -> dict:
    b = np.ones(A.shape[0])
    times, fill = [], None
    if fn == "scipy-metis":
        solver = ScipySolver("metis")
        solver.analyse(A)  # paid once per pattern, outside the loop
        fn = solver_object(solver)
    elif fn == "pardiso":
        solver = PardisoSolver()
        solver.analyse(A)
        fn = solver_object(solver)
    elif fn == "pardiso-fresh":
        fn = solver_object(PardisoSolver(keep_idle=0))
    x = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        solve, fill = fn(A)
        times.append(time.perf_counter() - t0)
        x = solve(b)
        del solve
    t0 = time.perf_counter()
    assert x is not None
    res = float(np.abs(A @ x - b).max() / (abs(A).sum(axis=1).max() * np.abs(x).max()))
    return {
        "samples_s": times,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "fill_nnz": fill,
        "relative_residual": res,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="paper,5k")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    report = []
    with threadpool_limits(limits=1):
        for label, target in parse_sizes(args.sizes):
            A = reduced_tangent(target)
            print(f"{label}: {A.shape[0]} free dofs, nnz {A.nnz}", file=sys.stderr, flush=True)
            rows = []
            for name, fn in variants(A.shape[0] > 5000).items():
                r = time_variant(fn, A, args.repeats)
                r["variant"] = name
                rows.append(r)
                print(f"  {name:<62} {r['median_s']:.3f} s", file=sys.stderr, flush=True)
            report.append({"size": label, "dofs": A.shape[0], "nnz": A.nnz, "rows": rows})
    lines = [
        "# Factorization of the reduced tangent",
        "",
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"`python benchmarks/bench_linsolve.py --sizes {args.sizes} --repeats {args.repeats}`, "
        "one thread. Seconds per factorization (median / min / max of the repeats); ratio = "
        "baseline median / this median, same matrix, same run.",
        "",
    ]
    for entry in report:
        base = entry["rows"][0]["median_s"]
        lines += [
            f"## {entry['size']}: {entry['dofs']} free dofs, nnz(K_free) {entry['nnz']}",
            "",
            "| variant | median s | min s | max s | vs baseline | nnz(L+U) | rel. residual |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in entry["rows"]:
            fill = "-" if r["fill_nnz"] is None else f"{r['fill_nnz']:,}"
            lines.append(
                f"| {r['variant']} | {r['median_s']:.4f} | {r['min_s']:.4f} | {r['max_s']:.4f} "
                f"| {base / r['median_s']:.2f}x | {fill} | {r['relative_residual']:.1e} |"
            )
        lines.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "linsolve.json").write_text(json.dumps(report, indent=2))
    (args.out / "linsolve.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
