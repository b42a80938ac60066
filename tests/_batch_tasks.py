"""Task functions for the runner tests (importable by worker processes via PYTHONPATH)."""

import math
import os
import time
from pathlib import Path

CALLS: list[int] = []


def series(arg):
    """A deterministic little computation: partial sums of a series, slow enough to overlap."""
    time.sleep(arg.get("sleep_s", 0.0))
    n = arg["n"]
    CALLS.append(n)
    s = sum(1.0 / (k * k) for k in range(1, 1000 * n + 1))
    return {"n": n, "sum": s, "gap": math.pi**2 / 6 - s}


def die_once(arg):
    """Kill the worker process the first time (a marker file records the attempt)."""
    marker = Path(arg["marker"])
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)
    first = int(marker.read_text())
    return {"n": arg["n"], "square": arg["n"] ** 2, "pid_differs": os.getpid() != first}


def fails(arg):
    raise ValueError(f"bad input {arg['n']}")
