"""Benchmark: the example implant (examples/implant_prostate.toml) with 1 and 2 Dask workers.

Each run starts from an empty task directory on an embedded LocalCluster (one thread per
worker); the speed-up is the ratio of the two wall times measured in the same invocation. The
two runs must give identical implant.json data (checked). The outputs of the last run (figures,
report) can be copied into a folder for the docs with ``--figures DIR``.

Usage: ``python benchmarks/bench_implant.py [--workers 1,2] [--out DIR] [--figures DIR]``;
writes ``implant.json`` and ``implant.md`` into ``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from needleplan.implant import load_plan, run_implant
from needleplan.output.implant_report import write_implant_outputs

ROOT = Path(__file__).resolve().parents[1]
PLAN = ROOT / "examples" / "implant_prostate.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--plan", type=Path, default=PLAN)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--figures", type=Path, default=None)
    args = ap.parse_args()
    plan = load_plan(args.plan)
    counts = [int(w) for w in args.workers.split(",")]
    runs, reference = [], None
    for n in counts:
        with tempfile.TemporaryDirectory(prefix="bench-implant-") as tmp:
            t0 = time.perf_counter()
            data, dose = run_implant(plan, tmp, workers=n)
            wall = time.perf_counter() - t0
            if reference is None:
                reference = json.dumps(data, sort_keys=True)
            same = json.dumps(data, sort_keys=True) == reference
            runs.append({"workers": n, "wall_time_s": wall, "identical_results": same})
            print(f"{n} worker(s): {wall:.1f} s, identical results: {same}", flush=True)
            if args.figures is not None and n == counts[-1]:
                write_implant_outputs(data, dose, Path(tmp))
                args.figures.mkdir(parents=True, exist_ok=True)
                for name in ("implant.json", "dvh.png", "template_errors.png", "report.md"):
                    shutil.copy(Path(tmp) / name, args.figures / name)
    base = runs[0]["wall_time_s"]
    for r in runs:
        r["speedup"] = base / r["wall_time_s"]
    result = {
        "plan": str(args.plan.relative_to(ROOT))
        if args.plan.is_relative_to(ROOT)
        else str(args.plan),
        "needles": len(plan.needles),
        "tasks": 2 * len(plan.needles),
        "simulations": data["simulations"],
        "runs": runs,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "implant.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        "# Example implant on Dask: 1 and 2 workers",
        "",
        f"`python benchmarks/bench_implant.py` on {result['plan']}: {result['needles']} needles, "
        f"{result['tasks']} tasks ({sum(result['simulations'].values())} insertion simulations), "
        "embedded LocalCluster, one thread per worker, empty task directory per run.",
        "",
        "| workers | wall time s | speed-up | identical results |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {r['workers']} | {r['wall_time_s']:.1f} | {r['speedup']:.2f} "
        f"| {r['identical_results']} |"
        for r in runs
    ]
    lines += [
        "",
        f"Machine: {result['machine']['platform']}, {result['machine']['cpus']} CPUs "
        "(shared with other jobs: timings are noisy).",
    ]
    (args.out / "implant.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
