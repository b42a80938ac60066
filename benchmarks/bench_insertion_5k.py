"""Workload: one insertion on a ~5k-node uniform phantom (goal <= 20 s).

``python benchmarks/bench_insertion_5k.py [--repeats 2]`` -> results/bench_insertion_5k.{json,md}
"""

from _common import insertion_benchmark

from needleplan.mesh.phantom import element_size_for_nodes

if __name__ == "__main__":
    h = round(element_size_for_nodes(5000), 4)
    insertion_benchmark(
        "bench_insertion_5k",
        "Insertion on a ~5k-node phantom",
        ["mesh.preset=uniform", f"mesh.element_size_mm={h}"],
        repeats=2,
        warmup=0,
        baseline_repeats=1,
    )
