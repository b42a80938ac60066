"""Benchmark: the default insertion of issue 7 (embedded contact) beside the old default.

Both timed in the same run (set 5, the scenario's un-optimized pose, step 1 mm), so their
ratio is comparable on a noisy machine:

- ``paper's model``: the paper's nodal contact with node-to-tip relocation, plain linear tets,
  at the paper's resolution (``interaction.model = "nodal"``, ``material.element =
  "linear_tet"``, ``mesh.preset = "paper"``: 653 nodes); the default before issue 7;
- ``previous default``: embedded contact and nodal-volume tets at the paper's resolution
  (``mesh.preset = "paper"``), the default until the band mesh;
- ``new default``: whatever the embedded default scenario is now (the band mesh);
- optional extra variants given with ``--variant NAME:override;override``.

Usage: ``python benchmarks/bench_default_insertion.py [--repeats 3] [--out benchmarks/results]
[--name default_insertion]``. Writes ``NAME.json`` and ``NAME.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import tracemalloc
from pathlib import Path

from needleplan.insertion import simulate_insertion
from needleplan.scenario import load_scenario

OLD = ['interaction.model="nodal"', 'material.element="linear_tet"', "mesh.preset=paper"]
PREVIOUS = ["mesh.preset=paper"]


def time_variant(overrides: list[str], repeats: int) -> dict:
    """Median/min/max wall time of the insertion, peak Python heap and solver counts."""
    problem = load_scenario(None, overrides).build()
    times, result = [], None
    for k in range(repeats):
        if k == 0:
            tracemalloc.start()
        t = time.perf_counter()
        result = simulate_insertion(
            problem.tissue, problem.pose, problem.law, problem.targets, problem.settings
        )
        times.append(time.perf_counter() - t)
        if k == 0:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    assert result is not None
    return {
        "overrides": overrides,
        "nodes": problem.tissue.mesh.n_nodes,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "peak_python_heap_MB": peak / 2**20,
        "newton_iterations": result.newton_iterations,
        "error_mm": result.error_mm,
        "final_force_N": result.steps[-1].axial_force_N,
    }


def main() -> None:
    """Run the benchmark and write its table."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--name", default="default_insertion")
    args = ap.parse_args()
    variants = {
        "old default (nodal, linear tets)": OLD,
        "previous default (embedded, 653 nodes)": PREVIOUS,
        "new default": [],
    }
    for spec in args.variant:
        name, _, ov = spec.partition(":")
        variants[name] = [o for o in ov.split(";") if o]
    rows = {name: time_variant(ov, args.repeats) for name, ov in variants.items()}
    base = rows["old default (nodal, linear tets)"]["median_s"]
    args.out.mkdir(parents=True, exist_ok=True)
    data = {"machine": platform.platform(), "repeats": args.repeats, "rows": rows}
    (args.out / f"{args.name}.json").write_text(json.dumps(data, indent=2))
    lines = [
        "| variant | nodes | median s | min s | max s | ratio to old | Newton its | "
        "peak heap MB | error mm | force N |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['nodes']} | {r['median_s']:.2f} | {r['min_s']:.2f} | "
            f"{r['max_s']:.2f} | {r['median_s'] / base:.2f} | {r['newton_iterations']} | "
            f"{r['peak_python_heap_MB']:.0f} | {r['error_mm']:.3f} | {r['final_force_N']:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    variants = "".join(f" --variant '{v}'" for v in args.variant)
    (args.out / f"{args.name}.md").write_text(
        "# Default insertion: new (issue 7) beside old\n\n"
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"`python benchmarks/bench_default_insertion.py --repeats {args.repeats}{variants} "
        f"--name {args.name}`, {platform.platform()}\n\n" + text
    )
    print(text)


if __name__ == "__main__":
    main()
