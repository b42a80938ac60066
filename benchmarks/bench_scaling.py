"""Cost against mesh size: one Newton cycle's parts, and whole insertions, against dofs.

For phantoms of about ``--nodes`` nodes: the tangent at a needle-drag-like state
(``bench_fem.build_case`` / ``smooth_state``), restricted to the free dofs, then per call
(median of ``--repeats``, one thread): assembly (``force_and_tangent``), one factorization with
each solver (the baseline SuperLU MMD only up to ``--baseline-max-nodes``, SuperLU + METIS up
to ``--scipy-max-nodes``) and one solve. Fits ``time = c * dofs^p`` on each series and plots
them, with the whole-insertion medians of ``results/bench_insertion_*.json`` when present.
``python benchmarks/bench_scaling.py`` -> results/bench_scaling.{json,md,png}
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from _common import RESULTS, log, machine, power_law_fit, write_results
from bench_fem import build_case, smooth_state
from threadpoolctl import threadpool_limits

from needleplan.fem import Assembler
from needleplan.fem.linsolve import ScipySolver
from needleplan.fem.pardiso import PardisoSolver, pardiso_available

#: result-file row keys of the whole-insertion series, and their labels
INSERTION_SERIES = {
    "baseline": "baseline 8d6c8be",
    "default-auto": "default model, [fast]",
    "paper-auto": "the paper's model, [fast]",
}


def timed(fn, repeats: int) -> float:
    fn()  # warm-up (and the per-pattern analysis where a solver caches one)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def fit(dofs: list[int], secs: list[float]) -> float | None:
    """The exponent p of ``secs = c dofs^p``."""
    f = power_law_fit(dofs, secs)
    return None if f is None else f[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--nodes", default="653,1500,3000,6000,12000,25000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline-max-nodes", type=int, default=6000)
    parser.add_argument("--scipy-max-nodes", type=int, default=12000)
    args = parser.parse_args()
    info = machine()
    series: dict[str, list[tuple[int, float]]] = {}
    solvers = {"baseline SuperLU MMD (factorization)": (ScipySolver("mmd"),
                                                         args.baseline_max_nodes),
               "SuperLU + METIS, ordering cached (factorization)": (ScipySolver("metis"),
                                                                    args.scipy_max_nodes)}
    if pardiso_available():
        solvers["Pardiso -2, analysis cached (factorization)"] = (PardisoSolver(), 10**9)
    with threadpool_limits(limits=1):
        for target in (int(n) for n in args.nodes.split(",")):
            case = build_case(None if target == 653 else target)
            mesh = case["mesh"]
            asm = Assembler(mesh.nodes, mesh.tets, case["material"])
            u = smooth_state(mesh.nodes)
            free = case["free"]
            _, K = asm.force_and_tangent(u)
            A = K[free][:, free].tocsr()
            n = A.shape[0]
            log(f"{mesh.n_nodes} nodes, {n} free dofs")
            series.setdefault("assembly (forces + tangent)", []).append(
                (n, timed(lambda a=asm, x=u: a.force_and_tangent(x), args.repeats)))
            for name, (solver, max_nodes) in solvers.items():
                if mesh.n_nodes > max_nodes:
                    continue
                series.setdefault(name, []).append(
                    (n, timed(lambda s=solver, m=A: s.factorize(m), args.repeats)))
                log(f"  {name}: {series[name][-1][1]:.3f} s")
                if "Pardiso" in name or ("METIS" in name and not pardiso_available()):
                    f = solver.factorize(A)
                    b = np.ones(n)
                    series.setdefault("solve (back-substitution)", []).append(
                        (n, timed(lambda f=f, r=b: f(r), args.repeats)))
                    del f
    # whole insertions: for each model and size, the newest result file's median (the files
    # hold runs of many revisions; the table names the one each point comes from)
    newest: dict[tuple[str, int], tuple[str, float, str]] = {}
    for path in sorted(RESULTS.glob("bench_insertion_*.json")):
        data = json.loads(path.read_text())
        when = str(data.get("machine", {}).get("date_utc", ""))
        rev = str(data.get("machine", {}).get("revision", "?"))
        for r in data["rows"]:
            key = r.get("key")
            if key in INSERTION_SERIES and "median_s" in r and "+" not in rev:
                k = (key, int(r["n_nodes"]))
                if k not in newest or when > newest[k][0]:
                    newest[k] = (when, float(r["median_s"]), rev)
    sources: list[str] = []
    for key, label in INSERTION_SERIES.items():
        pts = sorted((3 * n, v[1]) for (k, n), v in newest.items() if k == key)
        if len(pts) >= 2:
            series[f"whole insertion, {label} (3 x nodes dofs)"] = pts
            sources.append(label + ": " + ", ".join(
                f"{n} nodes `{v[2]}` ({v[0]})" for (k, n), v in sorted(newest.items())
                if k == key))
    fits = {name: fit([d for d, _ in pts], [s for _, s in pts]) for name, pts in series.items()}
    md = [
        "# Cost against mesh size",
        "",
        f"{info['date_utc']}, revision {info['revision']}, one thread; "
        f"`python benchmarks/bench_scaling.py --nodes {args.nodes}`. Seconds per call "
        "(median); exponent p of a least-squares fit time = c dofs^p.",
        "",
        "| series | " + " | ".join(f"{d} dofs" for d in sorted({d for p in series.values()
                                                                 for d, _ in p})) + " | p |",
    ]
    all_dofs = sorted({d for p in series.values() for d, _ in p})
    md.append("|---" * (len(all_dofs) + 2) + "|")
    for name, pts in series.items():
        by = dict(pts)
        cells = [f"{by[d]:.3g}" if d in by else "" for d in all_dofs]
        p = fits[name]
        md.append(f"| {name} | " + " | ".join(cells) + f" | {'-' if p is None else f'{p:.2f}'} |")
    if sources:
        md += ["", "Whole insertions: the newest result file of each size "
               "(`results/bench_insertion_*.json`, clean revisions only): " + "; ".join(sources)
               + "."]
    md += ["", "![cost against dofs](bench_scaling.png)", ""]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for name, pts in series.items():
        d, s = zip(*pts, strict=True)
        p = fits[name]
        ax.loglog(d, s, "o-", label=name + ("" if p is None else f" (p = {p:.2f})"))
    ax.set_xlabel("free dofs")
    ax.set_ylabel("seconds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "bench_scaling.png", dpi=120)
    write_results("bench_scaling", {"machine": info, "series": series, "fits": fits}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
