"""Peak memory of whole insertions against mesh size: data for the work limits' memory model.

For uniform phantoms of about ``--nodes`` nodes, one default-model insertion (set 5, no time
series) per installed solver, each in a fresh process (``_common.run_insertions``): the peak
resident memory (VmHWM) beside what ``needleplan.workload.estimate_memory_bytes`` predicts.
``python benchmarks/bench_insertion_memory.py [--nodes 2600,5000,10000]`` ->
results/bench_insertion_memory.{json,md}
"""

from __future__ import annotations

import argparse

from _common import log, machine, run_insertions, summarize, write_results

from needleplan.mesh.phantom import element_size_for_nodes
from needleplan.workload import estimate_memory_bytes


def main() -> None:
    """Every size and solver; the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", default="2600,5000,10000")
    ap.add_argument("--solvers", default="auto,scipy")
    args = ap.parse_args()
    info = machine()
    rows = []
    for n in (int(x) for x in args.nodes.split(",")):
        h = round(element_size_for_nodes(n), 4)
        overrides = [
            "mesh.preset=uniform",
            f"mesh.element_size_mm={h}",
            "output.time_series=false",
            "limits.max_memory_GB=1000",
        ]
        for solver in args.solvers.split(","):
            log(f"~{n} nodes, {solver} ...")
            rep = summarize(run_insertions(None, overrides, solver, 1))
            est = estimate_memory_bytes(
                rep["n_nodes"], rep["n_elements"], element="nodal_volume_tet"
            )
            rows.append({**rep, "solver_name": solver, "estimate_mib": est / 2**20})
    md = [
        "# Peak memory of whole insertions",
        "",
        f"{info['date_utc']}, revision {info['revision']}, one thread; "
        f"`python benchmarks/bench_insertion_memory.py --nodes {args.nodes}`. Default model, "
        "uniform phantom, set 5, no time series; peak = VmHWM of the insertion's process.",
        "",
        "| nodes | elements | solver | wall s | peak MiB | work-limit estimate MiB "
        "| estimate / peak |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['n_nodes']} | {r['n_elements']} | {r['solver']} | {r['median_s']:.1f} | "
            f"{r['peak_rss_mib']:.0f} | {r['estimate_mib']:.0f} | "
            f"{r['estimate_mib'] / r['peak_rss_mib']:.2f} |"
        )
    write_results("bench_insertion_memory", {"machine": info, "rows": rows}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
