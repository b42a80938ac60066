"""Workload: ``needleplan reproduce`` with all its default tasks, 2 workers (goal <= 60 s).

Runs the command in a fresh process for the baseline (pre-issue source tree first on
``PYTHONPATH``) and the current tree, ``--repeats`` times each (default 1: it takes minutes).
Peak memory is the largest process of the run (the parent or one worker).
``python benchmarks/bench_reproduce.py [--repeats 1] [--no-baseline | --baseline-rev REV]
[--name NAME]`` -> results/NAME.{json,md} (NAME: bench_reproduce)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import (
    BASELINE_REV,
    PAPER_MODEL,
    child_env,
    export_revision,
    log,
    machine,
    write_results,
)


def run_once(src: Path | None, workers: int, threads: int, extra: list[str]) -> dict:
    out = Path(tempfile.mkdtemp(prefix="bench-reproduce-")) / "out"
    cmd = [sys.executable, "-m", "needleplan", "reproduce", "--out", str(out), "--quiet",
           "--workers", str(workers), *extra]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=child_env(src, threads), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode() if proc.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"reproduce failed:\n{err[-2000:]}")
    data = json.loads((out / "reproduce.json").read_text())
    shutil.rmtree(out.parent, ignore_errors=True)
    sims = sum(len(s["history"]) for s in data["sets"])
    tasks = task_times(data)
    busy = sum(t["wall_s"] for t in tasks)
    # the command's time outside run_reproduction: start-up, the report (figures), staging
    in_run = data.get("wall_time_s")
    return {"wall_s": wall, "peak_rss_mib": usage.ru_maxrss / 1024.0, "run_s": in_run,
            "outside_run_s": None if in_run is None else wall - float(in_run),
            "last_errors_mm": [s["last_error_mm"] for s in data["sets"]],
            "linefit_simulations": sims, "tasks": tasks, "task_time_s": busy,
            # the workers' share of the run spent in tasks (1: no idle worker, no overhead)
            "parallel_efficiency": busy / (workers * wall) if wall > 0 else None}


def task_times(data: dict) -> list[dict]:
    """Every method's and set's wall time (s) and simulation count from a reproduce.json.

    The paper's rule runs in its set's linefit task: its time and simulations are its own.
    """
    out = []
    groups = [(k, v) for k, v in data.items() if isinstance(v, list)]
    second = data.get("paper_resolution")
    if isinstance(second, dict):
        groups += [(f"paper_resolution.{k}", v) for k, v in second.items() if isinstance(v, list)]
    for group, entries in groups:
        for e in entries:
            if not (isinstance(e, dict) and "wall_time_s" in e):
                continue
            n = e.get("n_simulations") or len(e.get("history", []) or [])
            rob = e.get("robustness")
            if isinstance(rob, dict):
                n += len(rob.get("perturbations") or [])
            n -= e.get("shared_simulations", 0)  # poses its task had simulated for another method
            out.append({"group": group, "set": e.get("set"), "wall_s": e["wall_time_s"],
                        "simulations": n})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--baseline-rev", default=None,
                        help="compare with this git revision's current command (same tasks, "
                             "same arguments) instead of the issue's baseline " + BASELINE_REV)
    parser.add_argument("--name", default="bench_reproduce", help="results file stem")
    parser.add_argument("--cases", default="defaults,same-work",
                        help="current runs: 'defaults' (every default task of today's "
                             "command), 'same-work' (the baseline's tasks and model), "
                             "'no-nelder-mead' (the default tasks without the Nelder-Mead "
                             "comparison, --baseline-sets '')")
    args = parser.parse_args()
    info = machine()
    # the baseline's default was the paper's resolution; today's default is the band mesh, so
    # the current pipeline runs at the paper's resolution explicitly (one resolution)
    current = ["--set", "mesh.preset=paper", "--no-paper-resolution"]
    if args.no_baseline:
        cases = []
    elif args.baseline_rev:  # a later revision: today's command, the same arguments
        cases = [("baseline", f"revision {args.baseline_rev}, all its default tasks "
                  "(mesh.preset=paper)", export_revision(args.baseline_rev), current)]
    else:
        cases = [("baseline", f"baseline ({BASELINE_REV})", export_revision(), [])]
    if "defaults" in args.cases:
        cases.append(("current", "current, all its default tasks (mesh.preset=paper)", None,
                      current))
    if "no-nelder-mead" in args.cases:
        # the planning question: the default tasks without the 120 Nelder-Mead simulations
        cases.append(("no-nelder-mead", "current, the default tasks without Nelder-Mead "
                      "(--baseline-sets '')", None, [*current, "--baseline-sets", ""]))
    if "same-work" in args.cases:
        # the baseline's tasks (Nelder-Mead on 1, 5, 9; the paper's rule on 9 sets; linear) on
        # the baseline's model: the ratio of this row is the speed-up of the same work
        same = [*current, "--no-robustness"]
        for o in (*PAPER_MODEL, "optimizer.tolerance_rel=0.01", "optimizer.min_step_mm=0.1",
                  "optimizer.min_step_deg=0.1", "optimizer.max_iterations=10"):
            same += ["--set", o]
        cases.append(("same-work", "current, the baseline's tasks and model", None, same))
    rows = []
    for key, label, src, extra in cases:
        # one BLAS / solver thread per process on both sides (the environment)
        runs = [run_once(src, args.workers, 1, extra) for _ in range(args.repeats)]
        walls = [r["wall_s"] for r in runs]
        rows.append({"key": key, "label": label, "runs": runs,
                     "median_s": statistics.median(walls), "min_s": min(walls),
                     "max_s": max(walls), "peak_rss_mib": max(r["peak_rss_mib"] for r in runs),
                     "linefit_simulations": runs[0]["linefit_simulations"],
                     "last_errors_mm": runs[0]["last_errors_mm"]})
        log(f"{label}: median {rows[-1]['median_s']:.1f} s")
    base = rows[0]
    md = [
        "# `needleplan reproduce`",
        "",
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs (load "
        f"{info['load_avg_1min']:.1f} at start), `--workers {args.workers}`; "
        f"`python benchmarks/bench_reproduce.py {' '.join(sys.argv[1:])}`. "
        + (
            f"The first row is revision {args.baseline_rev} running the same command: the "
            "ratios compare the same tasks."
            if args.baseline_rev
            else "The baseline ran Nelder-Mead on sets 1, 5, 9, the paper's rule on 9 sets and "
            "the linear model; today's command also runs the tight stop rule, the paper's rule "
            "as its own method and six robustness insertions per plan, on the embedded model: "
            "only the same-work row's ratio compares the same work."
        ),
        "",
        "| variant | median s | min s | max s | vs baseline | peak MiB (largest process) "
        "| simulations (9 sets, paper's method) | last errors mm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        errs = ", ".join(f"{e:.2f}" for e in r["last_errors_mm"])
        md.append(
            f"| {r['label']} | {r['median_s']:.1f} | {r['min_s']:.1f} | {r['max_s']:.1f} "
            f"| {base['median_s'] / r['median_s']:.2f}x | {r['peak_rss_mib']:.0f} "
            f"| {r['linefit_simulations']} | {errs} |"
        )
    md.append("")
    for r in rows:
        run = r["runs"][0]
        if run.get("tasks"):
            n = sum(t["simulations"] for t in run["tasks"])
            md.append(
                f"- {r['label']}: {len(run['tasks'])} methods and sets, {n} simulations, "
                f"{run['task_time_s']:.1f} s of task time on {args.workers} workers in "
                f"{run['wall_s']:.1f} s (parallel efficiency {run['parallel_efficiency']:.2f})"
                + ("" if run.get("run_s") is None else
                   f"; `run_reproduction` (the cluster and the tasks) {run['run_s']:.1f} s, "
                   f"the rest (imports, the report's figures, staging) "
                   f"{run['outside_run_s']:.1f} s")
            )
    write_results(args.name, {"machine": info, "rows": rows}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
