"""Peak memory of whole insertions against mesh size: data for the work limits' memory model.

For uniform phantoms of about ``--nodes`` nodes, one insertion (set 5, no time series) per
model (``--models``, :data:`_common.MODELS`) and solver, each in a fresh process
(``_common.run_insertions``): the peak resident memory (VmHWM) beside what
``needleplan.workload.estimate_memory_bytes`` predicts for that solver.
``python benchmarks/bench_insertion_memory.py [--nodes 2600,5000,10000] [--models default]
[--name NAME]`` -> results/NAME.{json,md} (default ``bench_insertion_memory``).
``--rescore FILE ...`` measures nothing: it scores the rows stored in earlier results (this
script's, ``bench_insertion_50k.json``) with today's estimate.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _common import MODELS, log, machine, run_insertions, summarize, write_results

from needleplan.mesh.phantom import element_size_for_nodes
from needleplan.workload import estimate_memory_bytes

ELEMENT = {"paper": "linear_tet", "default": "nodal_volume_tet"}


def main() -> None:
    """Every size and solver; the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", default="2600,5000,10000")
    ap.add_argument("--solvers", default="auto,scipy")
    ap.add_argument("--models", default="default")
    ap.add_argument("--name", default="bench_insertion_memory")
    ap.add_argument("--rescore", nargs="+", type=Path, default=[])
    args = ap.parse_args()
    info = machine()
    rows = []
    sizes = [] if args.rescore else [int(x) for x in args.nodes.split(",")]
    for path in args.rescore:
        stored = json.loads(path.read_text())
        for r in stored["rows"]:
            est = estimate_memory_bytes(
                r["n_nodes"], r["n_elements"], element=ELEMENT[r["model"]], solver=r["solver_name"]
            )
            rows.append({**r, "estimate_mib": est / 2**20, "measured": stored["machine"]})
    for n in sizes:
        h = round(element_size_for_nodes(n), 4)
        overrides = [
            "mesh.preset=uniform",
            f"mesh.element_size_mm={h}",
            "output.time_series=false",
            "limits.max_memory_GB=1000",
        ]
        for model in args.models.split(","):
            model_overrides = MODELS[model][1]
            element = ELEMENT[model]
            for solver in args.solvers.split(","):
                log(f"~{n} nodes, {model} model, {solver} ...")
                rep = summarize(run_insertions(None, [*overrides, *model_overrides], solver, 1))
                est = estimate_memory_bytes(
                    rep["n_nodes"], rep["n_elements"], element=element, solver=solver
                )
                rows.append(
                    {**rep, "model": model, "solver_name": solver, "estimate_mib": est / 2**20}
                )
    if args.rescore:
        when = sorted({f"{r['measured']['date_utc']} ({r['measured']['revision']})" for r in rows})
        command = (
            f"`python benchmarks/bench_insertion_memory.py --rescore "
            f"{' '.join(str(p) for p in args.rescore)} --name {args.name}`: rows measured "
            f"{', '.join(when)}, scored {info['date_utc']} at revision {info['revision']}"
        )
    else:
        command = (
            f"{info['date_utc']}, revision {info['revision']}, one thread; "
            f"`python benchmarks/bench_insertion_memory.py --nodes {args.nodes} --models "
            f"{args.models} --solvers {args.solvers}`"
        )
    md = [
        "# Peak memory of whole insertions",
        "",
        f"{command}. Uniform phantom, set 5, no time series; peak = VmHWM of the "
        "insertion's process; estimate = the work limits' (`needleplan.workload`) for that "
        "element and solver.",
        "",
        "| nodes | elements | model | solver | wall s | peak MiB | work-limit estimate MiB "
        "| estimate / peak |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['n_nodes']} | {r['n_elements']} | {r['model']} | {r['solver']} | "
            f"{r['median_s']:.1f} | "
            f"{r['peak_rss_mib']:.0f} | {r['estimate_mib']:.0f} | "
            f"{r['estimate_mib'] / r['peak_rss_mib']:.2f} |"
        )
    write_results(args.name, {"machine": info, "rows": rows}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
