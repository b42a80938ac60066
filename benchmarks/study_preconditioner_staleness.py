"""Study: what makes the kept factorization a stale preconditioner, the contact or the tissue?

Runs the default insertion twice (one thread, same process kind, ``[fast]`` or plain):

- ``as is``: GMRES preconditioned with the kept factorization (Newton-Krylov as shipped);
- ``contact tracked exactly``: before every GMRES solve whose contact springs differ from those
  in the kept factorization, the preconditioner is refactored from the *old* tissue tangent
  plus the *current* springs, which is what an exact low-rank (Woodbury) update of the factor
  for the springs would give; these extra factorizations are not counted as such.

If the springs made the factor stale, the second run would need far fewer GMRES iterations.
Counts and wall times (the second run's include its extra factorizations, so only the counts
mean something) go to ``results/study_preconditioner_staleness.{json,md}``.

``python benchmarks/study_preconditioner_staleness.py [--set key=value ...]``
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from _common import log, machine, write_results
from threadpoolctl import threadpool_limits

import needleplan
import needleplan.fem.newton as newton
from needleplan.fem.condensed import attach_parts, condensed_parts, is_summed
from needleplan.scenario import load_scenario


def run(overrides: list[str], track_contact: bool) -> dict[str, Any]:
    """One insertion; GMRES iterations, solves, true refactorizations."""
    kept: dict[int, tuple[Any, Any]] = {}  # id(factorization) -> (tangent factored, springs)
    stats = {"gmres_iterations": 0, "gmres_solves": 0, "refactorizations": 0, "tracked": 0}
    refactor = newton._Increment.refactor
    krylov_step = newton._Increment._krylov_step

    def counted_refactor(self, u, K, single=False):
        K = refactor(self, u, K, single)
        kept[id(self.fact)] = (K, self.asm.A.copy())
        stats["refactorizations"] += 1
        return K

    def tracked_step(self, K, r_f, gap, relative_tol):
        if track_contact and self.fact is not None and id(self.fact) in kept:
            K_f, A_f = kept[id(self.fact)]
            dA = self.asm.A - A_f
            if abs(dA).sum() > 0:  # the springs changed: old tissue tangent + new springs
                parts = condensed_parts(K_f)
                K_new = (K_f + dA).tocsr()
                if parts is not None:
                    attach_parts(K_new, parts.plus(dA), summed=is_summed(K_f))
                single = getattr(self.fact.solve, "single", False)
                refactor(self, None, K_new, single)
                self.factorizations -= 1
                kept[id(self.fact)] = (K_new, self.asm.A.copy())
                stats["tracked"] += 1
        before = self.krylov_iterations
        out = krylov_step(self, K, r_f, gap, relative_tol)
        stats["gmres_iterations"] += self.krylov_iterations - before
        stats["gmres_solves"] += 1
        return out

    newton._Increment.refactor = counted_refactor
    newton._Increment._krylov_step = tracked_step
    try:
        with threadpool_limits(limits=1):
            t0 = time.perf_counter()
            # GMRES only on large systems by default since 17 December 2026
            sc = load_scenario(None, ["simulation.krylov_min_dofs=0", *overrides])
            res, _ = needleplan.simulate(sc)
            wall = time.perf_counter() - t0
    finally:
        newton._Increment.refactor = refactor
        newton._Increment._krylov_step = krylov_step
    return {
        **stats,
        "wall_s": wall,
        "newton_iterations": res.newton_iterations,
        "error_mm": res.error_mm,
    }


def main() -> None:
    """Both runs, then the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args()
    info = machine()
    rows = {}
    for label, track in (("as is", False), ("contact tracked exactly", True)):
        log(f"{label} ...")
        rows[label] = run(args.overrides, track)
    md = [
        "# What makes the kept factorization stale",
        "",
        f"{info['date_utc']}, revision {info['revision']}, one thread; "
        f"`python benchmarks/study_preconditioner_staleness.py "
        f"{' '.join('--set ' + o for o in args.overrides)}`",
        "",
        "| preconditioner | GMRES iterations | GMRES solves | per solve | refactorizations "
        "| spring updates | Newton its | error mm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, r in rows.items():
        md.append(
            f"| {label} | {r['gmres_iterations']} | {r['gmres_solves']} | "
            f"{r['gmres_iterations'] / max(r['gmres_solves'], 1):.1f} | "
            f"{r['refactorizations']} | {r['tracked']} | {r['newton_iterations']} | "
            f"{r['error_mm']:.6f} |"
        )
    write_results(
        "study_preconditioner_staleness",
        {"machine": info, "overrides": args.overrides, "rows": rows},
        md,
    )
    print("\n".join(md))


if __name__ == "__main__":
    main()
