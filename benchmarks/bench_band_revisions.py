"""Benchmark: one band-mesh insertion (set 5) at two revisions, same interpreter, same run.

Each revision's ``src`` is exported with ``git archive`` (``HEAD`` = the working tree's
``src``) and timed in a fresh subprocess, ``--repeats`` insertions each after ``--warmup``
untimed ones, one thread; ``--rounds`` alternates the two revisions that many times (on a
machine whose speed drifts, so that both see the same drift).
``--set KEY=VALUE`` (repeatable) times another scenario instead of the band mesh, e.g.
``--set mesh.preset=paper`` for the paper's resolution.

Usage: ``python benchmarks/bench_band_revisions.py [--base 5ed34b2] [--repeats 2] [--rounds 1]
[--warmup 0] [--name N] [--set ...]``. Writes ``results/<N>.json`` and ``.md`` (default
``bench_band_revisions``).
"""

from __future__ import annotations

import argparse
import statistics
import sys

from _common import ROOT, export_revision, log, machine, run_json_child, write_results

BAND = ["mesh.band={half_width_mm=10,element_size_mm=5}", "mesh.axial_element_size_mm=6.5"]

_CHILD = r"""
import json, sys, time
from needleplan.api import simulate
from needleplan.scenario import load_scenario
spec = json.loads(sys.argv[1])
sc = load_scenario(None, spec["overrides"])
for _ in range(spec.get("warmup", 0)):
    simulate(sc)
walls = []
for _ in range(spec["repeats"]):
    t = time.perf_counter()
    res, _ = simulate(sc)
    walls.append(time.perf_counter() - t)
print(json.dumps({"walls": walls, "error_mm": res.error_mm,
                  "newton": sum(s.newton_iterations for s in res.steps)}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="5ed34b2")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=0)
    parser.add_argument("--name", default="bench_band_revisions")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    args = parser.parse_args()
    overrides = args.overrides or BAND
    info = machine()
    sources = {
        rev: export_revision(rev) if rev != "HEAD" else ROOT / "src" for rev in (args.base, "HEAD")
    }
    rows = {rev: {"revision": rev, "walls": []} for rev in sources}
    spec = {"overrides": overrides, "repeats": args.repeats, "warmup": args.warmup}
    for k in range(max(1, args.rounds)):
        for rev, src in sources.items():
            log(f"round {k + 1}, {rev}: {src}")
            out = run_json_child(_CHILD, spec, src)
            rows[rev]["walls"] += out["walls"]
            rows[rev].update(error_mm=out["error_mm"], newton=out["newton"])
    lines = [
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs (load "
        f"{info['load_avg_1min']:.1f} at start), one thread; `python "
        f"benchmarks/bench_band_revisions.py --base {args.base} --repeats {args.repeats} "
        f"--rounds {args.rounds} --warmup {args.warmup} --name {args.name}"
        + "".join(f" --set '{o}'" for o in args.overrides)
        + f"` ({sys.executable}); scenario overrides {overrides}",
        "",
        "| revision | insertion s (each run, rounds alternate) | median s | min s | Newton its "
        "| error mm |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows.values():
        walls = ", ".join(f"{w:.2f}" for w in r["walls"])
        lines.append(
            f"| {r['revision']} | {walls} | {statistics.median(r['walls']):.3f} | "
            f"{min(r['walls']):.3f} | {r['newton']} | {r['error_mm']:.6f} |"
        )
    base, head = (statistics.median(rows[rev]["walls"]) for rev in sources)
    lines += ["", f"median ratio {args.base} / HEAD: {base / head:.2f}x"]
    write_results(args.name, {"machine": info, "rows": list(rows.values())}, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
