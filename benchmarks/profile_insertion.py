"""Profile one insertion of the default scenario (cProfile), optionally on a finer mesh.

``python benchmarks/profile_insertion.py [--set mesh.preset=paper] [--out FILE]``
prints the top functions by own time and by cumulative time, after one warm-up run, and (with
Pardiso) how many factorizations of the profiled insertion needed a symbolic analysis.

With Pardiso it first times ``--repeats`` insertions without the profiler, with only
Pardiso's calls timed (``_Handle.call``: analyses and factorizations, solves), and prints the
share of the wall time spent outside factorizations and solves (the issue's goal: <= 30 %),
the median of the runs: cProfile's own cost per Python call inflates that share.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

import needleplan
from needleplan.fem.linsolve import AutoSolver, get_linear_solver
from needleplan.fem.pardiso import PardisoSolver
from needleplan.scenario import load_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    parser.add_argument("--no-warmup", action="store_true")
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--repeats", type=int, default=5, help="timed runs for the share")
    args = parser.parse_args()
    sc = load_scenario(None, args.overrides)
    solver = get_linear_solver(sc.simulation.linear_solver)
    solver = solver.chosen() if isinstance(solver, AutoSolver) else solver
    share = ""
    with threadpool_limits(limits=1):
        if not args.no_warmup:
            needleplan.simulate(sc)
        if isinstance(solver, PardisoSolver) and args.repeats > 0:
            share = _outside_share(sc, args.repeats)
        counts = [getattr(solver, k, 0) for k in ("factorizations", "analyses")]
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        res, _ = needleplan.simulate(sc)
        prof.disable()
        wall = time.perf_counter() - t0
    buf = io.StringIO()
    buf.write(share)
    buf.write(
        f"overrides {args.overrides}: {wall:.2f} s under cProfile, "
        f"{res.newton_iterations} Newton iterations\n"
    )
    if isinstance(solver, PardisoSolver):
        fz, an = solver.factorizations - counts[0], solver.analyses - counts[1]
        buf.write(f"{solver!r}: {fz} factorizations, {an} of them with a symbolic analysis\n")
    st = pstats.Stats(prof, stream=buf)
    st.sort_stats("tottime").print_stats(args.top)
    st.sort_stats("cumulative").print_stats(args.top)
    text = buf.getvalue()
    if args.out:
        args.out.write_text(text)
    print(text)


def _outside_share(sc, repeats: int) -> str:
    """Wall time, Pardiso's time and the share outside factorizations and solves (median run).

    Also splits that run: factorizations (analysis, numeric phase, releases), one-column
    solves, solves of several columns (the Woodbury corrections' new springs) with their
    column count, and the compiled element kernels (their Python wrappers timed).
    """
    from needleplan.fem import compiled, pardiso

    keys = ("factor", "solve", "columns", "kernels")
    spent = dict.fromkeys(keys, 0.0)
    count = {"factor": 0, "solve": 0, "columns": 0, "column_calls": 0}
    call = pardiso._Handle.call

    def timed(self, phase, matrix, b=None):
        t = time.perf_counter()
        try:
            return call(self, phase, matrix, b)
        finally:
            dt = time.perf_counter() - t
            if phase != 33:
                spent["factor"] += dt
                count["factor"] += phase == 22
            elif b is not None and b.ndim == 2 and b.shape[1] > 1:
                spent["columns"] += dt
                count["columns"] += b.shape[1]
                count["column_calls"] += 1
            else:
                spent["solve"] += dt
                count["solve"] += 1

    kernels = compiled.PressureKernels
    wrapped = {n: getattr(kernels, n) for n in
               ("element_terms", "theta", "averaged_pressure", "corner_rows")}

    def timer(fn):
        def run(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent["kernels"] += time.perf_counter() - t
        return run

    rows = []
    pardiso._Handle.call = timed
    for n, fn in wrapped.items():
        setattr(kernels, n, timer(fn))
    try:
        for _ in range(repeats):
            spent.update(dict.fromkeys(keys, 0.0))
            count.update(dict.fromkeys(count, 0))
            t0 = time.perf_counter()
            needleplan.simulate(sc)
            wall = time.perf_counter() - t0
            rows.append((wall, dict(spent), dict(count)))
    finally:
        pardiso._Handle.call = call
        for n, fn in wrapped.items():
            setattr(kernels, n, fn)

    def la(r):
        return r[1]["factor"] + r[1]["solve"] + r[1]["columns"]

    rows.sort(key=lambda r: (r[0] - la(r)) / r[0])
    mid = rows[len(rows) // 2]
    wall, sp, ct = mid
    out = 1.0 - la(mid) / wall
    each = ", ".join(f"{100 * (1 - la(r) / r[0]):.1f}" for r in rows)
    rest = wall - la(mid) - sp["kernels"]
    return (
        f"without the profiler ({repeats} runs, Pardiso's calls timed): median share outside "
        f"factorizations and solves {100 * out:.1f} % (runs: {each} %); that run: {wall:.3f} s, "
        f"factorizations {sp['factor']:.3f} s, solves {sp['solve'] + sp['columns']:.3f} s\n"
        f"that run by part: factorizations {sp['factor']:.3f} s ({ct['factor']} numeric), "
        f"one-column solves {sp['solve']:.3f} s ({ct['solve']}), "
        f"several-column solves {sp['columns']:.3f} s ({ct['column_calls']} calls, "
        f"{ct['columns']} columns), element kernels {sp['kernels']:.3f} s, "
        f"the rest (Python of the steps and Newton iterations) {rest:.3f} s "
        f"({100 * rest / wall:.1f} %)\n"
    )


if __name__ == "__main__":
    main()
