"""Workload: one insertion on a ~50k-node phantom (goal <= 5 min, <= 4 GiB).

Long: run it in the background. Each variant has a time limit (``--timeout-s``, default
2400 s; the baseline ``--baseline-timeout-s``, default 600 s: SuperLU did not factor one
146k-dof tangent in 300 s); a run that hits it reports the steps it finished. By default only
the current default model runs (``--models default``; the paper's nodal model did 13 of its 55
steps in 2700 s on 16 December): ``--models paper,default`` for both.
``python benchmarks/bench_insertion_50k.py`` -> results/bench_insertion_50k.{json,md}
"""

from _common import insertion_benchmark

from needleplan.mesh.phantom import element_size_for_nodes

if __name__ == "__main__":
    h = round(element_size_for_nodes(50000), 4)
    insertion_benchmark(
        "bench_insertion_50k",
        "Insertion on a ~50k-node phantom",
        # the time series is not written by the benchmark; without it the memory estimate
        # does not count kept frames
        ["mesh.preset=uniform", f"mesh.element_size_mm={h}", "output.time_series=false"],
        repeats=1,
        warmup=0,
        timeout_s=2400.0,
        baseline_timeout_s=600.0,
        models="default",
    )
