"""Workload: a fresh process's first insertion, ``needleplan simulate`` from the shell.

What a user waits for at the command line, what every Dask worker and every test that runs
the CLI pays once: the import, the compiled kernels (loaded from numba's cache, or compiled),
the solver library, the insertion and its output files. Each revision's command runs in fresh
processes, rounds alternating between the revisions (``--base``, default the last session's
code, against the current tree), after one unmeasured run each that fills numba's cache (a
revision whose kernels miss the cache compiles them in every process anyway).
``python benchmarks/bench_first_insertion.py [--base 4b9a840] [--rounds 3] [--set ...]`` ->
results/bench_first_insertion.{json,md}
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import child_env, export_revision, log, machine, write_results


def run_once(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MiB) of one run of ``cmd`` (its output folder removed)."""
    out = Path(tempfile.mkdtemp(prefix="bench-first-")) / "out"
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [*cmd, "--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode() if proc.stderr else ""
    shutil.rmtree(out.parent, ignore_errors=True)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{cmd} failed:\n{err[-2000:]}")
    return wall, usage.ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", default="4b9a840", help="baseline revision")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--set", action="append", default=None, dest="overrides",
                        help="scenario override (repeatable; default mesh.preset=paper)")
    parser.add_argument("--name", default="bench_first_insertion")
    args = parser.parse_args()
    overrides = args.overrides or ["mesh.preset=paper"]
    info = machine()
    cmd = [sys.executable, "-m", "needleplan", "simulate", "--quiet"]
    for o in overrides:
        cmd += ["--set", o]
    cache = Path(tempfile.mkdtemp(prefix="bench-first-numba-"))
    revisions = [("baseline", f"baseline ({args.base})", export_revision(args.base)),
                 ("current", "current", None)]
    envs = {}
    for key, _, src in revisions:
        env = child_env(src)
        env["NUMBA_CACHE_DIR"] = str(cache / key)  # each revision its own, filled by a warm-up
        envs[key] = env
        run_once(cmd, env)
    samples: dict[str, list[tuple[float, float]]] = {key: [] for key, _, _ in revisions}
    for r in range(args.rounds):
        for key, label, _ in revisions:
            samples[key].append(run_once(cmd, envs[key]))
            log(f"round {r + 1}: {label} {samples[key][-1][0]:.2f} s")
    shutil.rmtree(cache, ignore_errors=True)
    rows = []
    base_median = statistics.median(s[0] for s in samples["baseline"])
    for key, label, _ in revisions:
        walls = [s[0] for s in samples[key]]
        med = statistics.median(walls)
        rows.append({
            "key": key, "label": label, "samples_s": walls, "median_s": med,
            "min_s": min(walls), "max_s": max(walls), "ratio": base_median / med,
            "peak_rss_mib": max(s[1] for s in samples[key]),
        })
    lines = [
        "# A fresh process's first insertion (`needleplan simulate`)",
        "",
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs; "
        f"`python benchmarks/bench_first_insertion.py --base {args.base} --rounds "
        f"{args.rounds}` with `{' '.join(overrides)}`: whole command, fresh process, numba's "
        "cache filled by one unmeasured run per revision, rounds alternating.",
        "",
        "| revision | median s | min s | max s | vs baseline | peak MiB |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['label']} | {r['median_s']:.2f} | {r['min_s']:.2f} | {r['max_s']:.2f} | "
        f"{r['ratio']:.2f}x | {r['peak_rss_mib']:.0f} |"
        for r in rows
    ]
    write_results(args.name, {"machine": info, "overrides": overrides, "rows": rows}, lines)


if __name__ == "__main__":
    main()
