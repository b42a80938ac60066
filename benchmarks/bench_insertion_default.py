"""Workload: one insertion of the current default scenario, whatever its mesh (goal <= 5 s).

``python benchmarks/bench_insertion_default.py`` -> results/bench_insertion_default.{json,md}
"""

from _common import insertion_benchmark

if __name__ == "__main__":
    insertion_benchmark(
        "bench_insertion_default", "Insertion of the default scenario", [], repeats=3, warmup=1
    )
