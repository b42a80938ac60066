"""Benchmark: wall time of one full needle insertion (the default scenario), several variants.

Variants timed in the same run, so their ratios are comparable on a noisy machine:

- ``neo-Hookean, modified Newton`` (the default: factorization reused while it converges fast)
- ``neo-Hookean, exact Newton`` (the baseline: refactorize every iteration)
- ``linear elastic`` (the fast option)

Usage: ``python benchmarks/bench_insertion.py [--sizes paper,5k] [--repeats 3] [--out DIR]``.
Writes ``insertion.json`` and ``insertion.md`` into the output directory (default
``benchmarks/results``). The paper reports 70 minutes per simulation (Matlab, 570 nodes).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

import needleplan.fem.newton as newton_module
from needleplan.insertion import simulate_insertion
from needleplan.mesh.phantom import element_size_for_nodes
from needleplan.scenario import load_scenario

PAPER_SECONDS = 70 * 60.0


def count_factorizations():
    """Wrap solve_equilibrium to count factorizations of the reduced tangent."""
    counter = {"n": 0}
    original = newton_module.solve_equilibrium

    def wrapped(*args, **kwargs):
        res = original(*args, **kwargs)
        counter["n"] += res.factorizations
        return res

    return counter, original, wrapped


def run_variant(overrides: list[str], repeats: int) -> dict:
    sc = load_scenario(None, overrides)
    problem = sc.build()
    import needleplan.insertion as insertion_module

    counter, original, wrapped = count_factorizations()
    insertion_module.solve_equilibrium = wrapped
    times = []
    try:
        for _ in range(repeats):
            counter["n"] = 0
            t0 = time.perf_counter()
            res = simulate_insertion(
                problem.tissue, problem.pose, problem.law, problem.targets, problem.settings
            )
            times.append(time.perf_counter() - t0)
    finally:
        insertion_module.solve_equilibrium = original
    return {
        "overrides": overrides,
        "n_nodes": problem.tissue.mesh.n_nodes,
        "n_elements": problem.tissue.mesh.n_elements,
        "steps": len(res.steps),
        "wall_s": times,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "newton_iterations": res.newton_iterations,
        "factorizations": counter["n"],
        "error_mm": res.error_mm,
        "max_force_N": res.max_force_N,
        "targets_final": res.targets_final.tolist(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="paper")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    variants = {
        "neo-Hookean, modified Newton": [],
        "neo-Hookean, exact Newton (baseline)": ["simulation.modified_newton=false"],
        "linear elastic": ["material.model='linear'"],
    }
    rows = []
    for size in args.sizes.split(","):
        nodes = 0 if size == "paper" else int(float(size.rstrip("k")) * 1000)
        mesh = (
            ["mesh.preset=uniform", f"mesh.element_size_mm={element_size_for_nodes(nodes)}"]
            if nodes
            else ["mesh.preset=paper"]
        )
        repeats = args.repeats if size == "paper" else 1
        for name, over in variants.items():
            r = run_variant(mesh + over, repeats)
            r.update(size=size, variant=name)
            rows.append(r)
            print(
                f"{size:>6} {name:<38} median {r['median_s']:7.2f} s  "
                f"({r['n_nodes']} nodes, {r['newton_iterations']} Newton its, "
                f"{r['factorizations']} factorizations, error {r['error_mm']:.3f} mm)",
                flush=True,
            )
    base = {r["size"]: r for r in rows if r["variant"].startswith("neo-Hookean, exact")}
    lines = [
        "# Insertion benchmark",
        "",
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, `python benchmarks/"
        f"bench_insertion.py --sizes {args.sizes} --repeats {args.repeats}`, "
        f"{platform.processor() or platform.machine()}, numpy {np.__version__}",
        "",
        "Default scenario (set 5 line, 55 mm, 1 mm steps). Paper: 70 min per simulation.",
        "",
        "| mesh | variant | nodes | median s | min s | vs exact Newton | vs paper | Newton its "
        "| factorizations | error mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        b = base[r["size"]]
        diff = np.abs(np.subtract(r["targets_final"], b["targets_final"])).max()
        lines.append(
            f"| {r['size']} | {r['variant']} | {r['n_nodes']} | {r['median_s']:.2f} "
            f"| {r['min_s']:.2f} | {b['median_s'] / r['median_s']:.2f}x "
            f"| {PAPER_SECONDS / r['median_s']:.0f}x | {r['newton_iterations']} "
            f"| {r['factorizations']} | {r['error_mm']:.3f} (targets differ {diff:.1e} mm) |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "insertion.json").write_text(json.dumps(rows, indent=2))
    (args.out / "insertion.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
