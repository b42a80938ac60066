"""Benchmark: one band-mesh insertion (set 5) at two revisions, same interpreter, same run.

Each revision's ``src`` is exported with ``git archive`` (``HEAD`` = the working tree's
``src``) and timed in a fresh subprocess, ``--repeats`` insertions each, one thread.
``--set KEY=VALUE`` (repeatable) times another scenario instead of the band mesh, e.g.
``--set mesh.preset=paper`` for the paper's resolution.

Usage: ``python benchmarks/bench_band_revisions.py [--base 5ed34b2] [--repeats 2] [--name N]
[--set ...]``. Writes ``results/<N>.json`` and ``.md`` (default ``bench_band_revisions``).
"""

from __future__ import annotations

import argparse
import sys

from _common import ROOT, export_revision, log, machine, run_json_child, write_results

BAND = ["mesh.band={half_width_mm=10,element_size_mm=5}", "mesh.axial_element_size_mm=6.5"]

_CHILD = r"""
import json, sys, time
from needleplan.api import simulate
from needleplan.scenario import load_scenario
spec = json.loads(sys.argv[1])
sc = load_scenario(None, spec["overrides"])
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
    parser.add_argument("--name", default="bench_band_revisions")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    args = parser.parse_args()
    overrides = args.overrides or BAND
    info = machine()
    rows = []
    for rev in (args.base, "HEAD"):
        src = export_revision(rev) if rev != "HEAD" else ROOT / "src"
        log(f"{rev}: {src}")
        spec = {"overrides": overrides, "repeats": args.repeats}
        rows.append({"revision": rev, **run_json_child(_CHILD, spec, src)})
    lines = [
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs (load "
        f"{info['load_avg_1min']:.1f} at start), one thread; `python "
        f"benchmarks/bench_band_revisions.py --base {args.base} --repeats {args.repeats} "
        f"--name {args.name}"
        + "".join(f" --set '{o}'" for o in args.overrides)
        + f"` ({sys.executable}); scenario overrides {overrides}",
        "",
        "| revision | insertion s (each run) | Newton its | error mm |",
        "|---|---|---|---|",
    ]
    for r in rows:
        walls = ", ".join(f"{w:.1f}" for w in r["walls"])
        lines.append(f"| {r['revision']} | {walls} | {r['newton']} | {r['error_mm']:.6f} |")
    write_results(args.name, {"machine": info, "rows": rows}, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
