"""Profile one insertion of the default scenario (cProfile), optionally on a finer mesh.

``python benchmarks/profile_insertion.py [--set mesh.preset=paper] [--out FILE]``
prints the top functions by own time and by cumulative time, after one warm-up run, and (with
Pardiso) how many factorizations of the profiled insertion needed a symbolic analysis.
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
    args = parser.parse_args()
    sc = load_scenario(None, args.overrides)
    solver = get_linear_solver(sc.simulation.linear_solver)
    solver = solver.chosen() if isinstance(solver, AutoSolver) else solver
    with threadpool_limits(limits=1):
        if not args.no_warmup:
            needleplan.simulate(sc)
        counts = [getattr(solver, k, 0) for k in ("factorizations", "analyses")]
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        res, _ = needleplan.simulate(sc)
        prof.disable()
        wall = time.perf_counter() - t0
    buf = io.StringIO()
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


if __name__ == "__main__":
    main()
