"""Workload: CLI start-up, ``needleplan --help`` (goal <= 0.3 s).

Each command runs ``--repeats`` times in fresh processes (``python -m needleplan ...``), the
baseline with the pre-issue source tree first on ``PYTHONPATH``; a bare ``python -c pass`` is
the floor. ``python benchmarks/bench_cli_startup.py [--repeats 10]`` ->
results/bench_cli_startup.{json,md}
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

from _common import BASELINE_REV, child_env, export_revision, log, machine, write_results


def run_once(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MiB) of one run."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{cmd} failed")
    return wall, usage.ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    info = machine()
    base_src = export_revision()
    py = sys.executable
    cases = [
        ("floor", "bare interpreter (`python -c pass`)", [py, "-c", "pass"], None),
        ("baseline", f"baseline ({BASELINE_REV}) `needleplan --help`",
         [py, "-m", "needleplan", "--help"], base_src),
        ("current", "current `needleplan --help`", [py, "-m", "needleplan", "--help"], None),
        ("baseline-sim", f"baseline ({BASELINE_REV}) `needleplan simulate --help`",
         [py, "-m", "needleplan", "simulate", "--help"], base_src),
        ("current-sim", "current `needleplan simulate --help`",
         [py, "-m", "needleplan", "simulate", "--help"], None),
    ]
    rows = []
    for key, label, cmd, src in cases:
        env = child_env(src)
        run_once(cmd, env)  # warm the file cache
        samples = [run_once(cmd, env) for _ in range(args.repeats)]
        walls = [s[0] for s in samples]
        rows.append({
            "key": key, "label": label, "samples_s": walls,
            "median_s": statistics.median(walls), "min_s": min(walls), "max_s": max(walls),
            "peak_rss_mib": max(s[1] for s in samples),
        })
        log(f"{label}: median {rows[-1]['median_s']:.3f} s")
    by = {r["key"]: r for r in rows}
    md = [
        "# CLI start-up",
        "",
        f"{info['date_utc']}, revision {info['revision']}, {info['cpus']} CPUs (load "
        f"{info['load_avg_1min']:.1f} at start); `python benchmarks/bench_cli_startup.py "
        f"--repeats {args.repeats}`. Fresh process per run.",
        "",
        "| command | median s | min s | max s | vs baseline | peak MiB |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        base = by["baseline-sim" if r["key"].endswith("sim") else "baseline"]
        ratio = "-" if r["key"] == "floor" else f"{base['median_s'] / r['median_s']:.1f}x"
        md.append(
            f"| {r['label']} | {r['median_s']:.3f} | {r['min_s']:.3f} | {r['max_s']:.3f} "
            f"| {ratio} | {r['peak_rss_mib']:.0f} |"
        )
    write_results("bench_cli_startup", {"machine": info, "rows": rows}, md)
    print("\n".join(md))


if __name__ == "__main__":
    main()
