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
    try:  # atomic: of two workers starting a first attempt at once, only one dies
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        pass
    else:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os._exit(1)
    text = ""
    for _ in range(500):  # the dying worker may not have written its pid yet
        text = marker.read_text().strip()
        if text:
            break
        time.sleep(0.01)
    first = int(text)
    return {"n": arg["n"], "square": arg["n"] ** 2, "pid_differs": os.getpid() != first}


def fails(arg):
    raise ValueError(f"bad input {arg['n']}")


def environment(arg):
    """The worker's values of the environment variables named in ``arg["names"]``."""
    return {name: os.environ.get(name) for name in arg["names"]}
