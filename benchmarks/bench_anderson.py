"""Benchmark: one Anderson mixing step, numpy against the compiled step, same run.

A linear fixed-point map ``g(x) = M^-1 (b - A x)`` with diagonal ``A`` and ``M`` (so that the
map itself costs little), ``--steps`` steps of depth-5 mixing from zero, best of ``--repeats``
per size and implementation (numba must be installed). Usage:
``python benchmarks/bench_anderson.py [--sizes 1710,7800,45000] [--steps 30] [--repeats 7]``;
writes ``results/bench_anderson.{json,md}``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import machine, write_results
from threadpoolctl import threadpool_limits

from needleplan.fem.acceleration import AndersonMixing


def _per_step(n: int, compiled: bool, steps: int, repeats: int) -> float:
    rng = np.random.default_rng(0)
    a = rng.uniform(1.0, 2.0, n)
    m = a * rng.uniform(0.5, 1.5, n)
    b = rng.normal(size=n)
    best = np.inf
    for _ in range(repeats):
        mixing = AndersonMixing(5, compiled=compiled)
        x = np.zeros(n)
        t = time.perf_counter()
        for _ in range(steps):
            x = x + mixing.step(x, (b - a * x) / m)
        best = min(best, (time.perf_counter() - t) / steps)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="1710,7800,45000")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    rows = []
    with threadpool_limits(limits=1):
        _per_step(100, True, 3, 1)  # load the compiled step (numba's cache) before timing
        for n in sizes:
            plain = _per_step(n, False, args.steps, args.repeats)
            fast = _per_step(n, True, args.steps, args.repeats)
            rows.append({"unknowns": n, "numpy_us": 1e6 * plain, "compiled_us": 1e6 * fast})
    info = machine()
    md = [
        "# Anderson mixing step: numpy against compiled",
        "",
        f"{info['date_utc']}, revision {info['revision']}, one thread; "
        f"`python benchmarks/bench_anderson.py --sizes {args.sizes} --steps {args.steps} "
        f"--repeats {args.repeats}`. Per step, including the map (a few us), best of "
        f"{args.repeats}.",
        "",
        "| unknowns | numpy us | compiled us | x |",
        "|---|---|---|---|",
    ]
    md += [
        f"| {r['unknowns']} | {r['numpy_us']:.1f} | {r['compiled_us']:.1f} | "
        f"{r['numpy_us'] / r['compiled_us']:.2f}x |"
        for r in rows
    ]
    write_results("bench_anderson", {"machine": info, "rows": rows}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
