"""Benchmark: one band-mesh insertion (set 5) at two revisions, same interpreter, same run.

Each revision's ``src`` is exported with ``git archive`` (``HEAD`` = the working tree's
``src``) and timed in a fresh subprocess, ``--repeats`` insertions each after ``--warmup``
untimed ones, one thread; ``--rounds`` alternates the two revisions that many times (on a
machine whose speed drifts, so that both see the same drift).
``--set KEY=VALUE`` (repeatable) times another scenario instead of the band mesh, e.g.
``--set mesh.preset=paper`` for the paper's resolution. ``--mkl-threads N`` gives MKL (Pardiso)
N threads, numpy's BLAS still one (a single large insertion: Pardiso uses MKL's threads from
30 000 unknowns). Each row also gives the child's peak resident memory, the factorizations of
its last insertion and how far its final targets are from the base revision's. ``--prime``
first runs one untimed paper-resolution insertion per revision, so that numba's on-disk cache
of an exported revision is filled before a long run that has no warm-up. The insertions run
in :func:`_common.run_insertions`'s child (``simulation.linear_solver='auto'``; a
``mesh.preset`` the revision does not know is dropped).

Usage: ``python benchmarks/bench_band_revisions.py [--base 5ed34b2] [--repeats 2] [--rounds 1]
[--warmup 0] [--mkl-threads 1] [--name N] [--set ...]``. Writes ``results/<N>.json`` and
``.md`` (default ``bench_band_revisions``).
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np
from _common import ROOT, export_revision, log, machine, run_insertions, write_results

BAND = ["mesh.band={half_width_mm=10,element_size_mm=5}", "mesh.axial_element_size_mm=6.5"]

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="5ed34b2")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=0)
    parser.add_argument("--name", default="bench_band_revisions")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    parser.add_argument("--mkl-threads", type=int, default=1)
    parser.add_argument("--prime", action="store_true")
    args = parser.parse_args()
    overrides = args.overrides or BAND
    info = machine()
    sources = {
        rev: export_revision(rev) if rev != "HEAD" else ROOT / "src" for rev in (args.base, "HEAD")
    }
    rows = {rev: {"revision": rev, "walls": []} for rev in sources}
    if args.prime:
        for rev, src in sources.items():
            log(f"priming {rev}: one paper-resolution insertion")
            run_insertions(src, ["mesh.preset=paper"], "auto", 1)
    for k in range(max(1, args.rounds)):
        for rev, src in sources.items():
            log(f"round {k + 1}, {rev}: {src}")
            out = run_insertions(
                src, overrides, "auto", args.repeats, args.warmup, mkl_threads=args.mkl_threads
            )
            last = out["runs"][-1]
            rows[rev]["walls"] += [r["wall_s"] for r in out["runs"]]
            peak = max(rows[rev].get("peak_rss_mib", 0.0), out["peak_rss_mib"])
            rows[rev].update(error_mm=out["error_mm"], newton=last["newton_iterations"],
                             peak_rss_mib=peak, factorizations=last["factorizations"],
                             targets=out["targets_final"])
    base_targets = np.asarray(rows[args.base]["targets"])
    for r in rows.values():
        t = np.asarray(r["targets"])
        r["targets_vs_base_mm"] = (
            float(np.abs(t - base_targets).max()) if t.shape == base_targets.shape else None
        )
    lines = [
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs (load "
        f"{info['load_avg_1min']:.1f} at start), one thread ({args.mkl_threads} for MKL); "
        f"`python benchmarks/bench_band_revisions.py --base {args.base} --repeats "
        f"{args.repeats} --rounds {args.rounds} --warmup {args.warmup} --mkl-threads "
        f"{args.mkl_threads}{' --prime' if args.prime else ''} --name {args.name}"
        + "".join(f" --set '{o}'" for o in args.overrides)
        + f"` ({sys.executable}); scenario overrides {overrides}",
        "",
        "| revision | insertion s (each run, rounds alternate) | median s | min s | Newton its "
        "| factorizations | peak MiB | error mm | targets vs base mm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows.values():
        walls = ", ".join(f"{w:.2f}" for w in r["walls"])
        lines.append(
            f"| {r['revision']} | {walls} | {statistics.median(r['walls']):.3f} | "
            f"{min(r['walls']):.3f} | {r['newton']} | {r['factorizations']} | "
            f"{r['peak_rss_mib']:.0f} | {r['error_mm']:.6f} | "
            + ("-" if r["targets_vs_base_mm"] is None else f"{r['targets_vs_base_mm']:.1e}")
            + " |"
        )
    base, head = (statistics.median(rows[rev]["walls"]) for rev in sources)
    lines += ["", f"median ratio {args.base} / HEAD: {base / head:.2f}x"]
    write_results(args.name, {"machine": info, "rows": list(rows.values())}, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
