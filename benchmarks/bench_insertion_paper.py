"""Workload: one insertion at the paper's resolution (653 nodes; goal <= 0.5 s).

``python benchmarks/bench_insertion_paper.py [--repeats 5]`` -> results/insertion_paper.{json,md}
"""

from _common import insertion_benchmark

if __name__ == "__main__":
    insertion_benchmark(
        "bench_insertion_paper",
        "Insertion at the paper's resolution (653 nodes)",
        ["mesh.preset=paper"],
        repeats=5,
        warmup=1,
    )
